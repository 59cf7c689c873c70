"""Imitative contingency learning losses of BeTopNet (paper Sec. "Imitative Contingency Learning"
and appendix "Implementation Details").

Per decoder layer l (deep supervision; the layer terms are averaged, so the total keeps the
scale of one layer):

  L^l = L_V + lambda_1 L_E + lambda_2 L_CL

* L_V, imitation: winner-take-all by ADE, then the bivariate-Gaussian NLL of the winning mode
  summed over valid steps, plus cross-entropy on the mode scores, plus an L1 heading term.
  Ego: the winner is chosen among the M x M_J full plans (trunk + branch) at once; its score is
  log p(m) + log p(j | m), so the cross-entropy trains trunk and branch scores together.
  Other agents (and, as an auxiliary, the ego's own marginal head): among their M modes.
* L_E, topology: BCE (optionally focal) of the winning mode's agent-agent row e^{m*}_n and
  agent-map row, summed over valid columns, averaged over rows.
* L_CL, contingency: C_M + sum_j P(Y_J^j) C_J^j with the repulsive potential phi = 1 / (1 + d).
  C_M: for each trunk step, the worst case (nearest) over all other agents' marginal modes.
  C_J: branch j of every trunk against joint mode j of the K_M interactive agents, chosen by the
  ego's topology row max_M e_1 and recombined as the top M_J products of per-agent mode
  probabilities (``topology/joint.py``), renormalised over the kept joint modes. Predictions
  and joint probabilities are detached: the cost shapes the plan, not the predictions. Both
  costs are averaged over steps and trunks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from betop_planner.topology.joint import gather_joint_trajectories, recombine_joint, select_interactive_agents

# Distances [m] assigned to masked prediction entries: far enough that phi is ~0.
FAR_DISTANCE = 1.0e4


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
    :param focal_gamma: focal exponent for the topology loss (0 = plain BCE, the paper).
    :param repulsive_radius: [m] optional cut-off beyond which phi is 0 (the authors' code uses
        3 m); None keeps the paper's phi = 1 / (1 + d) everywhere.
    :param num_interactive: K_M, agents recombined into joint modes.
    :param topology_reduction: "sum" over a row's valid columns (the paper's sum_j) or "mean".
    """

    topology_weight: float = 50.0
    contingency_weight: float = 5.0
    heading_weight: float = 1.0
    ego_marginal_weight: float = 1.0
    ade_weight: float = 0.0
    focal_gamma: float = 0.0
    repulsive_radius: Optional[float] = None
    num_interactive: int = 4
    topology_reduction: str = "sum"

    def __post_init__(self) -> None:
        if self.topology_reduction not in ("sum", "mean"):
            raise ValueError(f"LossConfig.topology_reduction must be 'sum' or 'mean', got {self.topology_reduction!r}")
        if self.num_interactive < 1:
            raise ValueError(f"LossConfig.num_interactive must be >= 1, got {self.num_interactive}")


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


def topology_bce(logits: Tensor, target: Tensor, mask: Tensor, gamma: float = 0.0, reduction: str = "sum") -> Tensor:
    """(Focal) binary cross-entropy over the last axis where valid.

    :param logits: [..., N].
    :param target: [..., N] in {0, 1}.
    :param mask: [..., N] bool.
    :param gamma: focal exponent (0 = BCE).
    :param reduction: "sum" or "mean" over the valid entries.
    :return: [...] reduced loss.
    """
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    if gamma > 0.0:
        p = torch.sigmoid(logits)
        p_true = p * target + (1.0 - p) * (1.0 - target)
        bce = bce * (1.0 - p_true).pow(gamma)
    m = mask.to(bce.dtype)
    total = (bce * m).sum(-1)
    return total if reduction == "sum" else total / m.sum(-1).clamp(min=1.0)


def repulsive_cost(distance: Tensor, radius: Optional[float]) -> Tensor:
    """Repulsive potential phi = 1 / (1 + d), optionally cut off beyond ``radius``.

    :param distance: [...] distances [m].
    :param radius: [m] cut-off or None.
    :return: [...] phi.
    """
    phi = 1.0 / (1.0 + distance)
    if radius is not None:
        phi = phi * (distance < radius).to(phi.dtype)
    return phi


def trunk_marginal_cost(
    trunk_xy: Tensor, agent_xy: Tensor, agent_valid: Tensor, radius: Optional[float] = None
) -> Tensor:
    """Worst-case short-term cost C_M of each ego trunk against all other agents' marginal modes.

    Also the short-term cost the inference scorer adds to the plan confidence.

    :param trunk_xy: [B, M, t_b, 2] ego trunks.
    :param agent_xy: [B, A, Mp, >= t_b, 2] marginal predictions (slot 0, the ego, is ignored).
    :param agent_valid: [B, A] bool.
    :param radius: optional phi cut-off [m].
    :return: [B, M] mean over steps of phi at the nearest agent mode (0 with no other agent).
    """
    tb = trunk_xy.shape[2]
    others = agent_xy[:, 1:, :, :tb]  # [B, A-1, Mp, tb, 2]
    other_valid = agent_valid[:, 1:]
    if others.shape[1] == 0:
        return trunk_xy.new_zeros(trunk_xy.shape[:2]) + 0.0 * trunk_xy.sum()
    diff = trunk_xy[:, :, None, None] - others[:, None]  # [B, M, A-1, Mp, tb, 2]
    dist = diff.norm(dim=-1).masked_fill(~other_valid[:, None, :, None, None], FAR_DISTANCE)
    nearest = dist.flatten(2, 3).amin(dim=2)  # [B, M, tb]
    phi = repulsive_cost(nearest, radius) * other_valid.any(dim=1).to(nearest.dtype)[:, None, None]
    return phi.mean(-1)


def branch_joint_cost(
    branch_xy: Tensor,
    agent_xy: Tensor,
    agent_logits: Tensor,
    agent_valid: Tensor,
    ego_topology: Tensor,
    num_interactive: int,
    radius: Optional[float] = None,
) -> Tuple[Tensor, Tensor]:
    """Cost C_J of branch j of every trunk against joint mode j of the K_M interactive agents.

    :param branch_xy: [B, M, M_J, T - t_b, 2] ego branches.
    :param agent_xy: [B, A, Mp, T, 2] marginal predictions.
    :param agent_logits: [B, A, Mp] marginal mode logits.
    :param agent_valid: [B, A] bool.
    :param ego_topology: [B, M, A] the ego's topology logits (ranks the interactive agents).
    :param num_interactive: K_M.
    :param radius: optional phi cut-off [m].
    :return: (cost [B, M, M_J], joint-mode probabilities [B, M_J], renormalised over the kept
        joint modes); zeros with no other agent.
    """
    b, m, num_branches, tail, _ = branch_xy.shape
    if agent_xy.shape[1] < 2:
        zero = branch_xy.new_zeros(b, m, num_branches) + 0.0 * branch_xy.sum()
        return zero, branch_xy.new_full((b, num_branches), 1.0 / num_branches)
    index, valid = select_interactive_agents(ego_topology, agent_valid, num_interactive)  # [B, K]
    modes, steps = agent_xy.shape[2], agent_xy.shape[3]
    inter_xy = agent_xy.gather(1, index[:, :, None, None, None].expand(-1, -1, modes, steps, 2))
    inter_logits = agent_logits.gather(1, index[..., None].expand(-1, -1, modes))
    joint = recombine_joint(inter_logits, valid, num_branches)
    joint_xy = gather_joint_trajectories(inter_xy, joint.modes)  # [B, J, K, T, 2]
    # The kept joint modes' probabilities, renormalised so that the cost's scale does not shrink
    # with the number of interactive agents; slots without a joint outcome weigh 0.
    joint_prob = joint.prob / joint.prob.sum(-1, keepdim=True).clamp(min=1e-12)
    joint_tail = joint_xy[:, :, :, steps - tail:]  # [B, J, K, T-tb, 2]
    diff = branch_xy[:, :, :, None] - joint_tail[:, None]  # [B, M, J, K, T-tb, 2]
    dist = diff.norm(dim=-1).masked_fill(~valid[:, None, None, :, None], FAR_DISTANCE)
    nearest = dist.amin(dim=3)  # [B, M, J, T-tb]
    phi = repulsive_cost(nearest, radius).mean(-1) * valid.any(dim=1).to(nearest.dtype)[:, None, None]
    return phi, joint_prob


def contingency_cost(
    layer: Dict[str, Tensor], agent_valid: Tensor, config: LossConfig
) -> Tuple[Tensor, Tensor]:
    """C_M (worst case of each trunk against all marginal predictions up to t_b) and
    sum_j P_j C_J (each branch against the recombined joint predictions), means over trunks and batch.

    :param layer: one layer's model outputs.
    :param agent_valid: [B, A] bool.
    :param config: loss options.
    :return: (marginal cost, joint cost), scalars.
    """
    agent_xy = layer["agent_traj"][..., 0:2].detach()
    marginal = trunk_marginal_cost(layer["trunk"][..., 0:2], agent_xy, agent_valid, config.repulsive_radius)
    joint, joint_prob = branch_joint_cost(
        layer["branch"][..., 0:2], agent_xy, layer["agent_logits"].detach(), agent_valid,
        layer["topo_agent_logits"][:, 0], config.num_interactive, config.repulsive_radius,
    )
    return marginal.mean(), (joint * joint_prob[:, None, :]).sum(-1).mean()


def _targets(batch: Dict[str, Tensor], num_agents: int, num_future: int) -> Tuple[Tensor, Tensor]:
    for key in ("agent_future", "agent_future_mask", "topo_agent", "topo_map"):
        if key not in batch:
            raise LossInputError(f"batch is missing target '{key}'")
    future, mask = batch["agent_future"], batch["agent_future_mask"]
    if future.dim() != 4 or future.shape[1] != num_agents or future.shape[2] != num_future:
        raise LossInputError(
            f"batch['agent_future'] has shape {tuple(future.shape)}, expected [B, {num_agents}, {num_future}, 3]"
        )
    if tuple(mask.shape) != tuple(future.shape[:3]):
        raise LossInputError(
            f"batch['agent_future_mask'] has shape {tuple(mask.shape)}, expected {tuple(future.shape[:3])}"
        )
    mask = mask.bool()
    # Masked steps may hold anything (even NaN); zero them so that masked products stay finite.
    return future.masked_fill(~mask.unsqueeze(-1), 0.0), mask


def layer_losses(
    layer: Dict[str, Tensor], batch: Dict[str, Tensor], agent_valid: Tensor, map_valid: Tensor, config: LossConfig
) -> Dict[str, Tensor]:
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
    nll = gaussian_nll(best_traj, gt_xy, fmask)  # [B, A]
    cls = F.cross_entropy(layer["agent_logits"].reshape(b * a, m), best.reshape(-1), reduction="none").reshape(b, a)
    head = heading_error(best_traj, gt_h, fmask)
    others = has_future.clone()
    others[:, 0] = False
    ego_has = has_future[:, 0]
    agent_nll, agent_cls, agent_head = _masked_mean(nll, others), _masked_mean(cls, others), _masked_mean(head, others)
    best_ade = ade.gather(2, best.unsqueeze(-1)).squeeze(-1)  # [B, A]
    agent_ade = _masked_mean(best_ade, others)
    ego_marginal = _masked_mean(
        nll[:, 0] + cls[:, 0] + config.heading_weight * head[:, 0] + config.ade_weight * best_ade[:, 0], ego_has
    )

    # Ego plans: WTA over the M x M_J full plans.
    plan = layer["plan"]  # [B, MP, T, 6]
    ego_mask = fmask[:, 0]  # [B, T]
    plan_ade = average_displacement(plan[..., 0:2], gt_xy[:, 0], ego_mask)  # [B, MP]
    best_plan = plan_ade.argmin(-1)  # [B]
    best_plan_traj = plan[torch.arange(b), best_plan]  # [B, T, 6]
    ego_nll = _masked_mean(gaussian_nll(best_plan_traj, gt_xy[:, 0], ego_mask), ego_has)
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
    col_mask = agent_valid.unsqueeze(1) & ~torch.eye(a, dtype=torch.bool, device=row.device).unsqueeze(0)
    topo_agent = _masked_mean(
        topology_bce(row, batch["topo_agent"].to(row.dtype), col_mask.expand(b, -1, -1), config.focal_gamma,
                     config.topology_reduction),
        has_future,
    )
    map_logits = layer["topo_map_logits"]  # [B, A, M, P]
    p = map_logits.shape[-1]
    if tuple(batch["topo_map"].shape) != (b, a, p):
        raise LossInputError(f"batch['topo_map'] has shape {tuple(batch['topo_map'].shape)}, expected {(b, a, p)}")
    map_row = map_logits.gather(2, best_mode[..., None, None].expand(-1, -1, 1, p)).squeeze(2)  # [B, A, P]
    topo_map = _masked_mean(
        topology_bce(map_row, batch["topo_map"].to(map_row.dtype), map_valid.unsqueeze(1).expand(-1, a, -1),
                     config.focal_gamma, config.topology_reduction),
        has_future,
    )

    marginal_cost, joint_cost = contingency_cost(layer, agent_valid, config)

    imitation = (
        ego_nll + ego_cls + config.heading_weight * ego_head + config.ade_weight * ego_ade
        + agent_nll + agent_cls + config.heading_weight * agent_head + config.ade_weight * agent_ade
        + config.ego_marginal_weight * ego_marginal
    )
    topology = topo_agent + topo_map
    contingency = marginal_cost + joint_cost
    total = imitation + config.topology_weight * topology + config.contingency_weight * contingency
    return {
        "ego_nll": ego_nll, "ego_cls": ego_cls, "ego_heading": ego_head, "ego_ade": ego_ade,
        "ego_marginal": ego_marginal,
        "agent_nll": agent_nll, "agent_cls": agent_cls, "agent_heading": agent_head, "agent_ade": agent_ade,
        "topo_agent": topo_agent, "topo_map": topo_map,
        "contingency_marginal": marginal_cost, "contingency_joint": joint_cost,
        "imitation": imitation, "topology": topology, "contingency": contingency, "total": total,
    }


def betop_loss(
    outputs: Dict[str, Any], batch: Dict[str, Tensor], config: Optional[LossConfig] = None
) -> Dict[str, Tensor]:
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
    "LossConfig", "LossInputError", "betop_loss", "layer_losses", "contingency_cost",
    "trunk_marginal_cost", "branch_joint_cost",
    "gaussian_nll", "average_displacement", "topology_bce", "repulsive_cost",
]
