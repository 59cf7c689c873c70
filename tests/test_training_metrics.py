"""Validation metrics on hand-built cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from betop_planner.training.metrics import (
    MetricAccumulator,
    PredictionBatch,
    constant_velocity_positions,
    mode_spread,
    roc_auc,
    topology_accuracy,
    trajectory_errors,
)


def _line(speed: float, steps: int = 4, lateral: float = 0.0) -> np.ndarray:
    t = np.arange(1, steps + 1, dtype=float)
    return np.stack([speed * t, np.full(steps, lateral)], -1)  # [T, 2]


def test_min_ade_fde_pick_the_best_mode():
    target = _line(1.0)[None]  # [1, 4, 2]
    pred = np.stack([_line(1.0, lateral=3.0), _line(1.5)])[None]  # mode 0 offset 3 m, mode 1 too fast
    err = trajectory_errors(pred, target, np.ones((1, 4), bool))
    # mode 1 errors 0.5, 1, 1.5, 2 -> ADE 1.25, FDE 2; mode 0 errors all 3
    assert err.min_ade[0] == pytest.approx(1.25)
    assert err.min_fde[0] == pytest.approx(2.0)
    assert not err.miss[0]  # 2.0 is not more than 2 m
    err_tight = trajectory_errors(pred, target, np.ones((1, 4), bool), miss_threshold=1.9)
    assert err_tight.miss[0]


def test_masks_and_fde_step():
    target = np.stack([_line(1.0), _line(2.0)])  # [2, 4, 2]
    pred = np.stack([_line(1.0), _line(2.0)])[:, None] + np.array([0.0, 1.0])  # every step 1 m off laterally
    mask = np.array([[True, True, False, False], [False, False, False, False]])
    err = trajectory_errors(pred, target, mask)
    assert err.ade_valid.tolist() == [True, False]
    assert err.min_ade[0] == pytest.approx(1.0) and np.isnan(err.min_ade[1])
    assert err.fde_valid.tolist() == [False, False]  # the last step is masked in both
    err = trajectory_errors(pred, target, mask, fde_step=1)
    assert err.fde_valid.tolist() == [True, False] and err.min_fde[0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="disagree"):
        trajectory_errors(pred, target[:, :3], mask)


def test_auc_and_accuracy_known_values():
    assert roc_auc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert roc_auc([1.0, 2.0, 3.0], [0, 1, 1]) == pytest.approx(1.0)
    assert roc_auc([3.0, 2.0, 1.0], [0, 1, 1]) == pytest.approx(0.0)
    assert roc_auc([0.5, 0.5], [0, 1]) == pytest.approx(0.5)  # a tie counts half
    assert np.isnan(roc_auc([0.1, 0.2], [1, 1]))
    assert topology_accuracy([-1.0, 2.0, 0.5, -0.1], [0, 1, 0, 1]) == pytest.approx(0.5)


def test_accumulator_means_over_samples_not_batches():
    acc = MetricAccumulator(miss_threshold=2.0)
    t = _line(1.0)[None]
    ones = np.ones((1, 4), bool)
    acc.update(PredictionBatch(t[:, None] + [0.0, 3.0], t, ones))  # ADE 3, a miss
    two = np.concatenate([t, t])
    acc.update(PredictionBatch(two[:, None], two, np.ones((2, 4), bool)))  # two perfect samples
    out = acc.compute()
    assert out["ego_minADE"] == pytest.approx(1.0)  # (3 + 0 + 0) / 3, not mean of batch means (1.5)
    assert out["ego_miss_rate"] == pytest.approx(1 / 3)
    acc.reset()
    assert acc.compute() == {}


def test_accumulator_agents_topology_and_top1():
    b, a, m, steps = 1, 3, 2, 4
    target = np.stack([_line(1.0), _line(2.0), _line(3.0)])[None]  # [1, 3, 4, 2]
    preds = np.repeat(target[:, :, None], m, axis=2).copy()  # [1, 3, 2, 4, 2]
    preds[0, 1, :, :, 1] += 4.0  # agent 1: every mode 4 m off -> a miss
    mask = np.ones((b, a, steps), bool)
    mask[0, 2] = False  # agent 2: an empty slot
    plans = np.stack([_line(1.0, lateral=1.0), _line(1.0)])[None]  # best plan is the second
    acc = MetricAccumulator()
    acc.update(
        PredictionBatch(
            plans,
            target[:, 0],
            mask[:, 0],
            ego_plan_scores=np.array([[0.9, 0.1]]),  # but the first is the most confident
            agent_preds=preds[:, 1:],
            agent_target=target[:, 1:],
            agent_target_mask=mask[:, 1:],
            agent_scores=np.array([[[0.0, 1.0], [0.0, 1.0]]]),
            topo_logits=np.array([[2.0, -1.0, 5.0]]),
            topo_labels=np.array([[1.0, 1.0, 0.0]]),
            topo_mask=np.array([[True, True, False]]),
        )
    )
    out = acc.compute()
    assert out["ego_minADE"] == pytest.approx(0.0) and out["ego_top1_ADE"] == pytest.approx(1.0)
    assert out["agent_minADE"] == pytest.approx(4.0) and out["agent_miss_rate"] == pytest.approx(1.0)
    assert out["topo_accuracy"] == pytest.approx(0.5) and np.isnan(out["topo_auc"])
    # the two plans are 1 m apart laterally: each is 0.5 m from their mean; the agents' modes coincide
    assert out["ego_spread_3s"] == pytest.approx(0.5) and out["agent_spread_8s"] == pytest.approx(0.0)


def test_mode_spread_detects_collapse():
    base = _line(1.0, steps=40)  # [T, 2]
    collapsed = np.repeat(base[None, None], 6, axis=1)  # [1, 6, T, 2] six equal modes
    assert mode_spread(collapsed, -1)[0] == pytest.approx(0.0)
    fan = collapsed.copy()
    fan[0, :, :, 1] += np.arange(6)[:, None] * 2.0 - 5.0  # laterals -5, -3, ..., 5 m
    assert mode_spread(fan, -1)[0] == pytest.approx(np.mean(np.abs(np.arange(6) * 2.0 - 5.0)))
    # the step picks the time: a fan that opens only after step 10 has no spread at step 5
    late = collapsed.copy()
    late[0, :, 10:, 1] += np.arange(6)[:, None] * 1.0
    assert mode_spread(late, 5)[0] == pytest.approx(0.0) and mode_spread(late, 20)[0] > 1.0


def test_constant_velocity_positions():
    pos = constant_velocity_positions(np.array([[2.0, -1.0]]), 3, dt=0.5)
    np.testing.assert_allclose(pos[0, 0], [[1.0, -0.5], [2.0, -1.0], [3.0, -1.5]])


def test_agent_top1_uses_the_highest_scored_mode():
    target = _line(1.0)[None, None]  # [B=1, A=1, T, 2]
    preds = np.repeat(target[:, :, None], 2, axis=2).copy()  # [1, 1, M=2, T, 2]
    preds[0, 0, 1, :, 1] += 3.0  # mode 1 is 3 m to the side
    mask = np.ones((1, 1, 4), bool)
    ego = _line(1.0)[None]
    for scores, top1 in (([[[2.0, 1.0]]], 0.0), ([[[1.0, 2.0]]], 3.0)):
        acc = MetricAccumulator()
        acc.update(
            PredictionBatch(
                ego[:, None], ego, mask[:, 0], agent_preds=preds, agent_target=target, agent_target_mask=mask, agent_scores=np.array(scores)
            )
        )
        out = acc.compute()
        assert out["agent_minADE"] == pytest.approx(0.0) and out["agent_top1_ADE"] == pytest.approx(top1)


def test_trunk_choice_errors_split_the_top1_gap():
    """2 trunks x 2 branches: the single most probable plan is in trunk 0, but trunk 1 holds more
    probability in total, and its better branch is the truth; trunk 0's plans are 1 and 2 m off."""
    target = _line(1.0)[None]  # [1, 4, 2]
    plans = np.stack(
        [
            _line(1.0, lateral=1.0),
            _line(1.0, lateral=2.0),  # trunk 0
            _line(1.0, lateral=5.0),
            _line(1.0),  # trunk 1: its second branch is exact
        ]
    )[None]  # [1, 4, 4, 2]
    log_probs = np.log(np.array([[0.40, 0.05, 0.30, 0.25]]))  # p(trunk 0) = 0.45 < p(trunk 1) = 0.55
    acc = MetricAccumulator()
    acc.update(PredictionBatch(plans, target, np.ones((1, 4), bool), ego_plan_scores=log_probs, ego_num_branches=2))
    out = acc.compute()
    assert out["ego_minADE"] == pytest.approx(0.0)
    assert out["ego_top1_ADE"] == pytest.approx(1.0)  # the single best plan: trunk 0, branch 0
    assert out["ego_top1_trunk_minADE"] == pytest.approx(0.0)  # the best trunk's best branch
    assert out["ego_top1_trunk_miss_rate"] == pytest.approx(0.0)
    without = MetricAccumulator()
    without.update(PredictionBatch(plans, target, np.ones((1, 4), bool), ego_plan_scores=log_probs))
    assert "ego_top1_trunk_minADE" not in without.compute()
    with pytest.raises(ValueError, match="ego_num_branches"):
        acc.update(PredictionBatch(plans, target, np.ones((1, 4), bool), ego_plan_scores=log_probs, ego_num_branches=3))
