"""How well the network forecasts the agents an interaction turns on, against PDM's constant velocity.

BeTop-PDM scores PDM-Closed's proposals against BeTopNet's top-1 agent forecast, and the BeTop
planner's PDM term does the same with its own plans. Where those forecasts miss what the key agent
of an interactive scenario does (the merging vehicle that yields, the crossing vehicle, the
cyclist; ``log.metadata["key_agent_ids"]``), the planners yield to a vehicle that would have let
ego go. This reads the logs open loop: at the given iterations of each scenario it compares, over
the next ``--horizon`` seconds, each key agent's logged box centres with

- the network's most probable mode (``top1``) and the best of its modes (``min``, an oracle over
  the modes: what the modes hold at all),
- the constant-velocity forecast of PDM-Closed (``cv``),

split by what the agent does in the log: ``slows`` (its speed at the horizon at least
``SLOW_DROP`` below its present speed: it yields or stops) or ``keeps``. Beside the errors it
counts the forecasts that slow the agent down (speed at the horizon ``PREDICTED_DROP`` below the
present) and the network's probability on the modes that do. A diagnostic on val seeds, never
used by a planner.

    python benchmarks/forecast_key_agents.py --scenarios zipper_merge:20002+20004 [--checkpoint <ckpt>]
        [--iterations 0,20,40] [--horizon 4] [--out forecast.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from betop_planner.common.geometry import to_global_poses
from betop_planner.common.state import DT, AgentIndex
from betop_planner.planners.betop.forecast import forecast_from_outputs
from betop_planner.planners.betop.inference import BeTopInference
from betop_planner.planners.betop.shipped import SHIPPED
from betop_planner.planners.pdm.motion_models import ConstantVelocityMotionModel
from betop_planner.scenarios.generator import generate
from betop_planner.scenarios.suites import parse_scenarios
from betop_planner.scene import ScenarioLog

SLOW_DROP = 1.0  # [m/s] a logged agent this much slower at the horizon than now "slows"
PREDICTED_DROP = 0.5  # [m/s] a forecast this much slower at the horizon than now slows the agent
SPEED_WINDOW_S = 0.5  # [s] a forecast's speed at the horizon: its displacement over this last stretch
FORECASTS = ("top1", "min", "cv")


def _speed_at_end(poses: np.ndarray, steps: int) -> np.ndarray:
    """:param poses: [..., T + 1, 2+] positions at DT. :param steps: window. :return: [...] speed over the last window."""
    return np.linalg.norm(poses[..., -1, :2] - poses[..., -1 - steps, :2], axis=-1) / (steps * DT)


def key_agent_rows(log: ScenarioLog, inference: BeTopInference, iterations: Sequence[int], horizon_steps: int) -> List[Dict]:
    """One row per (iteration, key agent) present now and logged over the whole horizon.

    :param log: the scenario. :param inference: the network runner.
    :param iterations: scenario iterations to forecast from. :param horizon_steps: steps at DT.
    :return: rows with the agent's logged group and each forecast's ADE, FDE and "slows" flag.
    """
    window = int(round(SPEED_WINDOW_S / DT))
    key = set(log.metadata.get("key_agent_ids", []))
    ids = list(log.agents.ids)
    cv_model = ConstantVelocityMotionModel(radius=np.inf)
    rows: List[Dict] = []
    for iteration in iterations:
        if iteration + horizon_steps >= log.num_iterations + 1:
            continue
        scene = log.scene_at(int(iteration))
        k0 = log.step_index(int(iteration))
        out = inference.run(scene)
        top = forecast_from_outputs(out, scene, horizon_steps, DT)  # feature-slot order
        n = len(out.agent_index)
        modes = out.raw["agent_traj"][0, 1 : 1 + n].double().numpy()[..., :horizon_steps, :]  # [N, M, T, 6] ego frame
        modes = to_global_poses(modes[..., [0, 1, 5]], out.ego_pose)  # [N, M, T, 3]
        mode_probs = torch.softmax(out.raw["agent_logits"][0, 1 : 1 + n].double(), -1).numpy()  # [N, M]
        cv = cv_model.predict(scene, horizon_steps, DT)
        top_poses, cv_poses = top.poses[:, 0], cv.poses[:, 0]  # [N, T + 1, 3]: AgentForecast holds [N, K, T + 1, 3], K = 1 here
        cv_row = {str(i): r for r, i in enumerate(cv.ids)}
        for slot, agent in enumerate(out.agent_index):
            agent_id = ids[int(agent)]
            if agent_id not in key or agent_id not in cv_row:
                continue
            valid = log.agents.valid[agent, k0 : k0 + horizon_steps + 1]
            if not valid.all():
                continue
            states = log.agents.states[agent, k0 : k0 + horizon_steps + 1]  # [T + 1, 5]
            future = states[1:, :2]  # [T, 2]
            speed_now = float(np.hypot(*states[0, AgentIndex.VX : AgentIndex.VY + 1]))
            speed_end = float(np.hypot(*states[-1, AgentIndex.VX : AgentIndex.VY + 1]))
            present = states[:1, :2]
            candidates = {
                "top1": top_poses[slot, 1:, :2][None],  # [1, T, 2]
                "min": modes[slot, :, :, :2],  # [M, T, 2]
                "cv": cv_poses[cv_row[agent_id], 1:, :2][None],
            }
            row = {
                "scenario": log.scenario_id,
                "iteration": int(iteration),
                "agent": agent_id,
                "group": "slows" if speed_end <= speed_now - SLOW_DROP else "keeps",
            }
            for name, paths in candidates.items():
                error = np.linalg.norm(paths - future[None], axis=-1)  # [K, T]
                best = int(np.argmin(error.mean(-1)))
                with_present = np.concatenate([np.broadcast_to(present[None], (len(paths), 1, 2)), paths], 1)
                slows = _speed_at_end(with_present, window) <= speed_now - PREDICTED_DROP  # [K]
                row[f"{name}_ade"] = float(error[best].mean())
                row[f"{name}_fde"] = float(error[best, -1])
                row[f"{name}_slows"] = bool(slows.any())  # top1 / cv: the one forecast; min: any mode
                if name == "min":
                    row["p_slows"] = float(mode_probs[slot][slows].sum())  # the modes' probability on slowing it
            rows.append(row)
    return rows


def summary(rows: Sequence[Dict]) -> List[str]:
    """:param rows: from :func:`key_agent_rows`. :return: markdown table lines per logged group, then per scenario type."""
    lines = [
        "| key agents | n | top-1 ADE / FDE | best mode ADE / FDE | CV ADE / FDE | top-1 slows it | a mode slows it | CV slows it"
        " | probability on slowing modes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    types = sorted({r["scenario"].split("/")[0] for r in rows})
    selections = [(group, None) for group in ("slows", "keeps", "all")]
    if len(types) > 1:
        selections += [(group, t) for t in types for group in ("slows", "keeps")]
    for group, scenario_type in selections:
        sel = [r for r in rows if (group == "all" or r["group"] == group) and (scenario_type is None or r["scenario"].split("/")[0] == scenario_type)]
        if not sel:
            continue
        cells = [f"{np.mean([r[f'{f}_ade'] for r in sel]):.2f} / {np.mean([r[f'{f}_fde'] for r in sel]):.2f}" for f in FORECASTS]
        shares = [f"{np.mean([r[f'{f}_slows'] for r in sel]):.0%}" for f in FORECASTS]
        name = group if scenario_type is None else f"{scenario_type}, {group}"
        p_slows = f"{np.mean([r['p_slows'] for r in sel]):.2f}"
        lines.append(f"| {name} | {len(sel)} | " + " | ".join(cells + shares + [p_slows]) + " |")
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", required=True, help='"type:seeds,..." as in `betop simulate scenarios=...` (use val seeds)')
    parser.add_argument("--checkpoint", default=SHIPPED)
    parser.add_argument("--iterations", default="0,20,40,60", help="comma-separated scenario iterations")
    parser.add_argument("--horizon", type=float, default=4.0, help="[s] forecast horizon compared")
    parser.add_argument("--out", type=Path, default=None, help="also write the rows here (JSON)")
    args = parser.parse_args(argv)
    try:
        iterations = [int(x) for x in args.iterations.split(",") if x.strip()]
    except ValueError:
        parser.error(f"--iterations must be comma-separated integers, got {args.iterations!r}")
    if not iterations or min(iterations) < 0:
        parser.error(f"--iterations must be non-negative integers, got {args.iterations!r}")
    if not (np.isfinite(args.horizon) and 0.5 <= args.horizon <= 8.0):
        parser.error(f"--horizon must be within [0.5, 8] s, got {args.horizon}")
    torch.set_num_threads(1)
    inference = BeTopInference.from_checkpoint(args.checkpoint, num_threads=1)
    horizon_steps = int(round(args.horizon / DT))
    rows: List[Dict] = []
    for scenario_type, seed in parse_scenarios(args.scenarios):
        rows.extend(key_agent_rows(generate(scenario_type, int(seed)), inference, iterations, horizon_steps))
    print("\n".join(summary(rows)))
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1))
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())
