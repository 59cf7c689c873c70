"""IPP heads: GMM trajectory heads for every agent and the ego's branched contingency head.

Trajectory channels (last axis, 6): mu_x, mu_y, log sigma_x, log sigma_y, rho, heading.
"""

from __future__ import annotations

from typing import Dict, Optional, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from betop_planner.model.config import ModelConfig
from betop_planner.model.encoder import POSITION_NORMALISER

TRAJ_CHANNELS = 6
# [m] unit of the raw mean outputs, which are per-step displacements summed along the horizon:
# a step moves ~0-2 m, so every output row regresses an O(1) target and a constant velocity is a
# constant output (absolute positions would need output weights growing with t, which trains
# the 8 s end of the horizon orders of magnitude slower).
STEP_SCALE = 1.0
# Bounds keep the bivariate Gaussian well conditioned: sigma in [~5 cm, ~150 m], |rho| < 0.5.
LOG_SIGMA_MIN = -3.0
LOG_SIGMA_MAX = 5.0
RHO_LIMIT = 0.5


def _mlp(in_dim: int, hidden: int, out_dim: int, bias: bool = True) -> nn.Sequential:
    # Score heads pass bias=False: a constant logit offset cancels in the softmax (no gradient).
    return nn.Sequential(
        nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out_dim, bias=bias)
    )


def anchor_to_pose(traj: Tensor, pose: Tensor) -> Tensor:
    """Shift trajectories decoded relative to an agent's present position / heading into the ego frame.

    Only position and heading are shifted (no rotation), so the GMM axes stay the ego frame's.

    :param traj: [..., T, 6] with leading axes matching ``pose``'s up to broadcasting.
    :param pose: [..., 4] present x, y, cos h, sin h (leading axes align with traj[..., :-2]).
    :return: [..., T, 6] shifted trajectories.
    """
    heading = torch.atan2(pose[..., 3], pose[..., 2])
    shift = torch.cat([pose[..., 0:2], pose.new_zeros(pose.shape[:-1] + (3,)), heading.unsqueeze(-1)], dim=-1).unsqueeze(-2)  # [..., 1, 6]
    return traj + shift


def to_trajectory(raw: Tensor, num_steps: int, step_prior: Optional[Tensor] = None) -> Tensor:
    """Reshape a flat head output and bound its GMM parameters.

    The mean is the running sum of per-step displacements (relative to the trajectory's start).

    :param raw: [..., num_steps * 6] head output.
    :param num_steps: steps in the trajectory.
    :param step_prior: [..., 2] displacement added to every step (the present velocity x DT: the
        outputs are then residuals on a constant-velocity rollout), or None.
    :return: [..., num_steps, 6] (mu_x, mu_y, log sigma_x, log sigma_y, rho, heading).
    """
    out = raw.reshape(*raw.shape[:-1], num_steps, TRAJ_CHANNELS)
    steps = out[..., 0:2] * STEP_SCALE
    if step_prior is not None:
        steps = steps + step_prior.unsqueeze(-2)
    mu = torch.cumsum(steps, dim=-2)
    log_sigma = out[..., 2:4].clamp(LOG_SIGMA_MIN, LOG_SIGMA_MAX)
    rho = torch.tanh(out[..., 4:5]) * RHO_LIMIT
    return torch.cat([mu, log_sigma, rho, out[..., 5:6]], dim=-1)


class PredictionHead(nn.Module):
    """Marginal M-mode GMM trajectory and mode logit for every agent's mode queries.

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.num_future = config.num_future
        self.traj = _mlp(config.d_model, config.d_model, config.num_future * TRAJ_CHANNELS)
        self.score = _mlp(config.d_model, config.d_model, 1, bias=False)

    def forward(self, queries: Tensor, pose: Tensor, step_prior: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """:param queries: [B, A, M, D].
        :param pose: [B, A, 4] present poses; trajectories are decoded relative to them.
        :param step_prior: [B, A, 2] per-step displacement prior (see :func:`to_trajectory`) or None.
        :return: ``traj`` [B, A, M, T, 6] and ``logits`` [B, A, M]."""
        return {"traj": self.trajectories(queries, pose, step_prior), "logits": self.score(queries).squeeze(-1)}

    def trajectories(self, queries: Tensor, pose: Tensor, step_prior: Optional[Tensor] = None) -> Tensor:
        """:param queries: [B, A, M, D].
        :param pose: [B, A, 4] present poses.
        :param step_prior: [B, A, 2] or None.
        :return: [B, A, M, T, 6] trajectories only."""
        prior = None if step_prior is None else step_prior.unsqueeze(2)  # [B, A, 1, 2]
        return anchor_to_pose(to_trajectory(self.traj(queries), self.num_future, prior), pose.unsqueeze(2))

    def mean_displacements(self, queries: Tensor, steps: Tensor, step_prior: Optional[Tensor] = None) -> Tensor:
        """The mean positions at a few steps, relative to each agent's present position, without
        decoding the whole trajectory.

        The mean is a running sum of the last layer's per-step outputs, so its value at step t is
        one linear map of the last hidden features whose weights are the summed output rows up to
        t: the next layer's feedback costs F x 2 outputs instead of T x 6.

        :param queries: [B, A, M, D].
        :param steps: [F] int64 step indices.
        :param step_prior: [B, A, 2] or None.
        :return: [B, A, M, F, 2], equal to ``trajectories(...)[..., steps, 0:2]`` minus the pose.
        """
        hidden = queries
        for module in list(self.traj)[:-1]:
            hidden = module(hidden)  # [B, A, M, D]
        last = cast(nn.Linear, self.traj[-1])  # cast: _mlp ends in a Linear (a Sequential yields plain Modules)
        rows = last.weight.reshape(self.num_future, TRAJ_CHANNELS, -1)[:, 0:2].cumsum(0)[steps]  # [F, 2, D]
        bias = last.bias.reshape(self.num_future, TRAJ_CHANNELS)[:, 0:2].cumsum(0)[steps]  # [F, 2]
        out = F.linear(hidden, rows.flatten(0, 1) * STEP_SCALE, bias.flatten() * STEP_SCALE)
        out = out.unflatten(-1, (steps.shape[0], 2))  # [B, A, M, F, 2]
        if step_prior is not None:
            out = out + (steps + 1).to(out.dtype)[:, None] * step_prior[:, :, None, None, :]
        return out


class BranchedPlanningHead(nn.Module):
    """Ego contingency head: M trunks to t_b, then M_J branches per trunk to the horizon.

    The trunk (steps [0, t_b)) is decoded from the mode query. It is detached and projected to
    M_J branch priors, each concatenated with its broadcast query and decoded to the remaining
    steps, offset from the trunk's last point so that each plan is continuous. Plan scores are
    hierarchical: log p(plan m, j) = log p(m) + log p(j | m).

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.d_model
        self.branch_steps = config.branch_steps
        self.tail_steps = config.num_future - config.branch_steps
        self.num_branches = config.num_branches
        self.trunk = _mlp(d, d, config.branch_steps * TRAJ_CHANNELS)
        self.trunk_score = _mlp(d, d, 1, bias=False)
        self.prior = nn.Sequential(nn.Linear(config.branch_steps * 4, d), nn.ReLU(inplace=True), nn.Linear(d, config.num_branches * d))
        self.branch_fuse = nn.Sequential(nn.Linear(2 * d, d), nn.ReLU(inplace=True), nn.Linear(d, d), nn.ReLU(inplace=True))
        self.branch = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, self.tail_steps * TRAJ_CHANNELS))
        self.branch_score = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, 1, bias=False))

    def forward(self, ego_queries: Tensor, ego_pose: Tensor, step_prior: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """:param ego_queries: [B, M, D] the ego's mode queries.
        :param ego_pose: [B, 4] the ego's present pose (the frame origin for ego-frame features).
        :param step_prior: [B, 2] per-step displacement prior for trunks and branches, or None.
        :return: ``trunk`` [B, M, t_b, 6], ``branch`` [B, M, M_J, T - t_b, 6], ``plan`` [B, M*M_J, T, 6]
            (plan index = m * M_J + j), ``trunk_logits`` [B, M], ``branch_logits`` [B, M, M_J],
            ``plan_log_probs`` [B, M*M_J]."""
        b, m, d = ego_queries.shape
        trunk_prior = None if step_prior is None else step_prior.unsqueeze(1)  # [B, 1, 2]
        branch_prior = None if step_prior is None else step_prior[:, None, None]  # [B, 1, 1, 2]
        trunk = anchor_to_pose(to_trajectory(self.trunk(ego_queries), self.branch_steps, trunk_prior), ego_pose.unsqueeze(1))
        trunk_logits = self.trunk_score(ego_queries).squeeze(-1)  # [B, M]
        fixed = trunk.detach()
        heading = fixed[..., 5]
        prior_in = torch.cat([fixed[..., 0:2] / POSITION_NORMALISER, heading.cos().unsqueeze(-1), heading.sin().unsqueeze(-1)], -1)  # [B, M, tb, 4]
        prior = self.prior(prior_in.flatten(-2)).reshape(b, m, self.num_branches, d)  # [B, M, MJ, D]
        hidden = self.branch_fuse(torch.cat([prior, ego_queries.unsqueeze(2).expand_as(prior)], dim=-1))
        branch = to_trajectory(self.branch(hidden), self.tail_steps, branch_prior)  # [B, M, MJ, T-tb, 6]
        end = fixed[:, :, None, -1:, :]  # [B, M, 1, 1, 6] trunk's last state
        offset = torch.zeros_like(end)
        offset[..., 0:2] = end[..., 0:2]
        offset[..., 5:6] = end[..., 5:6]
        branch = branch + offset
        branch_logits = self.branch_score(hidden).squeeze(-1)  # [B, M, MJ]

        plan = torch.cat([trunk.unsqueeze(2).expand(-1, -1, self.num_branches, -1, -1), branch], dim=3)
        plan_log_probs = trunk_logits.log_softmax(-1).unsqueeze(-1) + branch_logits.log_softmax(-1)
        return {
            "trunk": trunk,
            "branch": branch,
            "plan": plan.reshape(b, m * self.num_branches, -1, TRAJ_CHANNELS),
            "trunk_logits": trunk_logits,
            "branch_logits": branch_logits,
            "plan_log_probs": plan_log_probs.reshape(b, m * self.num_branches),
        }


class IPPHeads(nn.Module):
    """All heads of one decoder layer (deep supervision: each layer owns one).

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.prediction = PredictionHead(config)
        self.planning = BranchedPlanningHead(config)

    def forward(self, queries: Tensor, pose: Tensor, step_prior: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """:param queries: [B, A, M, D] mode queries after the layer (slot 0 is ego).
        :param pose: [B, A, 4] present poses.
        :param step_prior: [B, A, 2] per-step displacement prior (present velocity x DT) or None.
        :return: prediction outputs ``agent_traj``, ``agent_logits`` (every slot, ego included as
            an auxiliary marginal) and the ego planning outputs (see :class:`BranchedPlanningHead`)."""
        pred = self.prediction(queries, pose, step_prior)
        out = {"agent_traj": pred["traj"], "agent_logits": pred["logits"]}
        out.update(self.planning(queries[:, 0], pose[:, 0], None if step_prior is None else step_prior[:, 0]))
        return out
