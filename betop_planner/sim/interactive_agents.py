"""Interactive agents (``closed_loop_interactive_agents``, ``cls_i``): the world's own driver moves
every actor of a synthetic scenario, with the simulated ego as one of its participants.

The log of a synthetic scenario was made by one driver (``scenarios/driver.py``) moving every
actor and the ego expert jointly: IDM along their paths, gap acceptance, right of way at conflict
zones, per-actor personality. Here the same driver runs again step by step beside the simulation,
from the same seeded set-up, and the ego it sees is the simulated one: an actor gives way to an
ego that commits and goes when ego waits, by the rules and parameters that made the log.

Exactness: while the simulated ego stays within a corridor around the expert's state (station
and lateral offset along the expert's path, and speed: :data:`EXPERT_CORRIDOR`), the actors see the
expert itself, so a planner that drives the expert's trajectory (``log_replay``, whose tracked ego
is up to ~1.6 m and ~1.3 m/s off the log in turns) meets exactly the logged actors and scores what
it scores in ``cls_nr``. From the first step the simulated ego leaves the corridor the actors see
the simulated ego for the rest of the run (latched, so what they see does not switch back and
forth). Actors that never appear in the log stay out (rows follow the log's agent order).

Only synthetic logs can be re-driven (their metadata names the scenario type and seed); any other
log is refused at ``initialize`` with a one-line reason.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

from betop_planner.common.kinematics import ego_states_from_poses
from betop_planner.common.state import AgentIndex, EgoIndex
from betop_planner.common.vehicle import center_to_rear_axle, rear_axle_to_center
from betop_planner.scenarios.catalog import EGO_ID, ScenarioSetup
from betop_planner.scenarios.driver import SteppedDriver
from betop_planner.scenarios.generator import build_setup
from betop_planner.scenarios.paths import project_onto_samples
from betop_planner.scene import AgentTracks, ScenarioLog
from betop_planner.sim.agents import AgentPolicy, AgentPolicyError


@dataclass(frozen=True)
class ExpertCorridor:
    """How far the simulated ego may be from the expert while the actors still see the expert.

    Wide enough for nuPlan's LQR tracker to follow the expert's own trajectory inside it on every
    suite scenario (measured: ``docs/results.md``), narrow against what a planner that waits,
    hurries or takes another lane does.

    :param station: [m] along the expert's path.
    :param lateral: [m] across it.
    :param speed: [m/s].
    """

    station: float = 2.0
    lateral: float = 1.5
    speed: float = 1.5


EXPERT_CORRIDOR = ExpertCorridor()


def ego_passed_first(
    log: ScenarioLog, stations: np.ndarray, valid: np.ndarray, zones: Dict[Tuple[int, int], list], lengths: np.ndarray, ego: int, rows: Dict[str, int]
) -> Optional[float]:
    """Whether ego's front reached its first conflict zone with every key agent before that agent's.

    :param log: the scenario (its metadata names the key agents).
    :param stations: [N, T] driver stations. :param valid: [N, T].
    :param zones: the driver's conflict zones by actor pair. :param lengths: [N] box lengths.
    :param ego: ego's row. :param rows: actor id -> row.
    :return: 1.0 / 0.0, or None when ego shares no conflict zone with a key agent.
    """
    verdicts = []
    for key in log.metadata.get("key_agent_ids", []):
        j = rows.get(str(key))
        if j is None or (ego, j) not in zones:
            continue
        z = zones[(ego, j)][0]
        entered = []
        for k, start in ((ego, z.start_a), (j, z.start_b)):
            reached = valid[k] & (stations[k] + lengths[k] / 2.0 >= start)
            entered.append(int(np.argmax(reached)) if reached.any() else stations.shape[1])
        verdicts.append(entered[0] < entered[1])
    return float(all(verdicts)) if verdicts else None


class InteractiveAgents(AgentPolicy):
    """The scenario's own driver moves the log's actors, reacting to the simulated ego.

    :param corridor: the expert corridor (see the module docstring).
    """

    def __init__(self, corridor: ExpertCorridor = EXPERT_CORRIDOR) -> None:
        self._corridor = corridor
        self._log: Optional[ScenarioLog] = None
        self._driver: Optional[SteppedDriver] = None
        self._rows: List[int] = []
        self._ego = -1
        self._latched_iteration: Optional[int] = None
        self._max_offsets = np.zeros(3)
        self._setup: Optional[ScenarioSetup] = None

    def initialize(self, log: ScenarioLog, ego_state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """:param log: a synthetic scenario. :param ego_state: ego at iteration 0 (the log's).
        :return: the actors at iteration 0 (the log's)."""
        meta = log.metadata
        if "scenario_type" not in meta or "seed" not in meta:
            raise AgentPolicyError(f"interactive agents re-drive synthetic scenarios only; '{log.scenario_id}' names no scenario type and seed")
        setup = build_setup(str(meta["scenario_type"]), int(meta["seed"]), bool(meta.get("remove_key_agents", False)))
        num_steps = log.num_steps  # the whole log: a recovery runs on past the last iteration
        driver = SteppedDriver(setup.actors, num_steps, {k: v[:num_steps] for k, v in setup.light_status.items()})
        ids = [a.id for a in setup.actors]
        missing = [str(i) for i in log.agents.ids if str(i) not in ids]
        if missing:
            raise AgentPolicyError(f"'{log.scenario_id}': the log's agents {missing[:3]} are not in its set-up")
        self._rows = [ids.index(str(i)) for i in log.agents.ids]
        self._ego = ids.index(EGO_ID)
        self._log, self._driver, self._setup = log, driver, setup
        self._latched_iteration, self._max_offsets = None, np.zeros(3)
        for _ in range(log.step_index(0)):
            driver.advance()
        return self._states()

    def propagate(self, iteration: int, ego_state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """:param iteration: the present iteration. :param ego_state: [EgoIndex.SIZE] simulated ego now.
        :return: the actors one step later."""
        if self._driver is None or self._log is None:
            raise AgentPolicyError("InteractiveAgents.propagate called before initialize")
        if self._driver.step != self._log.step_index(iteration):
            raise AgentPolicyError(f"InteractiveAgents is at step {self._driver.step}, asked to move from iteration {iteration}")
        centre = rear_axle_to_center(np.asarray(ego_state, dtype=np.float64)[: EgoIndex.HEADING + 1])
        speed = float(ego_state[EgoIndex.VX])
        if self._latched_iteration is None and self._outside_corridor(centre, speed):
            self._latched_iteration = int(iteration)
        if self._latched_iteration is not None:
            self._driver.drive_externally(self._ego, centre, speed)
        self._driver.advance()
        return self._states()

    def _outside_corridor(self, centre: np.ndarray, speed: float) -> bool:
        """Whether the simulated ego has left the corridor around the driver's own (expert) ego."""
        assert self._driver is not None and self._setup is not None  # set by initialize; propagate checks it
        result, step, e = self._driver.result(), self._driver.step, self._ego
        path = self._setup.actors[e].path
        station, lateral, _, _ = project_onto_samples(path.points[None], path.headings[None], path.stations[None], centre[None, None, :2])
        offsets = np.abs(
            [
                float(station[0, 0]) - result.stations[e, step],
                float(lateral[0, 0]) - result.offsets[e, step],
                speed - result.speeds[e, step],
            ]
        )
        self._max_offsets = np.maximum(self._max_offsets, offsets)
        bounds = (self._corridor.station, self._corridor.lateral, self._corridor.speed)
        return bool(np.any(offsets > np.asarray(bounds)))

    def _states(self) -> Tuple[np.ndarray, np.ndarray]:
        """The log's agents (in the log's order) at the driver's present step."""
        assert self._driver is not None  # set by initialize before it (or propagate) calls this
        result, k = self._driver.result(), self._driver.step
        rows = self._rows
        states = np.zeros((len(rows), int(AgentIndex.SIZE)))
        valid = result.valid[rows, k]
        states[:, AgentIndex.X] = result.poses[rows, k, 0]
        states[:, AgentIndex.Y] = result.poses[rows, k, 1]
        states[:, AgentIndex.HEADING] = result.poses[rows, k, 2]
        states[:, AgentIndex.VX] = result.velocities[rows, k, 0]
        states[:, AgentIndex.VY] = result.velocities[rows, k, 1]
        states[~valid] = 0.0
        return states, valid

    def report(self) -> Dict[str, object]:
        """:return: when the actors started to see the simulated ego (None: never), the largest
        offsets from the expert before that, and whether ego passed its key agents first."""
        if self._driver is None or self._log is None:
            return {}
        assert self._setup is not None  # set with the driver
        result = self._driver.result()
        lengths = np.array([a.length for a in self._setup.actors])
        ids = {a.id: i for i, a in enumerate(self._setup.actors)}
        return {
            "sees_simulated_ego_from_iteration": self._latched_iteration,
            "max_station_offset_m": float(self._max_offsets[0]),
            "max_lateral_offset_m": float(self._max_offsets[1]),
            "max_speed_offset_mps": float(self._max_offsets[2]),
            "ego_passed_first": ego_passed_first(self._log, result.stations, result.valid, result.zones, lengths, self._ego, ids),
        }


def recovery_log(log: ScenarioLog, ego: np.ndarray, iteration: int, corridor: ExpertCorridor = EXPERT_CORRIDOR) -> ScenarioLog:
    """The expert's recovery from where a closed-loop run had ego at ``iteration``: a label for
    the states a learned planner reaches (DAgger-style), made by the driver that made the log.

    The past is the run's: ego's simulated states, and the actors as the interactive closed loop
    moves them around that ego. At ``iteration`` ego is handed back to the driver's own rules
    (:meth:`~betop_planner.scenarios.driver.SteppedDriver.hand_back`: its lateral offset blends
    back to its lane) and everyone drives on to the log's last step, so ego's future is the
    expert's recovery from that state and the actors' futures react to it.

    :param log: a synthetic scenario.
    :param ego: [I', EgoIndex.SIZE] the run's ego states from iteration 0, at least up to ``iteration``.
    :param iteration: the state to recover from.
    :param corridor: the interactive loop's expert corridor, for the past.
    :return: a log of the same scenario and length (``metadata["recovery_from_iteration"]``).
    """
    ego = np.asarray(ego, dtype=np.float64)
    if not 0 <= int(iteration) < log.num_iterations or ego.ndim != 2 or ego.shape[0] <= int(iteration):
        raise AgentPolicyError(
            f"recovery_log needs ego states up to iteration {iteration} of '{log.scenario_id}' "
            f"({log.num_iterations} iterations), got an array of shape {ego.shape}"
        )
    if not np.isfinite(ego[: iteration + 1]).all():
        raise AgentPolicyError(f"recovery_log: ego states up to iteration {iteration} are not all finite")
    policy = InteractiveAgents(corridor)
    policy.initialize(log, ego[0])
    for i in range(int(iteration)):
        policy.propagate(i, ego[i])
    driver, e = policy._driver, policy._ego
    assert driver is not None  # set by initialize
    present = ego[iteration]
    driver.drive_externally(e, rear_axle_to_center(present[: EgoIndex.HEADING + 1]), float(present[EgoIndex.VX]))
    driver.hand_back()
    while driver.step < log.num_steps - 1:
        driver.advance()
    result = driver.result()
    if not result.valid[e].all():
        raise AgentPolicyError(f"recovery_log: in '{log.scenario_id}' the expert leaves its path before the log's end")
    k = log.step_index(int(iteration))
    past = np.concatenate([log.ego[: log.num_history], ego[: iteration + 1]])  # [k + 1, EgoIndex.SIZE]
    rear = center_to_rear_axle(result.poses[e])  # [T, 3]
    rear[: k + 1] = past[:, : EgoIndex.HEADING + 1]
    ego_states = ego_states_from_poses(rear)  # the future's kinematics from its path
    ego_states[: k + 1] = past
    rows = policy._rows
    states = np.zeros_like(log.agents.states)  # [N, T, AgentIndex.SIZE]
    valid = result.valid[rows]  # [N, T]
    states[..., AgentIndex.X] = result.poses[rows, :, 0]
    states[..., AgentIndex.Y] = result.poses[rows, :, 1]
    states[..., AgentIndex.HEADING] = result.poses[rows, :, 2]
    states[..., AgentIndex.VX] = result.velocities[rows, :, 0]
    states[..., AgentIndex.VY] = result.velocities[rows, :, 1]
    states[~valid] = 0.0
    agents = AgentTracks(log.agents.ids, log.agents.types, log.agents.sizes, states, valid)
    return dataclasses.replace(
        log,
        scenario_id=f"{log.scenario_id}@recovery{int(iteration)}",
        ego=ego_states,
        agents=agents,
        metadata={**log.metadata, "recovery_from_iteration": int(iteration)},
    )
