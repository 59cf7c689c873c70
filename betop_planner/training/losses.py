"""Imitative contingency learning losses of BeTopNet (paper Sec. "Imitative Contingency Learning"
and appendix "Implementation Details").

Per decoder layer l (deep supervision; the layer terms are averaged, so the total keeps the
scale of one layer):

  L^l = L_V + lambda_1 L_E + lambda_2 L_CL

* L_V, imitation: winner-take-all by ADE, then the bivariate-Gaussian NLL of the winning mode
  averaged over its valid steps (``regression_reduction="step_mean"``, as the authors average
  their regression loss; "sum" is the paper's literal sum, ~80x larger), plus cross-entropy on
  the mode scores, plus an L1 heading term.
  Ego: the winner is chosen among the M x M_J full plans (trunk + branch) at once; its score is
  log p(m) + log p(j | m), so the cross-entropy trains trunk and branch scores together.
  Other agents (and, as an auxiliary, the ego's own marginal head): among their M modes.
* L_E, topology: focal loss (the authors': alpha 0.25, gamma 2; plain BCE with
  ``focal_gamma=0``) of the winning mode's agent-agent row e^{m*}_n and agent-map row. With the
  authors' reduction (``topology_reduction="valid_mean"``, the default) every term is the mean
  over the batch's valid pairs: rows of agents with a future that move (path length > 3 m, the
  labels' own test: a non-mover's row is all zero by definition, so it is left out rather than
  trained as negatives), columns of other agents with a future (agent-agent) or valid polylines
  (agent-map). "sum" / "mean" reduce each row over its columns, then average over the rows.
* L_CL, contingency: C_M + sum_j P(Y_J^j) C_J^j with the repulsive potential phi = 1 / (1 + d),
  cut off beyond ``repulsive_radius`` (the authors' 3 m), on the authors' distances: the plan's
  point (rear axle) to each agent's predicted box centre (``model/costs.py``). Footprint
  clearances (``footprint=True``, what the planner's scorer uses) make every car in the next lane
  "near" at 3 m: in an 800-step A/B the non-winning trunks, which only this term trains, then fled
  the neighbouring traffic off the road (closed loop CLS-NR 0.00 on 22 val scenarios vs 0.49).
  C_M: for each trunk step, the worst case (nearest) over all other
  agents' marginal modes. C_J: branch j of every trunk against joint mode j of the K_M
  interactive agents, chosen by the ego's topology row max_M e_1 and recombined as the top M_J
  products of per-agent mode probabilities (``topology/joint.py``), renormalised over the kept
  joint modes. Predictions and joint probabilities are detached: the cost shapes the plan, not
  the predictions. With the authors' reduction (``contingency_reduction="near"``, the default)
  each cost is summed over the entries within the cut-off and divided by their number, so it
  keeps its size however rarely the plans come near an agent; "mean" averages over every step
  and trunk (most of them far, so the term and its gradient were ~100x smaller).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from betop_planner.model.costs import (
    FAR_DISTANCE,
    branch_joint_clearance,
    branch_joint_cost,
    clearance_cost,
    repulsive_cost,
    trunk_marginal_clearance,
    trunk_marginal_cost,
)
from betop_planner.topology.braids import DEFAULT_MIN_TRAVEL, path_length_torch

TOPOLOGY_REDUCTIONS = ("valid_mean", "sum", "mean")
CONTINGENCY_REDUCTIONS = ("near", "mean")
REGRESSION_REDUCTIONS = ("step_mean", "sum")
# The authors' focal loss balance (RetinaNet's): weight of the positive class.
FOCAL_ALPHA = 0.25


class LossInputError(ValueError):
    """The batch lacks a target needed by the losses or it has the wrong shape."""


@dataclass(frozen=True)
class LossConfig:
    """Weights and options of the BeTopNet losses (paper defaults).

    :param topology_weight: lambda_1 for the topology BCE.
    :param contingency_weight: lambda_2 for the contingency cost.
    :param heading_weight: weight of the L1 heading term (ours; the paper's GMM has no heading).
    :param ego_marginal_weight: weight of the ego marginal head's imitation (auxiliary, ours).
    :param ade_weight: weight of an extra ADE term on the winning mode / plan (ours; 0 = paper).
        The NLL alone can trade a wide sigma for a poor mean early in training.
    :param focal_gamma: focal exponent for the topology loss (the authors' 2; 0 = plain BCE).
    :param focal_alpha: weight of the positive class in the focal loss (the authors' 0.25); None
        weighs both classes 1 (what plain BCE does).
    :param repulsive_radius: [m] cut-off beyond which phi is 0 (the authors' code: 3 m); None
        keeps phi = 1 / (1 + d) everywhere.
    :param num_interactive: K_M, agents recombined into joint modes.
    :param topology_reduction: "valid_mean" (the mean over the batch's valid pairs, the
        authors'), or per row over its valid columns, "sum" (the paper's sum_j) or "mean", then
        averaged over the rows.
    :param mask_non_movers: leave the rows of agents that do not move (path length <= 3 m) out of
        the agent-agent topology term (the authors'); False trains them as all-negative rows.
    :param contingency_reduction: "near" (sum over the entries within the cut-off / their number,
        the authors') or "mean" (over every step, trunk and sample).
    :param footprint: costs on footprint clearances (ego box vs agent boxes); False (the authors'):
        rear axle to box centre distances.
    :param regression_reduction: "step_mean" (the Gaussian NLL averaged over a trajectory's valid
        steps, as the authors average their regression loss) or "sum" over the steps (the paper's
        literal sum; 80 steps make it ~80x every other term, so under gradient clipping the plan
        scores hardly learn).
    """

    topology_weight: float = 50.0
    contingency_weight: float = 5.0
    heading_weight: float = 1.0
    ego_marginal_weight: float = 1.0
    ade_weight: float = 0.0
    focal_gamma: float = 2.0
    focal_alpha: Optional[float] = FOCAL_ALPHA
    repulsive_radius: Optional[float] = 3.0
    num_interactive: int = 4
    topology_reduction: str = "valid_mean"
    mask_non_movers: bool = True
    contingency_reduction: str = "near"
    footprint: bool = False
    regression_reduction: str = "step_mean"

    def __post_init__(self) -> None:
        if self.regression_reduction not in REGRESSION_REDUCTIONS:
            raise ValueError(f"LossConfig.regression_reduction must be one of {REGRESSION_REDUCTIONS}, got {self.regression_reduction!r}")
        if self.topology_reduction not in TOPOLOGY_REDUCTIONS:
            raise ValueError(f"LossConfig.topology_reduction must be one of {TOPOLOGY_REDUCTIONS}, got {self.topology_reduction!r}")
        if self.contingency_reduction not in CONTINGENCY_REDUCTIONS:
            raise ValueError(f"LossConfig.contingency_reduction must be one of {CONTINGENCY_REDUCTIONS}, got {self.contingency_reduction!r}")
        if self.num_interactive < 1:
            raise ValueError(f"LossConfig.num_interactive must be >= 1, got {self.num_interactive}")
        if self.focal_alpha is not None and not 0.0 < self.focal_alpha < 1.0:
            raise ValueError(f"LossConfig.focal_alpha must lie in (0, 1) or be None, got {self.focal_alpha}")
        if self.repulsive_radius is not None and not self.repulsive_radius > 0:
            raise ValueError(f"LossConfig.repulsive_radius must be positive or None, got {self.repulsive_radius}")


def _wrap(angle: Tensor) -> Tensor:
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` over ``mask``; 0 (still attached to the graph) when nothing is valid."""
    m = mask.to(values.dtype)
    return (values * m).sum() / m.sum().clamp(min=1.0)


def gaussian_nll(traj: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Bivariate Gaussian NLL summed over valid steps (constant log 2 pi dropped).

    :param traj: [..., T, 6] mu_x, mu_y, log sigma_x, log sigma_y, rho, heading.
    :param target: [..., T, >=2] ground truth x, y.
    :param mask: [..., T] bool valid steps.
    :return: [...] summed NLL.
    """
    dx = target[..., 0] - traj[..., 0]
    dy = target[..., 1] - traj[..., 1]
    log_sx, log_sy, rho = traj[..., 2], traj[..., 3], traj[..., 4]
    sx, sy = log_sx.exp(), log_sy.exp()
    one_minus = (1.0 - rho * rho).clamp(min=1e-6)
    quad = (dx / sx) ** 2 + (dy / sy) ** 2 - 2.0 * rho * dx * dy / (sx * sy)
    nll = log_sx + log_sy + 0.5 * torch.log(one_minus) + quad / (2.0 * one_minus)
    return (nll * mask.to(nll.dtype)).sum(-1)


def average_displacement(xy: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """ADE over valid steps.

    :param xy: [..., K, T, 2] candidate trajectories.
    :param target: [..., T, 2] ground truth (broadcast over K).
    :param mask: [..., T] bool.
    :return: [..., K] ADE (0 where no step is valid).
    """
    dist = (xy - target.unsqueeze(-3)).norm(dim=-1)  # [..., K, T]
    m = mask.unsqueeze(-2).to(dist.dtype)
    return (dist * m).sum(-1) / m.sum(-1).clamp(min=1.0)


def heading_error(traj: Tensor, target_heading: Tensor, mask: Tensor) -> Tensor:
    """Mean absolute wrapped heading error over valid steps.

    :param traj: [..., T, 6].
    :param target_heading: [..., T].
    :param mask: [..., T] bool.
    :return: [...] mean error (0 where no step is valid).
    """
    err = _wrap(traj[..., 5] - target_heading).abs()
    m = mask.to(err.dtype)
    return (err * m).sum(-1) / m.sum(-1).clamp(min=1.0)


def topology_bce(
    logits: Tensor,
    target: Tensor,
    mask: Tensor,
    gamma: float = 0.0,
    reduction: str = "sum",
    alpha: Optional[float] = None,
) -> Tensor:
    """(Focal) binary cross-entropy over the last axis where valid.

    :param logits: [..., N].
    :param target: [..., N] in {0, 1}.
    :param mask: [..., N] bool.
    :param gamma: focal exponent (0 = BCE).
    :param reduction: "sum" or "mean" over each row's valid entries ([...] returned), or
        "valid_mean" over every valid entry (a scalar).
    :param alpha: focal class balance, the positives' weight (negatives: 1 - alpha); None: 1 each.
    :return: [...] per-row losses, or a scalar for "valid_mean".
    """
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    if gamma > 0.0:
        p = torch.sigmoid(logits)
        p_true = p * target + (1.0 - p) * (1.0 - target)
        bce = bce * (1.0 - p_true).pow(gamma)
    if alpha is not None:
        bce = bce * (alpha * target + (1.0 - alpha) * (1.0 - target))
    m = mask.to(bce.dtype)
    if reduction == "valid_mean":
        return (bce * m).sum() / m.sum().clamp(min=1.0)
    total = (bce * m).sum(-1)
    return total if reduction == "sum" else total / m.sum(-1).clamp(min=1.0)


def _near_mean(phi: Tensor, near: Tensor, weight: Optional[Tensor] = None) -> Tensor:
    """Sum of (weighted) phi over the entries within the cut-off, over their number (the authors')."""
    m = near.to(phi.dtype)
    w = m if weight is None else m * weight
    return (phi * w).sum() / m.sum().clamp(min=1.0)


def contingency_cost(layer: Dict[str, Tensor], agent_valid: Tensor, config: LossConfig, agent_size: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """C_M (worst case of each trunk against all marginal predictions up to t_b) and
    sum_j P_j C_J (each branch against the recombined joint predictions), reduced over the batch.

    :param layer: one layer's model outputs.
    :param agent_valid: [B, A] bool.
    :param config: loss options (cut-off, reduction).
    :param agent_size: [B, A, 2] present (length, width): footprint clearances; None: point
        distances of the rear axle and the box centres.
    :return: (marginal cost, joint cost), scalars.
    """
    pose = [0, 1] if agent_size is None else [0, 1, 5]  # x, y (, heading)
    agents = layer["agent_traj"][..., pose].detach()
    trunk, branch = layer["trunk"][..., pose], layer["branch"][..., pose]
    radius = config.repulsive_radius
    nearest_m = trunk_marginal_clearance(trunk, agents, agent_valid, agent_size)  # [B, M, tb]
    nearest_j, joint_prob = branch_joint_clearance(
        branch,
        agents,
        layer["agent_logits"].detach(),
        agent_valid,
        layer["topo_agent_logits"][:, 0],
        config.num_interactive,
        agent_size,
    )  # [B, M, J, T-tb], [B, J]
    phi_m, phi_j = clearance_cost(nearest_m, radius), clearance_cost(nearest_j, radius)
    weight_j = joint_prob[:, None, :, None].expand_as(phi_j)
    if config.contingency_reduction == "near":
        limit = FAR_DISTANCE if radius is None else radius
        return _near_mean(phi_m, nearest_m < limit), _near_mean(phi_j, nearest_j < limit, weight_j)
    return phi_m.mean(), (phi_j.mean(-1) * joint_prob[:, None, :]).sum(-1).mean()


def movers(future: Tensor, mask: Tensor, min_travel: float = DEFAULT_MIN_TRAVEL) -> Tensor:
    """:param future: [B, A, T, >=2] future positions. :param mask: [B, A, T] bool.
    :param min_travel: [m] path-length threshold (the braid labels' own).
    :return: [B, A] bool, agents whose valid future is longer than ``min_travel``."""
    return path_length_torch(future[..., 0:2], mask) > min_travel


def _step_reduce(summed: Tensor, mask: Tensor, config: LossConfig) -> Tensor:
    """:param summed: [...] a term summed over valid steps. :param mask: [..., T] bool.
    :param config: ``regression_reduction``. :return: [...] the sum, or its mean over the valid steps."""
    if config.regression_reduction == "sum":
        return summed
    return summed / mask.sum(-1).clamp(min=1).to(summed.dtype)


def _targets(batch: Dict[str, Tensor], num_agents: int, num_future: int) -> Tuple[Tensor, Tensor]:
    for key in ("agent_future", "agent_future_mask", "topo_agent", "topo_map"):
        if key not in batch:
            raise LossInputError(f"batch is missing target '{key}'")
    future, mask = batch["agent_future"], batch["agent_future_mask"]
    if future.dim() != 4 or future.shape[1] != num_agents or future.shape[2] != num_future:
        raise LossInputError(f"batch['agent_future'] has shape {tuple(future.shape)}, expected [B, {num_agents}, {num_future}, 3]")
    if tuple(mask.shape) != tuple(future.shape[:3]):
        raise LossInputError(f"batch['agent_future_mask'] has shape {tuple(mask.shape)}, expected {tuple(future.shape[:3])}")
    mask = mask.bool()
    # Masked steps may hold anything (even NaN); zero them so that masked products stay finite.
    return future.masked_fill(~mask.unsqueeze(-1), 0.0), mask


def layer_losses(layer: Dict[str, Tensor], batch: Dict[str, Tensor], agent_valid: Tensor, map_valid: Tensor, config: LossConfig) -> Dict[str, Tensor]:
    """All loss terms of one decoder layer.

    :param layer: that layer's outputs.
    :param batch: the feature batch with targets.
    :param agent_valid: [B, A] bool.
    :param map_valid: [B, P] bool.
    :param config: weights.
    :return: named scalar terms and ``total``.
    """
    agent_traj = layer["agent_traj"]  # [B, A, M, T, 6]
    b, a, m, t, _ = agent_traj.shape
    future, fmask = _targets(batch, a, t)
    fmask = fmask & agent_valid.unsqueeze(-1)
    has_future = fmask.any(-1)  # [B, A]
    gt_xy, gt_h = future[..., 0:2], future[..., 2]

    # Marginal heads, every slot (slot 0 = the ego's auxiliary marginal).
    ade = average_displacement(agent_traj[..., 0:2], gt_xy, fmask)  # [B, A, M]
    best = ade.argmin(-1)  # [B, A]
    pick = best[..., None, None, None].expand(-1, -1, 1, t, agent_traj.shape[-1])
    best_traj = agent_traj.gather(2, pick).squeeze(2)  # [B, A, T, 6]
    nll = _step_reduce(gaussian_nll(best_traj, gt_xy, fmask), fmask, config)  # [B, A]
    cls = F.cross_entropy(layer["agent_logits"].reshape(b * a, m), best.reshape(-1), reduction="none").reshape(b, a)
    head = heading_error(best_traj, gt_h, fmask)
    others = has_future.clone()
    others[:, 0] = False
    ego_has = has_future[:, 0]
    agent_nll, agent_cls, agent_head = _masked_mean(nll, others), _masked_mean(cls, others), _masked_mean(head, others)
    best_ade = ade.gather(2, best.unsqueeze(-1)).squeeze(-1)  # [B, A]
    agent_ade = _masked_mean(best_ade, others)
    ego_marginal = _masked_mean(nll[:, 0] + cls[:, 0] + config.heading_weight * head[:, 0] + config.ade_weight * best_ade[:, 0], ego_has)

    # Ego plans: WTA over the M x M_J full plans.
    plan = layer["plan"]  # [B, MP, T, 6]
    ego_mask = fmask[:, 0]  # [B, T]
    plan_ade = average_displacement(plan[..., 0:2], gt_xy[:, 0], ego_mask)  # [B, MP]
    best_plan = plan_ade.argmin(-1)  # [B]
    best_plan_traj = plan[torch.arange(b), best_plan]  # [B, T, 6]
    ego_nll = _masked_mean(_step_reduce(gaussian_nll(best_plan_traj, gt_xy[:, 0], ego_mask), ego_mask, config), ego_has)
    ego_cls = _masked_mean(-layer["plan_log_probs"][torch.arange(b), best_plan], ego_has)
    ego_head = _masked_mean(heading_error(best_plan_traj, gt_h[:, 0], ego_mask), ego_has)
    ego_ade = _masked_mean(plan_ade[torch.arange(b), best_plan], ego_has)

    # Topology of the winning mode (the ego's mode queries are its trunks).
    num_branches = layer["branch_logits"].shape[-1]
    best_mode = best.clone()
    best_mode[:, 0] = torch.div(best_plan, num_branches, rounding_mode="floor")
    topo_logits = layer["topo_agent_logits"]  # [B, A, M, A]
    if tuple(batch["topo_agent"].shape) != (b, a, a):
        raise LossInputError(f"batch['topo_agent'] has shape {tuple(batch['topo_agent'].shape)}, expected {(b, a, a)}")
    row = topo_logits.gather(2, best_mode[..., None, None].expand(-1, -1, 1, a)).squeeze(2)  # [B, A, A]
    eye = torch.eye(a, dtype=torch.bool, device=row.device).unsqueeze(0)
    rows = has_future & movers(future, fmask) if config.mask_non_movers else has_future  # [B, A]
    if config.topology_reduction == "valid_mean":
        # the authors' pairs: rows of movers with a future, columns of other agents with a future
        pair = rows[:, :, None] & has_future[:, None, :] & ~eye
        topo_agent = topology_bce(row, batch["topo_agent"].to(row.dtype), pair, config.focal_gamma, "valid_mean", config.focal_alpha)
    else:
        col_mask = (agent_valid.unsqueeze(1) & ~eye).expand(b, -1, -1)
        topo_agent = _masked_mean(
            topology_bce(row, batch["topo_agent"].to(row.dtype), col_mask, config.focal_gamma, config.topology_reduction, config.focal_alpha),
            rows,
        )
    map_logits = layer["topo_map_logits"]  # [B, A, M, P]
    p = map_logits.shape[-1]
    if tuple(batch["topo_map"].shape) != (b, a, p):
        raise LossInputError(f"batch['topo_map'] has shape {tuple(batch['topo_map'].shape)}, expected {(b, a, p)}")
    map_row = map_logits.gather(2, best_mode[..., None, None].expand(-1, -1, 1, p)).squeeze(2)  # [B, A, P]
    map_target = batch["topo_map"].to(map_row.dtype)
    if config.topology_reduction == "valid_mean":
        map_pair = has_future[:, :, None] & map_valid[:, None, :]
        topo_map = topology_bce(map_row, map_target, map_pair, config.focal_gamma, "valid_mean", config.focal_alpha)
    else:
        topo_map = _masked_mean(
            topology_bce(
                map_row, map_target, map_valid.unsqueeze(1).expand(-1, a, -1), config.focal_gamma, config.topology_reduction, config.focal_alpha
            ),
            has_future,
        )

    agent_size = None
    if config.footprint:
        if "agent_history" not in batch:
            raise LossInputError("batch is missing 'agent_history' (agent sizes for the footprint costs)")
        agent_size = batch["agent_history"][:, :a, -1, 6:8].float()  # [B, A, 2] present length, width
    marginal_cost, joint_cost = contingency_cost(layer, agent_valid, config, agent_size)

    imitation = (
        ego_nll
        + ego_cls
        + config.heading_weight * ego_head
        + config.ade_weight * ego_ade
        + agent_nll
        + agent_cls
        + config.heading_weight * agent_head
        + config.ade_weight * agent_ade
        + config.ego_marginal_weight * ego_marginal
    )
    topology = topo_agent + topo_map
    contingency = marginal_cost + joint_cost
    total = imitation + config.topology_weight * topology + config.contingency_weight * contingency
    return {
        "ego_nll": ego_nll,
        "ego_cls": ego_cls,
        "ego_heading": ego_head,
        "ego_ade": ego_ade,
        "ego_marginal": ego_marginal,
        "agent_nll": agent_nll,
        "agent_cls": agent_cls,
        "agent_heading": agent_head,
        "agent_ade": agent_ade,
        "topo_agent": topo_agent,
        "topo_map": topo_map,
        "contingency_marginal": marginal_cost,
        "contingency_joint": joint_cost,
        "imitation": imitation,
        "topology": topology,
        "contingency": contingency,
        "total": total,
    }


def betop_loss(outputs: Dict[str, Any], batch: Dict[str, Tensor], config: Optional[LossConfig] = None) -> Dict[str, Tensor]:
    """Deep-supervised BeTopNet loss: every term averaged over the decoder layers.

    :param outputs: ``BeTopNet.forward`` output (needs ``layers``, ``agent_valid``, ``map_valid``).
    :param batch: feature batch with targets ``agent_future``, ``agent_future_mask``, ``topo_agent``, ``topo_map``.
    :param config: loss weights (paper defaults when omitted).
    :return: named scalar terms (layer means), ``layer{l}_total`` per layer and ``total``.
    """
    config = config or LossConfig()
    layers: List[Dict[str, Tensor]] = outputs["layers"]
    per_layer = [layer_losses(layer, batch, outputs["agent_valid"], outputs["map_valid"], config) for layer in layers]
    result: Dict[str, Tensor] = {}
    for name in per_layer[0]:
        result[name] = torch.stack([terms[name] for terms in per_layer]).mean()
    for i, terms in enumerate(per_layer):
        result[f"layer{i}_total"] = terms["total"]
    return result


__all__ = [
    "LossConfig",
    "LossInputError",
    "betop_loss",
    "layer_losses",
    "contingency_cost",
    "movers",
    "trunk_marginal_cost",
    "branch_joint_cost",
    "FAR_DISTANCE",
    "gaussian_nll",
    "average_displacement",
    "topology_bce",
    "repulsive_cost",
]
