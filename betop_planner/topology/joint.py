"""Joint-prediction recombination (paper appendix, "Efficient joint prediction recombination").

The ``K_M`` agents that interact most with ego (largest entries of ego's reasoned topology row,
max over ego's modes) are chosen; their marginal mode probabilities are combined into the
``M^K_M`` joint outcomes by broadcasting, and the ``N`` most probable joint outcomes are kept.
Probabilities come from a softmax of each agent's mode scores; the product of probabilities is
formed as a sum of log-probabilities (the same ordering, without underflow). Everything is
differentiable with respect to the scores.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import torch

DEFAULT_NUM_INTERACTIVE = 4  # K_M, the paper's planning setting


@dataclass(frozen=True)
class JointPrediction:
    """The most probable joint outcomes of the interactive agents.

    :param log_prob: [B, N] log joint probability (-inf in unused slots).
    :param prob: [B, N] joint probability (0 in unused slots).
    :param modes: [B, N, K] mode index of each interactive agent (0 for masked agents and unused slots).
    :param valid: [B, N] True where the slot holds a joint outcome.
    """

    log_prob: torch.Tensor
    prob: torch.Tensor
    modes: torch.Tensor
    valid: torch.Tensor


def select_interactive_agents(
    ego_topology: torch.Tensor,
    agent_mask: torch.Tensor,
    num_agents: int = DEFAULT_NUM_INTERACTIVE,
    exclude_ego: bool = True,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Indices of the agents ego interacts with most, by its reasoned topology.

    :param ego_topology: [B, A] or [B, M, A] ego's topology scores (logits or probabilities);
        with a mode axis the max over modes is used, as in the paper.
    :param agent_mask: [B, A] bool, slot holds an agent.
    :param num_agents: K_M.
    :param exclude_ego: never select slot 0 (ego itself).
    :return: (indices [B, K_M] int64, mask [B, K_M] bool); when fewer than K_M agents are valid the
        remaining slots are masked (their index points at a masked slot and must not be used).
    """
    if ego_topology.dim() == 3:
        ego_topology = ego_topology.max(dim=1).values
    if ego_topology.dim() != 2 or ego_topology.shape != agent_mask.shape:
        raise ValueError(f"ego_topology must be [B, A] or [B, M, A] matching agent_mask {tuple(agent_mask.shape)}, got {tuple(ego_topology.shape)}")
    if num_agents < 1:
        raise ValueError(f"num_agents must be >= 1, got {num_agents}")
    mask = agent_mask.to(torch.bool).clone()
    if exclude_ego:
        mask[:, 0] = False
    k = min(num_agents, mask.shape[1])
    scores = ego_topology.detach().to(torch.float64).masked_fill(~mask, float("-inf"))
    idx = _stable_top_k(scores, k)
    sel_mask = torch.gather(mask, 1, idx)
    if k < num_agents:  # fewer slots than requested: pad with masked entries
        pad = num_agents - k
        idx = torch.cat([idx, idx.new_zeros(idx.shape[0], pad)], 1)
        sel_mask = torch.cat([sel_mask, sel_mask.new_zeros(sel_mask.shape[0], pad)], 1)
    return idx, sel_mask


def _stable_top_k(scores: torch.Tensor, k: int) -> torch.Tensor:
    """:param scores: [B, A] float64 (-inf for excluded). :param k: count. :return: [B, k] indices, descending score, ties by lower index."""
    order = torch.sort(scores, dim=-1, descending=True, stable=True).indices
    return order[:, :k]


def recombine_joint(
    mode_scores: torch.Tensor,
    agent_mask: Optional[torch.Tensor] = None,
    num_joint: Optional[int] = None,
) -> JointPrediction:
    """The ``num_joint`` most probable joint mode combinations of K agents.

    :param mode_scores: [B, K, M] per-agent mode scores (logits); each agent's softmax over M
        gives its marginal mode probabilities.
    :param agent_mask: [B, K] bool, False for padded agents; a masked agent contributes
        probability 1 with mode 0 only, so it neither changes nor multiplies the outcomes.
    :param num_joint: N outcomes to keep (default M); slots beyond the number of distinct
        combinations are marked invalid.
    :return: the joint prediction, ordered by decreasing probability (ties: lower flat index,
        i.e. lexicographically smaller mode tuple).
    """
    if mode_scores.dim() != 3:
        raise ValueError(f"mode_scores must be [B, K, M], got {tuple(mode_scores.shape)}")
    b, k, m = mode_scores.shape
    if k < 1 or m < 1:
        raise ValueError(f"mode_scores needs K >= 1 agents and M >= 1 modes, got {tuple(mode_scores.shape)}")
    if agent_mask is None:
        agent_mask = torch.ones((b, k), dtype=torch.bool, device=mode_scores.device)
    if agent_mask.shape != (b, k):
        raise ValueError(f"agent_mask must be {(b, k)}, got {tuple(agent_mask.shape)}")
    n = m if num_joint is None else int(num_joint)
    if n < 1:
        raise ValueError(f"num_joint must be >= 1, got {n}")
    total = m**k

    keep = agent_mask.to(torch.bool)[..., None]  # [B, K, 1]
    # padded agents' scores may be garbage (NaN would poison the softmax backward): zero them first
    log_p = torch.log_softmax(torch.where(keep, mode_scores, torch.zeros_like(mode_scores)), dim=-1)  # [B, K, M]
    only_first = torch.full((m,), float("-inf"), dtype=log_p.dtype, device=log_p.device)
    only_first[0] = 0.0
    log_p = torch.where(keep, log_p, only_first)

    # broadcast agent n's log-probabilities along its own axis: [B, M, 1, ..] + [B, 1, M, ..] + ...
    joint = log_p.new_zeros((b,) + (1,) * k)
    for agent in range(k):
        shape = [b] + [1] * k
        shape[1 + agent] = m
        joint = joint + log_p[:, agent].reshape(shape)
    flat = joint.reshape(b, total)  # [B, M^K], flat index = row-major mode tuple

    kept = min(n, total)
    # sort is stable, so equal probabilities keep the lexicographic order of their mode tuples
    order = torch.sort(flat.detach(), dim=-1, descending=True, stable=True).indices[:, :kept]
    top_log = torch.gather(flat, 1, order)  # differentiable in mode_scores
    radix = m ** torch.arange(k - 1, -1, -1, device=order.device)  # [K]
    modes = (order[..., None] // radix) % m  # [B, kept, K]
    if kept < n:
        pad = n - kept
        top_log = torch.cat([top_log, top_log.new_full((b, pad), float("-inf"))], 1)
        modes = torch.cat([modes, modes.new_zeros((b, pad, k))], 1)
    valid = torch.isfinite(top_log)
    modes = torch.where(valid[..., None], modes, torch.zeros_like(modes))
    return JointPrediction(log_prob=top_log, prob=torch.exp(top_log), modes=modes, valid=valid)


def gather_joint_trajectories(trajectories: torch.Tensor, modes: torch.Tensor) -> torch.Tensor:
    """Pick each interactive agent's trajectory of the mode a joint outcome assigns to it.

    :param trajectories: [B, K, M, T, D] per-agent mode trajectories.
    :param modes: [B, N, K] mode indices from :func:`recombine_joint`.
    :return: [B, N, K, T, D] joint trajectories.
    """
    if trajectories.dim() != 5:
        raise ValueError(f"trajectories must be [B, K, M, T, D], got {tuple(trajectories.shape)}")
    b, k, m, t, d = trajectories.shape
    if modes.dim() != 3 or modes.shape[0] != b or modes.shape[2] != k:
        raise ValueError(f"modes must be [B={b}, N, K={k}], got {tuple(modes.shape)}")
    n = modes.shape[1]
    src = trajectories[:, None].expand(b, n, k, m, t, d)
    index = modes[..., None, None, None].expand(b, n, k, 1, t, d)
    return torch.gather(src, 3, index)[:, :, :, 0]
