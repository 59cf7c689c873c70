"""Time the feature builder and the BeTop label functions.

Prints the median time of ``build_features`` / ``build_targets`` per scene (on generated
scenarios when the scenario generator is installed, else on a hand-built road), of the braid
labels for a batch of 32 scenes x 33 agents x 80 steps (numpy, one thread), of the
agent-map labels for the same batch against 256 polylines x 20 points, and of the joint
recombination (K_M = 4 agents, M = 6 modes, batch 32).

Usage: ``python benchmarks/bench_features_labels.py [--runs 20] [--seed 0]``
"""

from __future__ import annotations

import argparse
from typing import List, Tuple

import numpy as np
import torch
from timing import median_ms

from betop_planner.features.builder import build_features, build_targets
from betop_planner.features.spec import FeatureSpec
from betop_planner.scene import ScenarioLog
from betop_planner.topology import agent_map_labels, braid_labels, recombine_joint

BATCH, AGENTS, STEPS = 32, 33, 80
POLYLINES, POINTS = 256, 20


def fmt(t: Tuple[float, float]) -> str:
    """:param t: (wall, cpu) [ms]. :return: printable."""
    return f"{t[0]:7.2f} ms wall / {t[1]:7.2f} ms cpu"


def random_traffic(rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Curving constant-speed futures of agents scattered within 30 m (dense, many pairs close).

    :return: futures [B, A, T, 2], valid [B, A, T], present poses [B, A, 3].
    """
    p0 = rng.uniform(-30, 30, (BATCH, AGENTS, 2))
    heading = rng.uniform(-np.pi, np.pi, (BATCH, AGENTS))
    speed = rng.uniform(0, 12, (BATCH, AGENTS, 1))
    yaw_rate = rng.uniform(-0.3, 0.3, (BATCH, AGENTS, 1))
    h = heading[..., None] + yaw_rate * np.arange(1, STEPS + 1) * 0.1
    futures = p0[:, :, None] + (np.stack([np.cos(h), np.sin(h)], -1) * speed[..., None] * 0.1).cumsum(2)
    valid = rng.random((BATCH, AGENTS, STEPS)) > 0.02
    return futures, valid, np.concatenate([p0, heading[..., None]], -1)


def random_polylines(rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    """:return: straight 20 m polylines [B, P, Q, 2] around the agents and their mask [B, P, Q]."""
    start = rng.uniform(-100, 100, (BATCH, POLYLINES, 1, 2))
    angle = rng.uniform(-np.pi, np.pi, (BATCH, POLYLINES, 1))
    s = np.linspace(0, 20, POINTS)[None, None, :, None]
    lines = start + s * np.stack([np.cos(angle), np.sin(angle)], -1)
    return lines, np.ones(lines.shape[:3], dtype=bool)


def scenario_logs(seed: int) -> List[Tuple[str, ScenarioLog]]:
    """:param seed: seed. :return: (name, log) pairs to build features on."""
    try:
        from betop_planner.scenarios.generator import SCENARIO_TYPES, generate
    except ImportError:
        SCENARIO_TYPES, generate = (), None
    if generate is not None:
        return [(name, generate(name, seed)) for name in SCENARIO_TYPES]
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_features import make_log  # the hand-built road of the feature tests

    return [("hand_built_road", make_log())]


def main() -> None:
    """Run the benchmark and print the medians."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20, help="timed repetitions per measurement (>= 20)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    runs = max(20, args.runs)
    spec = FeatureSpec()

    print(f"feature builder (median of {runs} runs, warm map cache, one thread)")
    feat_times, target_times, samples = [], [], []
    for name, log in scenario_logs(args.seed):
        it = log.num_iterations // 2
        scene = log.scene_at(it)
        fe, fa = log.future_ego(it, spec.num_future), log.future_agents(it, spec.num_future)
        feats = build_features(scene, spec)
        t_feat = median_ms(lambda: build_features(scene, spec), runs)
        t_tgt = median_ms(lambda: build_targets(scene, fe, fa, feats, spec), runs)
        feat_times.append(t_feat)
        target_times.append(t_tgt)
        print(
            f"  {name:26s} build_features {fmt(t_feat)}   build_targets {fmt(t_tgt)}   "
            f"(agents {int(feats['agent_mask'].sum())}, polylines {int(feats['map_mask'].sum())})"
        )
        for k in range(0, log.num_iterations, max(1, log.num_iterations // 3)):
            sample = build_features(log.scene_at(k), spec)
            sample.update(build_targets(log.scene_at(k), log.future_ego(k, spec.num_future), log.future_agents(k, spec.num_future), sample, spec))
            samples.append(sample)
    feat_med = tuple(np.median(np.array(feat_times), axis=0))
    target_med = tuple(np.median(np.array(target_times), axis=0))
    print(f"  median over scenes: build_features {fmt(feat_med)}   build_targets {fmt(target_med)}")

    print(f"braid labels, {BATCH} scenes x {AGENTS} agents x {STEPS} steps (median of {runs}):")
    batches = {"random dense traffic": random_traffic(np.random.default_rng(args.seed))}
    if len(samples) >= BATCH:
        real = samples[:BATCH]
        fut = np.stack([s["agent_future"][..., :2] for s in real]).astype(np.float64)
        val = np.stack([s["agent_future_mask"] for s in real])
        last = np.stack([s["agent_history"][:, -1] for s in real]).astype(np.float64)
        pose = np.stack([last[..., 0], last[..., 1], np.arctan2(last[..., 3], last[..., 2])], -1)
        batches["generated scenarios"] = (fut, val, pose)
    for label, (futures, valid, poses) in batches.items():
        print(f"  {label:22s} {fmt(median_ms(lambda: braid_labels(futures, valid, poses), runs))}")

    print(f"agent-map labels, batch of {BATCH} (median of {runs}):")
    if len(samples) >= BATCH:
        real = samples[:BATCH]
        fut = np.stack([s["agent_future"][..., :2] for s in real]).astype(np.float64)
        val = np.stack([s["agent_future_mask"] for s in real])
        pts = np.stack([s["map_points"][..., :2] for s in real]).astype(np.float64)
        pmask = np.stack([s["map_points_mask"] & s["map_mask"][:, None] for s in real])
        print(
            f"  generated scenarios ({AGENTS} agent slots, {pts.shape[1]} polyline slots): "
            f"{fmt(median_ms(lambda: agent_map_labels(fut, val, pts, pmask), runs))}"
        )
    futures, valid, _ = batches["random dense traffic"]
    lines, line_mask = random_polylines(np.random.default_rng(args.seed + 1))
    print(
        f"  random dense worst case ({POLYLINES} random 20 m polylines within 100 m): "
        f"{fmt(median_ms(lambda: agent_map_labels(futures, valid, lines, line_mask), max(3, runs // 10)))}"
    )

    scores = torch.randn(BATCH, 4, 6, generator=torch.Generator().manual_seed(args.seed))
    t_joint = median_ms(lambda: recombine_joint(scores), runs)
    print(f"joint recombination, batch {BATCH}, K_M = 4, M = 6 (1296 combinations): {fmt(t_joint)}")


if __name__ == "__main__":
    main()
