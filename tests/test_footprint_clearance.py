"""The disc-cover clearance against a direct loop over disc pairs (``model/costs.py``)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from betop_planner.common.vehicle import PACIFICA
from betop_planner.model.costs import (
    FAR_DISTANCE,
    NUM_DISCS,
    footprint_clearance,
    trunk_marginal_clearance,
)


def _loop_clearance(ego: np.ndarray, agent: np.ndarray, size: np.ndarray) -> float:
    """One ego pose against one agent pose: the minimum gap over the 3 x 3 disc pairs, written
    out pair by pair (float64)."""

    def discs(x, y, heading, length, width, shift):
        piece = length / NUM_DISCS
        radius = np.hypot(width / 2.0, piece / 2.0)
        offsets = [(i + 0.5) * piece - length / 2.0 + shift for i in range(NUM_DISCS)]
        return [(x + o * np.cos(heading), y + o * np.sin(heading)) for o in offsets], radius

    e_discs, e_rad = discs(*ego, PACIFICA.length, PACIFICA.width, PACIFICA.rear_axle_to_center)
    a_discs, a_rad = discs(*agent, size[0], size[1], 0.0)
    gap = min(np.hypot(e[0] - a[0], e[1] - a[1]) for e, a in itertools.product(e_discs, a_discs))
    return max(gap - e_rad - a_rad, 0.0)


def _scene(seed: int, agents: int):
    g = torch.Generator().manual_seed(seed)
    trunk = torch.randn(1, 3, 7, 3, generator=g, dtype=torch.float64) * 6.0  # [B, M, t_b, 3]
    preds = torch.randn(1, agents, 2, 9, 3, generator=g, dtype=torch.float64) * 6.0  # [B, A, Mp, T, 3]
    size = torch.rand(1, agents, 2, generator=g, dtype=torch.float64) * 3.0 + 1.0  # [B, A, 2]
    return trunk, preds, size


@pytest.mark.parametrize("seed", [0, 1])
def test_trunk_clearance_is_the_nearest_disc_pair_gap_of_every_valid_agent(seed: int) -> None:
    trunk, preds, size = _scene(seed, agents=4)
    valid = torch.tensor([[True, True, False, True]])
    got = trunk_marginal_clearance(trunk, preds, valid, size).numpy()  # [1, M, t_b]
    for m, t in itertools.product(range(trunk.shape[1]), range(trunk.shape[2])):
        want = min(
            _loop_clearance(trunk[0, m, t].numpy(), preds[0, a, k, t].numpy(), size[0, a].numpy())
            for a in (1, 3)
            for k in range(preds.shape[2])  # slot 0 is the ego, slot 2 invalid
        )
        assert got[0, m, t] == pytest.approx(want, abs=1e-9)
    # the invalid agent, moved onto the trunk, changes nothing; made valid, it is the nearest
    preds[0, 2, :, :7] = trunk[0, 0]
    assert np.array_equal(trunk_marginal_clearance(trunk, preds, valid, size).numpy(), got)
    valid[0, 2] = True
    assert float(trunk_marginal_clearance(trunk, preds, valid, size)[0, 0].max()) == 0.0


def test_clearance_without_other_agents_is_far() -> None:
    trunk, preds, size = _scene(0, agents=2)
    valid = torch.tensor([[True, False]])
    assert bool((trunk_marginal_clearance(trunk, preds, valid, size) == FAR_DISTANCE).all())


def test_footprint_clearance_broadcasts_one_size_over_every_step() -> None:
    ego = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5]], dtype=torch.float64)  # [L, 3]
    agent = torch.tensor([[12.0, 1.0, 0.3], [12.0, 1.0, 0.3]], dtype=torch.float64)
    size = torch.tensor([4.0, 2.0], dtype=torch.float64)
    got = footprint_clearance(ego, agent, size)
    want = [_loop_clearance(ego[i].numpy(), agent[i].numpy(), size.numpy()) for i in range(2)]
    assert got.shape == (2,) and got.numpy() == pytest.approx(want, abs=1e-9)


def test_footprint_clearance_names_a_pose_without_a_sequence_axis() -> None:
    with pytest.raises(ValueError, match="sequence axis"):
        footprint_clearance(torch.zeros(3), torch.zeros(1, 3), torch.ones(2))
