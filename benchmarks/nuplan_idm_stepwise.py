"""Our reactive agents vs nuPlan's ``IDMAgents`` observation, step by step, under the same ego.

Both agent models are driven directly (no planner, no controller): the same ego sequence is fed
to our :class:`~betop_planner.sim.idm_agents.IDMAgents` and to the devkit's ``IDMAgents``
observation (built from ``idm_agents_observation.yaml`` of the CLS-R experiment, on the synthetic
scenario served by :class:`~betop_planner.nuplan.world.scenario.SyntheticScenario`). Every step,
every agent's box-centre pose and speed are compared; the first step and agent where they part
(beyond ``--tol`` metres / radians / m/s) are printed with both states, which names the rule to
look at. The ego sequence is the log's (``--ego log``) or the one our simulator gives a planner
in CLS-R (``--ego idm``, ``--ego pdm_closed`` ...), so the rows of the CLS-R cross-check can be
replayed with the ego they had.

Needs the nuPlan devkit (see docs/nuplan.md); for example

    python benchmarks/nuplan_idm_stepwise.py --scenarios 'zipper_merge:43000' --ego log
    python benchmarks/nuplan_idm_stepwise.py --scenarios 'cyclist_alongside:46000' --ego idm \\
        --ours open_loop_types=nuplan

``--ours key=value,...`` sets fields of :class:`~betop_planner.sim.idm_agents.IDMAgentsConfig`
(:meth:`~betop_planner.sim.idm_agents.IDMAgentsConfig.from_text`; ``open_loop_types=nuplan`` is nuPlan's list);
``--nuplan`` passes Hydra overrides to the devkit observation (``observation.radius=50``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, List, Optional, Sequence, Tuple

import numpy as np

from betop_planner.common.state import AgentIndex
from betop_planner.scenarios import SCENARIO_TYPES, generate
from betop_planner.scene import ScenarioLog
from betop_planner.sim.idm_agents import IDMAgents, IDMAgentsConfig

#: [m, rad, m/s] largest pose / heading / speed difference that counts as the same state
DEFAULT_TOL = 1e-6


@dataclass(frozen=True)
class AgentSequence:
    """Agents' box-centre poses and speeds over a run.

    :param states: [I, N, 4] (x, y, heading, speed) per iteration and log row.
    :param valid: [I, N] whether the row is present at that iteration.
    """

    states: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class Parting:
    """Where two agent sequences part first.

    :param iteration: first iteration with a difference (None: none within the run).
    :param row: log row of the agent that differs most there.
    :param what: 'presence' (one side has the agent, the other not) or 'state'.
    :param ours: [4] our state there (NaN when absent).
    :param theirs: [4] nuPlan's state there (NaN when absent).
    :param max_state_diff: largest |difference| over iterations and agents present on both sides.
    """

    iteration: Optional[int]
    row: int
    what: str
    ours: np.ndarray
    theirs: np.ndarray
    max_state_diff: float


def ego_sequence(log: ScenarioLog, source: str) -> np.ndarray:
    """:param log: the scenario. :param source: 'log' or a core planner name (ego of our CLS-R run).
    :return: [I, EgoIndex.SIZE] ego at every iteration."""
    if source == "log":
        return log.ego[log.num_history : log.num_history + log.num_iterations].copy()
    from betop_planner.planners.registry import build_planner
    from betop_planner.sim.engine import simulate

    return simulate(log, build_planner(source), "cls_r").ego.copy()


def run_ours(log: ScenarioLog, ego: np.ndarray, config: IDMAgentsConfig) -> AgentSequence:
    """:param log: the scenario. :param ego: [I, EgoIndex.SIZE]. :param config: our agents' config.
    :return: our agents under that ego."""
    policy = IDMAgents(config)
    n_iter, n = len(ego), log.agents.num_agents
    states, valid = np.full((n_iter, n, 4), np.nan), np.zeros((n_iter, n), dtype=bool)
    s, v = policy.initialize(log, ego[0])
    for i in range(n_iter):
        states[i, :, :3] = s[:, : AgentIndex.HEADING + 1]
        states[i, :, 3] = np.hypot(s[:, AgentIndex.VX], s[:, AgentIndex.VY])
        valid[i] = v
        if i + 1 < n_iter:
            s, v = policy.propagate(i, ego[i])
    return AgentSequence(states, valid)


class _History:
    """The one thing ``IDMAgents.update_observation`` reads of the history buffer: the present ego."""

    def __init__(self, ego_state: Any) -> None:
        self.current_state = (ego_state, None)


def run_nuplan(log: ScenarioLog, ego: np.ndarray, overrides: Sequence[str] = ()) -> AgentSequence:
    """:param log: the scenario. :param ego: [I, EgoIndex.SIZE]. :param overrides: Hydra overrides.
    :return: the devkit's IDM agents (and its open-loop objects) under that ego."""
    from nuplan.planning.script.builders.observation_builder import build_observations
    from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration

    from betop_planner.nuplan.conversions import core_id, ego_array_to_state, time_point_of_index
    from betop_planner.nuplan.plugin.simulation_setup import compose_simulation_config
    from betop_planner.nuplan.world.scenario import SyntheticScenario

    scenario = SyntheticScenario(log)
    with tempfile.TemporaryDirectory() as out:
        cfg = compose_simulation_config(
            ["+simulation=closed_loop_reactive_agents", "planner=betop_core_idm", "worker=sequential", f"output_dir={out}", *overrides]
        )
    observation = build_observations(cfg.observation, scenario=scenario)
    observation.initialize()
    row_of = {str(t): r for r, t in enumerate(log.agents.ids)}  # core ids (the served tokens read back)
    n_iter, n, h = len(ego), log.agents.num_agents, log.num_history
    states, valid = np.full((n_iter, n, 4), np.nan), np.zeros((n_iter, n), dtype=bool)
    for i in range(n_iter):
        for obj in observation.get_observation().tracked_objects.tracked_objects:
            r = row_of[core_id(obj.track_token)]
            vel = getattr(obj, "velocity", None)
            speed = float(np.hypot(vel.x, vel.y)) if vel is not None else 0.0
            states[i, r] = (obj.center.x, obj.center.y, obj.center.heading, speed)
            valid[i, r] = True
        if i + 1 < n_iter:
            previous = ego[i - 1] if i > 0 else log.ego[h - 1]
            ego_state = ego_array_to_state(ego[i], time_point_of_index(h + i), None, previous, log.dt)
            now = SimulationIteration(time_point_of_index(h + i), i)
            nxt = SimulationIteration(time_point_of_index(h + i + 1), i + 1)
            observation.update_observation(now, nxt, _History(ego_state))
    return AgentSequence(states, valid)


def first_parting(ours: AgentSequence, theirs: AgentSequence, tol: float = DEFAULT_TOL) -> Parting:
    """:param ours: our agents. :param theirs: nuPlan's. :param tol: largest difference that agrees.
    :return: the first iteration and agent where they part."""
    both = ours.valid & theirs.valid
    diff = np.abs(ours.states - theirs.states)
    diff[..., 2] = np.abs(np.angle(np.exp(1j * (ours.states[..., 2] - theirs.states[..., 2]))))
    diff = np.where(both[..., None], diff, 0.0).max(-1)  # [I, N]
    bad = (ours.valid != theirs.valid) | (diff > tol)
    max_diff = float(diff.max()) if diff.size else 0.0
    hits = np.nonzero(bad.any(1))[0]
    if len(hits) == 0:
        return Parting(None, -1, "", np.full(4, np.nan), np.full(4, np.nan), max_diff)
    i = int(hits[0])
    presence = ours.valid[i] != theirs.valid[i]
    row = int(np.argmax(presence)) if presence.any() else int(np.argmax(diff[i]))
    return Parting(
        i,
        row,
        "presence" if presence.any() else "state",
        np.where(ours.valid[i, row], ours.states[i, row], np.nan),
        np.where(theirs.valid[i, row], theirs.states[i, row], np.nan),
        max_diff,
    )


def parse_scenarios(text: str) -> List[Tuple[str, int]]:
    """:param text: 'type:a-b,type:c'. :return: (type, seed) pairs."""
    out: List[Tuple[str, int]] = []
    for part in text.split(","):
        scenario_type, _, seeds = part.strip().partition(":")
        if scenario_type not in SCENARIO_TYPES:
            raise SystemExit(f"unknown scenario type '{scenario_type}'; types: {', '.join(SCENARIO_TYPES)}")
        lo, _, hi = seeds.partition("-")
        out.extend((scenario_type, s) for s in range(int(lo), int(hi or lo) + 1))
    return out


def main() -> None:
    """Parse the arguments, compare every scenario and print where the agents part."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", default=None, help="'type:seeds,...'")
    parser.add_argument("--seeds", default=None, help="all scenario types at these seeds: 'a-b'")
    parser.add_argument("--ego", default="log", help="'log' or a core planner name (its ego in our CLS-R run)")
    parser.add_argument("--ours", default=None, help="IDMAgentsConfig fields, 'key=value,...'")
    parser.add_argument("--nuplan", default="", help="Hydra overrides for the devkit's config, ';'-separated")
    parser.add_argument("--tol", type=float, default=DEFAULT_TOL)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file")
    args = parser.parse_args()
    if args.scenarios:
        cases = parse_scenarios(args.scenarios)
    elif args.seeds:
        lo, _, hi = args.seeds.partition("-")
        cases = [(t, s) for s in range(int(lo), int(hi or lo) + 1) for t in SCENARIO_TYPES]
    else:
        raise SystemExit("give --scenarios or --seeds")
    config = IDMAgentsConfig.from_text(args.ours)
    overrides = [o for o in args.nuplan.split(";") if o.strip()]
    rows = []
    for scenario_type, seed in cases:
        log = generate(scenario_type, seed)
        ego = ego_sequence(log, args.ego)
        p = first_parting(run_ours(log, ego, config), run_nuplan(log, ego, overrides), args.tol)
        where = "agree at every step" if p.iteration is None else f"part at iteration {p.iteration}, row {p.row} ({log.agents.ids[p.row]}), {p.what}"
        print(f"{scenario_type}:{seed} (ego {args.ego}): {where}; max state difference {p.max_state_diff:.2e}", flush=True)
        if p.iteration is not None:
            print(f"    ours   {np.array2string(p.ours, precision=6)}\n    nuPlan {np.array2string(p.theirs, precision=6)}", flush=True)
        rows.append(
            {
                "scenario": f"{scenario_type}:{seed}",
                "ego": args.ego,
                "iteration": p.iteration,
                "row": p.row,
                "what": p.what,
                "max_state_diff": p.max_state_diff,
            }
        )
        if args.json is not None:
            args.json.write_text(json.dumps(rows, indent=1))
    print(f"\n{sum(r['iteration'] is None for r in rows)} of {len(rows)} scenarios agree at every step (tolerance {args.tol:g})")


if __name__ == "__main__":
    main()
