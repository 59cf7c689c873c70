"""What the driver simulates and what it returns: actor specs (path, personality, manoeuvre) and
:class:`SimulationResult`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from betop_planner.common.state import AgentType
from betop_planner.scenarios.conflicts import ConflictZone
from betop_planner.scenarios.paths import ActorPath


@dataclass(frozen=True)
class Personality:
    """Driving style of one actor; ``assertiveness`` in [0, 1] sets all the others.

    :param assertiveness: 0 = very yielding, 1 = very assertive.
    :param speed_factor: desired speed over the speed limit.
    :param headway: [s] IDM time headway.
    :param min_gap: [m] IDM minimum gap.
    :param accel_max: [m/s^2] IDM maximum acceleration.
    :param decel_max: [m/s^2] IDM comfortable (and clipped) deceleration.
    :param accepted_gap: [s] time margin it needs before crossing in front of a priority actor.
    :param lane_change_gap: [s] time headway it needs to neighbours when changing lanes.
    :param politeness: [0, 1]; above 0.5 it opens a gap for a signalling neighbour.
    :param order_bias: [s] how much earlier than it really is it claims to arrive at a tie.
    """

    assertiveness: float
    speed_factor: float
    headway: float
    min_gap: float
    accel_max: float
    decel_max: float
    accepted_gap: float
    lane_change_gap: float
    politeness: float
    order_bias: float

    @staticmethod
    def from_assertiveness(u: float) -> "Personality":
        """:param u: assertiveness in [0, 1]. :return: the personality it implies."""
        if not 0.0 <= u <= 1.0:
            raise ValueError(f"assertiveness must lie in [0, 1], got {u}")
        return Personality(
            assertiveness=u,
            speed_factor=0.88 + 0.14 * u,
            headway=1.9 - 0.9 * u,
            min_gap=2.5 - 1.0 * u,
            accel_max=1.2 + 0.8 * u,
            decel_max=2.6 + 1.0 * u,
            accepted_gap=3.0 - 2.2 * u,
            lane_change_gap=1.3 - 0.8 * u,
            politeness=1.0 - u,
            order_bias=1.2 * u,
        )

    @staticmethod
    def sample(rng: np.random.Generator, low: float = 0.0, high: float = 1.0) -> "Personality":
        """:param rng: seeded generator. :param low: lowest assertiveness. :param high: highest. :return: a personality."""
        return Personality.from_assertiveness(float(rng.uniform(low, high)))


@dataclass(frozen=True)
class Maneuver:
    """A lateral manoeuvre an actor performs when the driver finds it safe.

    :param kind: 'lane_change' (move to target_offset and stay) or 'pass' (move to target_offset
        around ``obstacle_id``, then back to the start offset).
    :param target_offset: [m] lateral offset from the reference path to reach.
    :param earliest_step: no start before this step.
    :param lane_end_station: [m] lane change only: the start lane ends here (the actor stops before it).
    :param obstacle_id: pass only: the actor to pass.
    """

    kind: str
    target_offset: float
    earliest_step: int = 0
    lane_end_station: Optional[float] = None
    obstacle_id: Optional[str] = None

    def __post_init__(self) -> None:
        if self.kind not in ("lane_change", "pass"):
            raise ValueError(f"unknown manoeuvre kind '{self.kind}'; choose 'lane_change' or 'pass'")
        if self.kind == "pass" and self.obstacle_id is None:
            raise ValueError("a 'pass' manoeuvre needs an obstacle_id")


@dataclass(frozen=True)
class ActorSpec:
    """Everything the driver needs to move one actor.

    :param id: unique id ('ego' for the ego expert).
    :param agent_type: AgentType (EGO for the ego).
    :param length: [m] box length.
    :param width: [m] box width.
    :param path: reference path of the box centre.
    :param start_station: [m] initial station.
    :param start_speed: [m/s] initial speed.
    :param personality: driving style.
    :param spawn_step: first step it exists (it waits further while its start is occupied).
    :param depart_step: it stands still before this step (pedestrians waiting at the kerb).
    :param start_offset: [m] initial lateral offset (e.g. starting in the lane next to the path).
    :param maneuver: optional lateral manoeuvre.
    :param is_static: never moves (parked vehicles, objects).
    :param speed_schedule: ((step, factor), ...) piecewise-constant factor on the desired speed
        from each step on (a leader in stop-and-go traffic); factor < 0.05 means stop.
    """

    id: str
    agent_type: AgentType
    length: float
    width: float
    path: ActorPath
    start_station: float
    start_speed: float
    personality: Personality
    spawn_step: int = 0
    depart_step: int = 0
    start_offset: float = 0.0
    maneuver: Optional[Maneuver] = None
    is_static: bool = False
    speed_schedule: Tuple[Tuple[int, float], ...] = ()


@dataclass
class SimulationResult:
    """Trajectories of all actors over the simulated steps.

    :param ids: [N] actor ids, spec order.
    :param poses: [N, T, 3] box-centre poses.
    :param velocities: [N, T, 2] world-frame velocities.
    :param speeds: [N, T] speed along the path.
    :param stations: [N, T] station along the reference path.
    :param offsets: [N, T] lateral offset from the path.
    :param valid: [N, T] actor exists.
    :param zones: (i, j) -> conflict zones of actor i's path with actor j's (i-side first).
    :param yielded: [N, N] steps actor i spent yielding to actor j at a conflict zone.
    :param cooperated: [N, N] steps actor i spent opening a gap for a signalling actor j.
    :param maneuver_step: [N] step a manoeuvre started (-1 if never).
    :param light_stop_steps: [N] steps the actor was held by a red/yellow light or a stop sign.
    """

    ids: List[str]
    poses: np.ndarray
    velocities: np.ndarray
    speeds: np.ndarray
    stations: np.ndarray
    offsets: np.ndarray
    valid: np.ndarray
    zones: Dict[Tuple[int, int], List[ConflictZone]]
    yielded: np.ndarray
    cooperated: np.ndarray
    maneuver_step: np.ndarray
    light_stop_steps: np.ndarray

    def index(self, actor_id: str) -> int:
        """:param actor_id: id. :return: its row; KeyError naming the known ids if absent."""
        try:
            return self.ids.index(actor_id)
        except ValueError:
            raise KeyError(f"no actor '{actor_id}'; known: {self.ids}") from None

    def zone_entry_steps(self, i: int, j: int, lengths: Sequence[float]) -> Optional[Tuple[int, int]]:
        """Steps at which the fronts of actors i and j first reached their first conflict zone.

        :param i: actor row. :param j: actor row. :param lengths: [N] box lengths.
        :return: (step_i, step_j) with T for never, or None when the paths do not conflict.
        """
        zones = self.zones.get((i, j))
        if not zones:
            return None
        z = zones[0]
        t = self.stations.shape[1]
        out = []
        for k, start in ((i, z.start_a), (j, z.start_b)):
            reached = self.valid[k] & (self.stations[k] + lengths[k] / 2.0 >= start)
            out.append(int(np.argmax(reached)) if reached.any() else t)
        return out[0], out[1]
