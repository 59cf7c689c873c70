"""The short-term safety costs of BeTop's contingency planning, shared by the loss and the scorer.

Distances between the ego and other agents are *footprint clearances* by default: each box is
covered by :data:`NUM_DISCS` discs along its heading (ego's from the vehicle parameters, its
poses being rear-axle poses; an agent's from its present length and width, its poses box
centres), and the clearance is the gap between the two covers (0 when they overlap). The cover
is a little wider than the box (by ~0.3 m for the Pacifica), so it errs on the safe side. Without
sizes (``agent_size=None``) the distance is the plain distance of the given points (the ego's
rear axle to the agents' box centres: the training loss's, the authors'; the planner's scorer
always passes sizes).

The repulsive potential is phi(d) = 1 / (1 + d), cut off to 0 beyond ``radius`` (the authors'
code: 3 m). Both ``C_M`` (each trunk against every other agent's marginal modes, worst case per
step) and ``C_J`` (branch j against joint mode j of the K_M interactive agents) are built from
the per-step nearest clearances returned here; the loss uses both, the planner's scorer ``C_M``
(``training/losses.py``, ``planners/betop/cost.py``).
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.topology.joint import gather_joint_trajectories, recombine_joint, select_interactive_agents

# [m] distance assigned to masked prediction entries: far enough that phi is ~0 and beyond any cut-off.
FAR_DISTANCE = 1.0e4
# Discs covering a box along its length: 3 keeps the cover within ~0.3 m of a car's sides.
NUM_DISCS = 3
# [m^2] keeps the gradient of a distance finite where two disc centres coincide.
_EPS2 = 1e-9


def repulsive_cost(distance: Tensor, radius: Optional[float]) -> Tensor:
    """Repulsive potential phi = 1 / (1 + d), optionally cut off beyond ``radius``.

    :param distance: [...] distances [m] (>= 0).
    :param radius: [m] cut-off or None.
    :return: [...] phi.
    """
    phi = 1.0 / (1.0 + distance)
    if radius is not None:
        phi = phi * (distance < radius).to(phi.dtype)
    return phi


def clearance_cost(nearest: Tensor, radius: Optional[float]) -> Tensor:
    """:param nearest: [...] per-step nearest distances (FAR_DISTANCE where no agent counts).
    :param radius: phi cut-off [m] or None.
    :return: [...] phi, 0 at the entries without any agent."""
    return repulsive_cost(nearest, radius) * (nearest < FAR_DISTANCE).to(nearest.dtype)


def disc_cover(length: Tensor, width: Tensor, num_discs: int = NUM_DISCS) -> Tuple[Tensor, Tensor]:
    """Discs covering boxes: centres along the heading, relative to the box centre.

    :param length: [...] box lengths [m] (>= 0).
    :param width: [...] box widths [m] (>= 0).
    :param num_discs: discs per box.
    :return: (offsets [..., n] along the heading, radius [...]).
    """
    piece = length / num_discs
    index = torch.arange(num_discs, dtype=length.dtype, device=length.device) + 0.5
    offsets = index * piece.unsqueeze(-1) - (length / 2.0).unsqueeze(-1)
    return offsets, torch.sqrt((width / 2.0) ** 2 + (piece / 2.0) ** 2)


def ego_disc_cover(vehicle: VehicleParameters, like: Tensor) -> Tuple[Tensor, float]:
    """The ego's discs relative to its rear axle.

    :param vehicle: ego geometry.
    :param like: a tensor giving dtype and device.
    :return: (offsets [n] along the heading from the rear axle, radius).
    """
    length = torch.tensor(vehicle.length, dtype=like.dtype, device=like.device)
    offsets, radius = disc_cover(length, torch.tensor(vehicle.width, dtype=like.dtype, device=like.device))
    return offsets + vehicle.rear_axle_to_center, float(radius)


def footprint_clearance(ego: Tensor, agents: Tensor, agent_size: Tensor, vehicle: VehicleParameters = PACIFICA) -> Tensor:
    """Gap between the ego's and the agents' disc covers.

    :param ego: [..., L, 3] ego rear-axle poses (x, y, heading) along a sequence axis L (time).
    :param agents: [..., L, 3] agent box-centre poses, broadcastable against ``ego``.
    :param agent_size: [..., 2] agent (length, width), broadcastable against ``agents[..., 0]``.
    :param vehicle: ego geometry.
    :return: [..., L] clearance [m], >= 0.
    """
    if ego.dim() < 2 or agents.dim() < 2:
        raise ValueError(f"ego and agent poses need a sequence axis ([..., L, 3]), got {tuple(ego.shape)} and {tuple(agents.shape)}")
    e_off, e_rad = ego_disc_cover(vehicle, ego)
    if agent_size.dim() == 1:
        agent_size = agent_size[None]
    a_off, a_rad = disc_cover(agent_size[..., 0], agent_size[..., 1])  # [..., L', n], [..., L']
    # disc centres per coordinate with the disc axis before the sequence axis ([..., n, L]), so that
    # the pair arithmetic ([..., ne, na, L]) runs along whole sequences: with the disc axes last
    # each broadcast kernel ran over rows of 3 and took most of the step's clearance time
    e_x = ego[..., 0].unsqueeze(-2) + e_off[:, None] * torch.cos(ego[..., 2]).unsqueeze(-2)
    e_y = ego[..., 1].unsqueeze(-2) + e_off[:, None] * torch.sin(ego[..., 2]).unsqueeze(-2)
    a_off = a_off.movedim(-1, -2)  # [..., n, L']
    a_x = agents[..., 0].unsqueeze(-2) + a_off * torch.cos(agents[..., 2]).unsqueeze(-2)
    a_y = agents[..., 1].unsqueeze(-2) + a_off * torch.sin(agents[..., 2]).unsqueeze(-2)
    dx = e_x.unsqueeze(-2) - a_x.unsqueeze(-3)
    dy = e_y.unsqueeze(-2) - a_y.unsqueeze(-3)
    # sqrt is monotonic: take it once, after the minimum over the disc pairs
    centre = torch.sqrt((dx * dx + dy * dy).amin(dim=(-3, -2)) + _EPS2)  # [..., L]
    return (centre - e_rad - a_rad).clamp(min=0.0)


def _distance(ego: Tensor, agents: Tensor, agent_size: Optional[Tensor], vehicle: VehicleParameters) -> Tensor:
    """Footprint clearance with sizes; without, the distance of the xy points (legacy)."""
    if agent_size is None:
        return (ego[..., :2] - agents[..., :2]).norm(dim=-1)
    return footprint_clearance(ego, agents, agent_size, vehicle)


def trunk_marginal_clearance(
    trunk: Tensor,
    agents: Tensor,
    agent_valid: Tensor,
    agent_size: Optional[Tensor] = None,
    vehicle: VehicleParameters = PACIFICA,
) -> Tensor:
    """Per trunk step, the nearest distance to any other valid agent's marginal modes.

    :param trunk: [B, M, t_b, 3] ego trunk poses (x, y, heading); [..., 2] without sizes.
    :param agents: [B, A, Mp, >= t_b, 3] marginal predictions (slot 0, the ego, is ignored).
    :param agent_valid: [B, A] bool.
    :param agent_size: [B, A, 2] (length, width), or None for point distances.
    :param vehicle: ego geometry.
    :return: [B, M, t_b] distances (FAR_DISTANCE with no other valid agent).
    """
    tb = trunk.shape[2]
    others = agents[:, 1:, :, :tb]  # [B, A-1, Mp, tb, C]
    if others.shape[1] == 0:
        return trunk.new_full(trunk.shape[:3], FAR_DISTANCE) + 0.0 * trunk[..., 0]
    size = None if agent_size is None else agent_size[:, None, 1:, None, None]  # [B, 1, A-1, 1, 1, 2]
    dist = _distance(trunk[:, :, None, None], others[:, None], size, vehicle)  # [B, M, A-1, Mp, tb]
    dist = dist.masked_fill(~agent_valid[:, None, 1:, None, None], FAR_DISTANCE)
    return dist.flatten(2, 3).amin(dim=2)


def trunk_marginal_cost(
    trunk: Tensor,
    agents: Tensor,
    agent_valid: Tensor,
    radius: Optional[float] = None,
    agent_size: Optional[Tensor] = None,
    vehicle: VehicleParameters = PACIFICA,
) -> Tensor:
    """Worst-case short-term cost C_M of each ego trunk: phi at the nearest agent mode, mean over steps.

    The scorer's short-term cost (the loss reduces :func:`trunk_marginal_clearance` its own way).

    :param trunk: see :func:`trunk_marginal_clearance`.
    :param agents: see :func:`trunk_marginal_clearance`.
    :param agent_valid: [B, A] bool.
    :param radius: optional phi cut-off [m].
    :param agent_size: [B, A, 2] or None.
    :param vehicle: ego geometry.
    :return: [B, M] (0 with no other agent).
    """
    nearest = trunk_marginal_clearance(trunk, agents, agent_valid, agent_size, vehicle)
    return clearance_cost(nearest, radius).mean(-1)


def branch_joint_clearance(
    branch: Tensor,
    agents: Tensor,
    agent_logits: Tensor,
    agent_valid: Tensor,
    ego_topology: Tensor,
    num_interactive: int,
    agent_size: Optional[Tensor] = None,
    vehicle: VehicleParameters = PACIFICA,
) -> Tuple[Tensor, Tensor]:
    """Per branch step, the nearest distance of branch j to the K_M interactive agents in joint mode j.

    :param branch: [B, M, M_J, T - t_b, 3] ego branches ([..., 2] without sizes).
    :param agents: [B, A, Mp, T, 3] marginal predictions.
    :param agent_logits: [B, A, Mp] marginal mode logits.
    :param agent_valid: [B, A] bool.
    :param ego_topology: [B, M, A] the ego's topology logits (ranks the interactive agents).
    :param num_interactive: K_M.
    :param agent_size: [B, A, 2] or None.
    :param vehicle: ego geometry.
    :return: (distances [B, M, M_J, T - t_b] (FAR_DISTANCE with no interactive agent), joint-mode
        probabilities [B, M_J], renormalised over the kept joint modes).
    """
    b, m, num_branches, tail, _ = branch.shape
    if agents.shape[1] < 2:
        far = branch.new_full((b, m, num_branches, tail), FAR_DISTANCE) + 0.0 * branch[..., 0]
        return far, branch.new_full((b, num_branches), 1.0 / num_branches)
    index, valid = select_interactive_agents(ego_topology, agent_valid, num_interactive)  # [B, K]
    modes, steps, channels = agents.shape[2], agents.shape[3], agents.shape[4]
    inter = agents.gather(1, index[:, :, None, None, None].expand(-1, -1, modes, steps, channels))
    inter_logits = agent_logits.gather(1, index[..., None].expand(-1, -1, modes))
    joint = recombine_joint(inter_logits, valid, num_branches)
    joint_traj = gather_joint_trajectories(inter, joint.modes)  # [B, J, K, T, C]
    # The kept joint modes' probabilities, renormalised so that the cost's scale does not shrink
    # with the number of interactive agents; slots without a joint outcome weigh 0.
    joint_prob = joint.prob / joint.prob.sum(-1, keepdim=True).clamp(min=1e-12)
    joint_tail = joint_traj[:, :, :, steps - tail :]  # [B, J, K, T-tb, C]
    size = None
    if agent_size is not None:
        size = agent_size.gather(1, index[..., None].expand(-1, -1, 2))[:, None, None, :, None]  # [B, 1, 1, K, 1, 2]
    dist = _distance(branch[:, :, :, None], joint_tail[:, None], size, vehicle)  # [B, M, J, K, T-tb]
    dist = dist.masked_fill(~valid[:, None, None, :, None], FAR_DISTANCE)
    return dist.amin(dim=3), joint_prob


def branch_joint_cost(
    branch: Tensor,
    agents: Tensor,
    agent_logits: Tensor,
    agent_valid: Tensor,
    ego_topology: Tensor,
    num_interactive: int,
    radius: Optional[float] = None,
    agent_size: Optional[Tensor] = None,
    vehicle: VehicleParameters = PACIFICA,
) -> Tuple[Tensor, Tensor]:
    """Cost C_J of branch j of every trunk against joint mode j: phi at the nearest agent, mean over steps.

    :param branch: see :func:`branch_joint_clearance`.
    :param agents: see :func:`branch_joint_clearance`.
    :param agent_logits: [B, A, Mp].
    :param agent_valid: [B, A] bool.
    :param ego_topology: [B, M, A].
    :param num_interactive: K_M.
    :param radius: optional phi cut-off [m].
    :param agent_size: [B, A, 2] or None.
    :param vehicle: ego geometry.
    :return: (cost [B, M, M_J], joint-mode probabilities [B, M_J]); zeros with no other agent.
    """
    nearest, joint_prob = branch_joint_clearance(branch, agents, agent_logits, agent_valid, ego_topology, num_interactive, agent_size, vehicle)
    return clearance_cost(nearest, radius).mean(-1), joint_prob


__all__ = [
    "FAR_DISTANCE",
    "NUM_DISCS",
    "repulsive_cost",
    "clearance_cost",
    "disc_cover",
    "ego_disc_cover",
    "footprint_clearance",
    "trunk_marginal_clearance",
    "trunk_marginal_cost",
    "branch_joint_clearance",
    "branch_joint_cost",
]
