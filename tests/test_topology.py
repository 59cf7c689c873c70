"""BeTop labels (braids, agent-map) and joint-prediction recombination."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from betop_planner.topology import (
    agent_map_labels,
    braid_labels,
    gather_joint_trajectories,
    recombine_joint,
    select_interactive_agents,
)

T = 40
TIME = np.arange(1, T + 1) * 0.1  # future sample times


def line(x0, y0, vx, vy):
    """[T, 2] constant-velocity future."""
    return np.stack([x0 + vx * TIME, y0 + vy * TIME], -1)


def labels(futures, present, valid=None, **kw):
    futures = np.asarray(futures, dtype=np.float64)[None]
    present = np.asarray(present, dtype=np.float64)[None]
    valid = np.ones(futures.shape[:3], bool) if valid is None else np.asarray(valid)[None]
    return braid_labels(futures, valid, present, **kw)[0]


# ---------------------------------------------------------------------------------------------
# braids
# ---------------------------------------------------------------------------------------------


def test_crossing_paths_both_see_a_braid():
    i = line(0, 0, 10, 0)  # east along y = 0
    j = line(20, -10, 0, 5)  # north across i's path, 20 m ahead
    e = labels([i, j], [[0, 0, 0], [20, -10, np.pi / 2]])
    assert e.tolist() == [[False, True], [True, False]]


def test_parallel_agents_do_not_braid():
    e = labels([line(0, 0, 10, 0), line(5, 3.5, 12, 0)], [[0, 0, 0], [5, 3.5, 0]])
    assert not e.any()


def test_far_apart_crossing_is_ignored():
    # j crosses i's line 60 m ahead while i is still far behind
    i, j = line(0, 0, 5, 0), line(60, -10, 0, 5)
    present = [[0, 0, 0], [60, -10, np.pi / 2]]
    assert not labels([i, j], present).any()
    assert labels([i, j], present, proximity=100.0)[0, 1]


def test_asymmetry():
    # i drives east and stops short of j's northbound path: in i's frame j passes from right to
    # left of i's strand; in j's frame i always stays on j's left
    i = np.stack([np.minimum(10 * TIME, 15.0), np.zeros(T)], -1)
    j = line(20, -10, 0, 5)
    e = labels([i, j], [[0, 0, 0], [20, -10, np.pi / 2]])
    assert e[0, 1] and not e[1, 0]


def test_stationary_agent_has_no_braids_of_its_own():
    i = np.stack([10.0 + 0.25 * TIME, np.zeros(T)], -1)  # creeps 1 m east in 4 s
    j = line(5, -10, 0, 5)  # walks north across i's lateral axis, 5 m behind i
    present = [[10, 0, 0], [5, -10, np.pi / 2]]
    e = labels([i, j], present)
    assert not e[0].any()  # i travels less than 3 m: no braid of its own
    assert not e[1, 0]  # i stays on j's right the whole time
    assert labels([i, j], present, min_travel=0.5)[0, 1]


def _lateral_pair(d):
    """i along x at y = 0, j at lateral offset d(t) moving with it."""
    x = 10 * TIME
    return np.stack([np.stack([x, np.zeros(T)], -1), np.stack([x, np.asarray(d, float)], -1)]), [[0, 0, 0], [0, 0, 0]]


def test_crossing_only_across_an_invalid_step_is_not_counted():
    d = np.where(np.arange(T) < 20, -1.0, 1.0)  # flips between samples 19 and 20
    fut, present = _lateral_pair(d)
    assert labels(fut, present)[0, 1]
    for gap in ([19], [20], [19, 20]):
        valid = np.ones((2, T), bool)
        valid[1, gap] = False
        assert not labels(fut, present, valid)[0, 1], gap
        valid = np.ones((2, T), bool)
        valid[0, gap] = False  # the gap may also be in i's own track
        assert not labels(fut, present, valid)[0, 1], gap


def test_invalid_samples_are_really_ignored_even_when_garbage():
    d = np.full(T, -1.0)
    d[10] = 5.0  # a spike to the other side ...
    fut, present = _lateral_pair(d)
    assert labels(fut, present)[0, 1]
    valid = np.ones((2, T), bool)
    valid[1, 10] = False  # ... that is not observed
    assert not labels(fut, present, valid)[0, 1]
    fut[1, 10] = np.nan  # non-finite samples count as invalid too
    assert not labels(fut, present)[0, 1]


def test_touch_and_pass_through_touch():
    touch = np.full(T, 1.0)
    touch[15] = 0.0  # comes to exactly 0 and goes back
    assert not labels(*_lateral_pair(touch))[0, 1]
    through = np.where(np.arange(T) < 15, -1.0, 1.0)
    through[15] = 0.0  # -, 0, +: one crossing through the touch point
    assert labels(*_lateral_pair(through))[0, 1]
    start_on = np.linspace(0.0, 2.0, T)  # starts exactly on i's strand, leaves to the left
    assert not labels(*_lateral_pair(start_on))[0, 1]
    # the same passage with the touch sample's successor unobserved: the run is broken at the
    # touch, the two sides lie in different runs, so no crossing
    valid = np.ones((2, T), bool)
    valid[1, 16] = False
    assert not labels(*_lateral_pair(through), valid=valid)[0, 1]
    valid = np.ones((2, T), bool)
    valid[1, 14] = False  # or its predecessor
    assert not labels(*_lateral_pair(through), valid=valid)[0, 1]


def test_diagonal_and_padding_are_zero():
    rng = np.random.default_rng(3)
    fut = rng.normal(0, 10, (2, 5, T, 2)).cumsum(2)
    valid = np.ones((2, 5, T), bool)
    valid[:, 4] = False  # a padded slot
    poses = np.concatenate([fut[:, :, 0], rng.uniform(-3, 3, (2, 5, 1))], -1)
    e = braid_labels(fut, valid, poses, proximity=1e3)
    assert not e[:, np.arange(5), np.arange(5)].any()
    assert not e[:, 4].any() and not e[:, :, 4].any()
    assert e.any()


def _random_scenes(rng, b=6, a=12, t=50):
    p0 = rng.uniform(-25, 25, (b, a, 2))
    h = rng.uniform(-np.pi, np.pi, (b, a))
    v = rng.uniform(0, 12, (b, a, 1))
    v[:, : a // 4] = 0.0  # some stationary agents
    w = rng.uniform(-0.4, 0.4, (b, a, 1))
    hh = h[..., None] + w * np.arange(1, t + 1) * 0.1
    step = np.stack([np.cos(hh), np.sin(hh)], -1) * v[..., None] * 0.1
    fut = p0[:, :, None] + step.cumsum(2)
    valid = rng.random((b, a, t)) > 0.05
    valid[:, -1] = False
    poses = np.concatenate([p0, h[..., None]], -1)
    return fut, valid, poses


def _reference_braids(fut, valid, poses, proximity=20.0, min_travel=3.0, tol=1e-3, gate="start", travel="path"):
    """The definition written as plain loops (slow, obviously right)."""
    b, a, t, _ = fut.shape
    out = np.zeros((b, a, a), bool)
    for k, i, j in itertools.product(range(b), range(a), range(a)):
        vi = valid[k, i]
        if i == j or not vi.any():
            continue
        if travel == "path":
            moved = sum(np.linalg.norm(fut[k, i, s + 1] - fut[k, i, s]) for s in range(t - 1) if vi[s] and vi[s + 1])
        else:
            moved = np.linalg.norm(fut[k, i, vi] - poses[k, i, :2], axis=-1).max()
        if moved <= min_travel:
            continue
        c, s = np.cos(poses[k, i, 2]), np.sin(poses[k, i, 2])

        def seen(step):
            return valid[k, i, step] and valid[k, j, step]

        def near(step):
            return seen(step) and np.hypot(*(fut[k, j, step] - fut[k, i, step])) <= proximity

        run_sides = set()
        for step in range(t - 1):
            active = near(step) and (seen(step + 1) if gate == "start" else near(step + 1))
            if not active:
                run_sides = set()
                continue
            for end in (step, step + 1):
                d = fut[k, j, end] - fut[k, i, end]
                lateral = c * d[1] - s * d[0]
                if abs(lateral) > tol:
                    run_sides.add(lateral > 0)
            if len(run_sides) == 2:
                out[k, i, j] = True
                break
    return out


def test_vectorised_labels_match_the_plain_definition():
    rng = np.random.default_rng(5)
    fut, valid, poses = _random_scenes(rng, b=3, a=9, t=40)
    valid &= rng.random(valid.shape) > 0.1  # more gaps: more pairs for the exact run test
    ref = _reference_braids(fut, valid, poses)
    assert 0 < ref.sum() < ref.size
    np.testing.assert_array_equal(braid_labels(fut, valid, poses), ref)
    for gate, travel in (("both", "displacement"), ("both", "path"), ("start", "displacement")):
        ref_v = _reference_braids(fut, valid, poses, gate=gate, travel=travel)
        np.testing.assert_array_equal(braid_labels(fut, valid, poses, proximity_gate=gate, travel=travel), ref_v)


def test_proximity_is_gated_on_the_interval_start():
    """The authors count an interval whose start sample is within 20 m even if its end is not."""
    # i drives east at 10 m/s; j crosses i's lateral axis far ahead, moving fast enough that it
    # is within 20 m at the sample before the crossing and outside it at the sample after
    tt = np.arange(1, 6) * 0.1
    i = np.stack([10.0 * tt, np.zeros(5)], -1)
    j = np.stack([np.full(5, 19.0), np.array([-1.0, -0.5, 30.0, 60.0, 90.0])], -1)
    fut = np.stack([i, j])[None]
    valid = np.ones((1, 2, 5), bool)
    poses = np.array([[[0.0, 0.0, 0.0], [19.0, -1.5, np.pi / 2]]])
    assert braid_labels(fut, valid, poses)[0, 0, 1]
    assert not braid_labels(fut, valid, poses, proximity_gate="both")[0, 0, 1]


def test_travel_is_path_length():
    """An agent that drives 2 m out and 2 m back travels 4 m (a mover), though it ends where it began."""
    tt = np.arange(1, 41) * 0.1
    x = 10.0 + np.where(tt < 2.0, tt, 4.0 - tt)  # 1 m/s out for 2 s, then back
    i = np.stack([x, np.zeros(40)], -1)
    j = line(11, -10, 0, 5)  # walks north across i's path
    present = [[10, 0, 0], [11, -10, np.pi / 2]]
    assert labels([i, j], present)[0, 1]
    assert not labels([i, j], present, travel="displacement")[0, 1]


def test_random_batches_hold_some_braids_but_not_everywhere():
    rng = np.random.default_rng(0)
    for _ in range(3):
        fut, valid, poses = _random_scenes(rng)
        assert 0 < braid_labels(fut, valid, poses).mean() < 0.5


def test_a_scene_labels_do_not_depend_on_its_batch():
    """Blocks of different sizes share scratch memory and the undecided pairs of all scenes are
    decided together: each scene must still get exactly its own labels."""
    rng = np.random.default_rng(7)
    fut, valid, poses = _random_scenes(rng, b=5, a=12, t=40)
    valid &= rng.random(valid.shape) > 0.15  # gaps: undecided pairs in several scenes
    valid[1, :3] = False  # a smaller block (movers only) after a full one
    valid[1, 9:] = False
    valid[2] = False  # an empty scene
    valid[3, 2:] = False  # two agents only
    batch = braid_labels(fut, valid, poses)
    for k in range(len(fut)):
        alone = braid_labels(fut[k : k + 1], valid[k : k + 1], poses[k : k + 1])[0]
        np.testing.assert_array_equal(batch[k], alone)
    np.testing.assert_array_equal(batch, _reference_braids(fut, valid, poses))
    assert batch[0].any() and batch[1].any() and not batch[2].any()


@pytest.mark.parametrize("theta, shift", [(1.1, (300.0, -50.0)), (-2.9, (-1e4, 2e4)), (np.pi / 2, (0.0, 0.0)), (0.4, (6e5, 4.2e6))])
def test_invariant_to_rotation_and_translation(theta, shift):
    rng = np.random.default_rng(1)
    fut, valid, poses = _random_scenes(rng)
    valid[::2, 0] = False  # slot 0 empty in some scenes (UTM-sized coordinates must still work)
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    fut2 = fut @ rot.T + shift
    poses2 = np.concatenate([poses[..., :2] @ rot.T + shift, poses[..., 2:] + theta], -1)
    np.testing.assert_array_equal(braid_labels(fut2, valid, poses2), braid_labels(fut, valid, poses))


def test_degenerate_sizes():
    assert braid_labels(np.zeros((0, 3, 5, 2)), np.zeros((0, 3, 5), bool), np.zeros((0, 3, 3))).shape == (0, 3, 3)
    assert not braid_labels(np.zeros((2, 1, 5, 2)), np.ones((2, 1, 5), bool), np.zeros((2, 1, 3))).any()


def test_braid_bad_input():
    with pytest.raises(ValueError, match="futures"):
        braid_labels(np.zeros((2, 3, 4)), np.ones((2, 3), bool), np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="present_poses"):
        braid_labels(np.zeros((1, 3, 4, 2)), np.ones((1, 3, 4), bool), np.zeros((1, 3, 2)))
    with pytest.raises(ValueError, match="proximity"):
        braid_labels(np.zeros((1, 3, 4, 2)), np.ones((1, 3, 4), bool), np.zeros((1, 3, 3)), proximity=0.0)


# ---------------------------------------------------------------------------------------------
# agent-map
# ---------------------------------------------------------------------------------------------


def _polylines(*ys, q=20, length=40.0):
    x = np.linspace(0, length, q)
    return np.stack([np.stack([x, np.full(q, y)], -1) for y in ys])[None]  # [1, P, Q, 2]


def test_agent_on_a_lane_labels_that_lane_only():
    polys = _polylines(0.0, 3.5, 20.0)
    fut = np.stack([line(0, 0.2, 5, 0), line(0, 2.2, 5, 0), line(0, 10.0, 5, 0)])[None]
    e = agent_map_labels(fut, np.ones(fut.shape[:3], bool), polys, np.ones(polys.shape[:3], bool))[0]
    assert e.tolist() == [[True, False, False], [False, True, False], [False, False, False]]


def test_lane_change_labels_both_lanes():
    y = np.clip((TIME - 1.0) * 2.0, 0.0, 3.5)
    fut = np.stack([5 * TIME, y], -1)[None, None]
    polys = _polylines(0.0, 3.5)
    e = agent_map_labels(fut, np.ones((1, 1, T), bool), polys, np.ones(polys.shape[:3], bool))[0]
    assert e.tolist() == [[True, True]]


def test_agent_map_respects_masks_and_bound():
    polys = _polylines(0.0, 3.5)
    y = np.where(np.arange(T) == 7, 3.4, 0.1)  # near lane 1 only at step 7
    fut = np.stack([5 * TIME, y], -1)[None, None]
    valid = np.ones((1, 1, T), bool)
    pmask = np.ones(polys.shape[:3], bool)
    assert agent_map_labels(fut, valid, polys, pmask)[0, 0].tolist() == [True, True]
    valid[0, 0, 7] = False
    assert agent_map_labels(fut, valid, polys, pmask)[0, 0].tolist() == [True, False]
    pmask[0, 0] = False  # lane 0 padded away: lane 1 is now nearest, 3.4 m away > 3 m
    assert agent_map_labels(fut, valid, polys, pmask)[0, 0].tolist() == [False, False]
    assert agent_map_labels(fut, valid, polys, pmask, distance_bound=3.5)[0, 0].tolist() == [False, True]


def test_agent_map_uses_segments_not_just_points():
    polys = _polylines(0.0, q=2, length=40.0)  # two points 40 m apart
    fut = np.tile([[20.0, 2.0]], (T, 1))[None, None]  # 2 m from the middle of the segment
    e = agent_map_labels(fut, np.ones((1, 1, T), bool), polys, np.ones((1, 1, 2), bool))
    assert e[0, 0, 0]


def _reference_agent_map(fut, valid, polys, pmask, bound=3.0):
    import shapely
    from shapely.geometry import LineString, Point

    b, a, t, _ = fut.shape
    out = np.zeros((b, a, polys.shape[1]), bool)
    for k in range(b):
        geoms = []
        for p in range(polys.shape[1]):
            parts = [Point(polys[k, p, q]) for q in np.nonzero(pmask[k, p])[0]]
            parts += [LineString(polys[k, p, q : q + 2]) for q in range(polys.shape[2] - 1) if pmask[k, p, q : q + 2].all()]
            geoms.append(shapely.union_all(parts) if parts else None)
        for i, step in itertools.product(range(a), range(t)):
            if not valid[k, i, step]:
                continue
            d = [np.inf if g is None else g.distance(Point(fut[k, i, step])) for g in geoms]
            best = int(np.argmin(d))
            if d[best] <= bound:
                out[k, i, best] = True
    return out


def test_agent_map_matches_the_plain_definition():
    rng = np.random.default_rng(2)
    b, a, p, q = 2, 4, 7, 6
    start = rng.uniform(-15, 15, (b, p, 1, 2))
    ang = rng.uniform(-np.pi, np.pi, (b, p, 1))
    polys = start + np.linspace(0, 15, q)[None, None, :, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    polys += rng.normal(0, 0.5, polys.shape)
    pmask = rng.random((b, p, q)) > 0.2
    pmask[:, -1] = False  # a padded polyline
    fut = rng.uniform(-15, 15, (b, a, 1, 2)) + np.cumsum(rng.normal(0, 0.8, (b, a, 25, 2)), 2)
    valid = rng.random((b, a, 25)) > 0.1
    ref = _reference_agent_map(fut, valid, polys, pmask)
    assert 0 < ref.sum()
    np.testing.assert_array_equal(agent_map_labels(fut, valid, polys, pmask), ref)


def test_agent_map_tie_goes_to_lower_index():
    polys = np.concatenate([_polylines(0.0), _polylines(0.0)], 1)  # identical polylines
    fut = line(0, 1.0, 5, 0)[None, None]
    e = agent_map_labels(fut, np.ones((1, 1, T), bool), polys, np.ones(polys.shape[:3], bool))[0, 0]
    assert e.tolist() == [True, False]


# ---------------------------------------------------------------------------------------------
# joint recombination
# ---------------------------------------------------------------------------------------------


def _brute_force(scores: np.ndarray, n: int):
    probs = np.exp(scores - scores.max(-1, keepdims=True))
    probs /= probs.sum(-1, keepdims=True)
    k, m = probs.shape
    combos = sorted(itertools.product(range(m), repeat=k), key=lambda c: -np.prod([probs[a, c[a]] for a in range(k)]))
    return [(np.prod([probs[a, c[a]] for a in range(k)]), c) for c in combos[:n]]


@pytest.mark.parametrize("k, m, n", [(4, 6, 6), (3, 4, 10), (2, 6, 36), (1, 6, 3)])
def test_recombination_matches_brute_force(k, m, n):
    g = torch.Generator().manual_seed(k * 100 + m)
    scores = torch.randn(5, k, m, generator=g, dtype=torch.float64) * 2.0
    out = recombine_joint(scores, num_joint=n)
    assert out.prob.shape == (5, n) and out.modes.shape == (5, n, k)
    for b in range(5):
        ref = _brute_force(scores[b].numpy(), n)
        np.testing.assert_allclose(out.prob[b].numpy(), [p for p, _ in ref], rtol=1e-9)
        assert [tuple(r) for r in out.modes[b].tolist()] == [c for _, c in ref]
    assert out.valid.all()


def test_recombination_masks_agents_and_pads_slots():
    g = torch.Generator().manual_seed(7)
    scores = torch.randn(2, 4, 6, generator=g, dtype=torch.float64)
    mask = torch.tensor([[True, False, True, False], [False, False, False, False]])
    out = recombine_joint(scores, mask, num_joint=40)
    ref = recombine_joint(scores[:1, [0, 2]], num_joint=40)
    # batch 0: the same as recombining the two valid agents alone; masked agents take mode 0
    np.testing.assert_allclose(out.prob[0].numpy(), ref.prob[0].numpy())
    assert torch.equal(out.modes[0][:, [0, 2]], ref.modes[0]) and not out.modes[0][:, [1, 3]].any()
    assert out.valid[0].sum() == 36 and not out.valid[0, 36:].any()
    # batch 1: no valid agent: one outcome of probability 1
    assert out.valid[1].sum() == 1 and out.prob[1, 0] == pytest.approx(1.0)
    assert torch.all(out.prob[~out.valid] == 0)


def test_recombination_is_differentiable_and_uses_probabilities():
    scores = torch.tensor([[[2.0, 0.0], [0.0, 1.0]]], requires_grad=True)
    out = recombine_joint(scores, num_joint=4)
    assert out.prob.sum().item() == pytest.approx(1.0)  # all 4 outcomes of a 2x2 joint
    out.prob[0, 0].backward()
    assert scores.grad is not None and torch.isfinite(scores.grad).all() and scores.grad.abs().sum() > 0
    # garbage in a padded agent's scores changes nothing and leaks no NaN into the gradient
    padded = torch.tensor([[[2.0, 0.0], [float("nan"), float("inf")]]], requires_grad=True)
    out_p = recombine_joint(padded, torch.tensor([[True, False]]), num_joint=2)
    np.testing.assert_allclose(out_p.prob.detach().numpy()[0], torch.softmax(torch.tensor([2.0, 0.0]), 0).numpy(), rtol=1e-6)
    out_p.prob.sum().backward()
    assert torch.isfinite(padded.grad).all()
    # shifting an agent's logits leaves the probabilities unchanged (softmax, not raw logits)
    shifted = recombine_joint(scores.detach() + torch.tensor([[[5.0], [-3.0]]]), num_joint=4)
    np.testing.assert_allclose(shifted.prob.numpy(), out.prob.detach().numpy(), rtol=1e-6)


def test_select_interactive_agents():
    topo = torch.tensor([[9.0, 0.1, 0.8, 0.5, 0.9, 0.7], [9.0, 0.3, 0.2, 0.0, 0.0, 0.0]])
    mask = torch.tensor([[True, True, True, True, False, True], [True, True, True, False, False, False]])
    idx, sel = select_interactive_agents(topo, mask, num_agents=4)
    assert idx[0].tolist() == [2, 5, 3, 1] and sel[0].all()  # ego (slot 0) and the masked slot 4 skipped
    assert idx[1, :2].tolist() == [1, 2] and sel[1].tolist() == [True, True, False, False]
    modes = torch.stack([topo, topo * 0], 1)  # [B, M, A]: max over modes
    idx2, _ = select_interactive_agents(modes, mask, num_agents=4)
    assert torch.equal(idx2, idx)
    idx3, sel3 = select_interactive_agents(topo[:, :3], mask[:, :3], num_agents=4)
    assert idx3.shape == (2, 4) and sel3[0].tolist() == [True, True, False, False]


def test_gather_joint_trajectories():
    trajs = torch.arange(2 * 3 * 4 * 5 * 2, dtype=torch.float32).reshape(2, 3, 4, 5, 2)
    modes = torch.tensor([[[0, 1, 2], [3, 3, 3]], [[1, 0, 0], [2, 2, 1]]])
    out = gather_joint_trajectories(trajs, modes)
    assert out.shape == (2, 2, 3, 5, 2)
    for b, n, k in itertools.product(range(2), range(2), range(3)):
        assert torch.equal(out[b, n, k], trajs[b, k, modes[b, n, k]])
