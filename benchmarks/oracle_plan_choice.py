"""How much of BeTop's closed-loop gap is the plan choice, and how much the plans themselves.

Drives scenarios twice with the same checkpoint: once with the BeTop planner as it is (the paper's
contingency scorer), once with an oracle that, at every step, takes the one of the network's
36 branched plans closest to the expert's future (mean displacement over the remaining log, up
to 8 s). The safety net and everything else stay the same. If the expert-nearest plan drove much
better, the scorer would be what holds BeTop back; if not, the plans are. It is not an upper bound
(once ego has left the expert's path, the plan nearest it is not the best to drive), and it reads
the log: a diagnostic on val seeds, never a planner.

    python benchmarks/oracle_plan_choice.py --scenarios all:201-203 [--checkpoint <ckpt>] [--out oracle.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from betop_planner.metrics import score_history
from betop_planner.planners.betop.candidates import network_plans_world
from betop_planner.planners.betop.config import BeTopPlannerConfig
from betop_planner.planners.betop.planner import BeTopPlanner
from betop_planner.planners.betop.shipped import SHIPPED
from betop_planner.scenarios.generator import generate
from betop_planner.scenarios.suites import parse_scenarios
from betop_planner.scene import EgoIndex, ScenarioLog, Scene
from betop_planner.sim.engine import simulate
from betop_planner.trajectory import Trajectory


class OracleChoiceBeTop(BeTopPlanner):
    """BeTop with the plan closest to the expert's future chosen in place of the scorer's."""

    requires_scenario = True

    def initialize_with_log(self, log: ScenarioLog) -> None:
        """:param log: the scenario (the expert's ego states are read from it)."""
        self._log = log
        self._plans: Optional[np.ndarray] = None

    def _plan(self, scene: Scene) -> Trajectory:
        # the step's network plans (the inference is cached per scene: the planner's own call reuses it)
        self._plans = network_plans_world(self.inference.run(scene))  # [K, T, 3]
        try:
            return super()._plan(scene)
        finally:
            self._plans = None

    def _trajectory(self, scene: Scene, plan_world: np.ndarray) -> Trajectory:
        if self._plans is not None:
            future = self._log.future_ego(int(scene.iteration), self._plans.shape[1])[:, [EgoIndex.X, EgoIndex.Y]]  # [n, 2]
            if len(future):
                error = np.linalg.norm(self._plans[:, : len(future), :2] - future[None], axis=-1).mean(-1)  # [K]
                plan_world = self._plans[int(np.argmin(error))]
        return super()._trajectory(scene, plan_world)


def run(scenarios: Sequence, checkpoint: str, challenge: str = "cls_nr") -> Dict[str, Dict[str, float]]:
    """:param scenarios: (type, seed) pairs. :param checkpoint: checkpoint path or "shipped".
    :param challenge: challenge name.
    :return: planner label -> scenario id -> score."""
    config = BeTopPlannerConfig(checkpoint=checkpoint, num_threads=1)
    results: Dict[str, Dict[str, float]] = {"betop": {}, "oracle_choice": {}}
    for label, cls in (("betop", BeTopPlanner), ("oracle_choice", OracleChoiceBeTop)):
        planner = cls(config)
        for scenario_type, seed in scenarios:
            history = simulate(generate(scenario_type, int(seed)), planner, challenge)
            results[label][f"{scenario_type}:{int(seed)}"] = float(score_history(history)["score"])
    return results


def summary(results: Dict[str, Dict[str, float]]) -> List[str]:
    """:param results: from :func:`run`. :return: markdown table lines (overall, then per type)."""
    types = sorted({key.split(":")[0] for key in results["betop"]})
    lines = ["| scenarios | n | betop | oracle choice |", "|---|---|---|---|"]
    rows = [("all", list(results["betop"]))] + [(t, [k for k in results["betop"] if k.split(":")[0] == t]) for t in types]
    for name, keys in rows:
        cells = [f"{np.mean([results[label][k] for k in keys]):.3f}" for label in ("betop", "oracle_choice")]
        lines.append(f"| {name} | {len(keys)} | {cells[0]} | {cells[1]} |")
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", required=True, help='"type:seeds,..." as in `betop simulate scenarios=...` (use val seeds)')
    parser.add_argument("--checkpoint", default=SHIPPED)
    parser.add_argument("--challenge", default="cls_nr")
    parser.add_argument("--out", type=Path, default=None, help="also write the per-scenario scores here (JSON)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results = run(parse_scenarios(args.scenarios), args.checkpoint, args.challenge)
    print("\n".join(summary(results)))
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=1, sort_keys=True))
    below = sum(results["oracle_choice"][key] < score - 1e-9 for key, score in results["betop"].items())
    print(f"scenarios where the oracle choice scores below the scorer's: {below}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
