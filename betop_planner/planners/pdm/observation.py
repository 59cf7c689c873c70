"""PDM's observation: the forecast occupancy of the other agents at every step of the horizon.

Built from a :class:`~betop_planner.planners.pdm.motion_models.AgentForecast` (as tuplan_garage's
``PDMObservation`` is built from its constant-velocity object manager). Occupancy is kept as
oriented boxes (pose + size per step) rather than shapely polygons, so that collision and TTC
checks over all proposals x steps x agents are one batched separating-axis test;
:meth:`PDMObservation.polygons` gives the polygons of one step where geometry is needed.

As in tuplan_garage, tracks whose box already intersects ego's footprint at the present (and
every track that did so at an earlier step, passed in ``previously_collided``) are ignored by the
scorer and the proposals' leader search: a collision that has happened cannot be avoided.
Red lights are not occupancy here; the proposals stop at the stop point of a red route connector
(as the IDM planner does) and the scorer ignores red lights as tuplan_garage does.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import shapely

from betop_planner.common.geometry import box_corners
from betop_planner.common.state import AgentType, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters, rear_axle_to_center
from betop_planner.metrics.samples import boxes_intersect
from betop_planner.planners.pdm.motion_models import AgentForecast, ForecastError

MODES_MOST_LIKELY = "most_likely"  # one box per agent: its most probable future
MODES_ALL = "all"  # one box per agent and mode: every alternative future must be avoided
_MODE_SEPARATOR = "#mode"


@dataclass(frozen=True)
class PDMObservation:
    """Occupancy of M objects over T + 1 steps (index 0 = present).

    :param ids: [M] object ids (track id, plus ``#mode<k>`` per alternative future in "all" mode).
    :param track_ids: [M] the track id each object belongs to.
    :param types: [M] AgentType values.
    :param sizes: [M, 2] (length, width).
    :param poses: [M, T+1, 3] box-centre poses.
    :param speeds: [M, T+1] speeds [m/s] (0 for static objects).
    :param velocities: [M, T+1, 2] world-frame velocities.
    :param valid: [M, T+1] the object exists at the step.
    :param ignored: [M] collided with ego at the present (or earlier): ignored by scorer and proposals.
    :param dt: [s] step.
    """

    ids: np.ndarray
    track_ids: np.ndarray
    types: np.ndarray
    sizes: np.ndarray
    poses: np.ndarray
    speeds: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray
    ignored: np.ndarray
    dt: float

    @property
    def num_objects(self) -> int:
        """:return: M."""
        return len(self.ids)

    @property
    def num_steps(self) -> int:
        """:return: T (steps after the present)."""
        return self.poses.shape[1] - 1

    @property
    def is_static(self) -> np.ndarray:
        """:return: [M] static objects (nuPlan ``StaticObject``: never 'moving')."""
        return self.types == int(AgentType.STATIC)

    @property
    def active(self) -> np.ndarray:
        """:return: [M, T+1] objects that take part in checks (existing and not ignored)."""
        return self.valid & ~self.ignored[:, None]

    @property
    def collided_track_ids(self) -> Sequence[str]:
        """:return: track ids ignored because they already intersect ego."""
        return sorted({str(t) for t in self.track_ids[self.ignored]})

    def polygons(self, step: int) -> np.ndarray:
        """:param step: 0..T. :return: [M] shapely polygons at that step (None where invalid)."""
        if not 0 <= step <= self.num_steps:
            raise IndexError(f"observation step {step} outside [0, {self.num_steps}]")
        corners = box_corners(self.poses[:, step], self.sizes[:, 0], self.sizes[:, 1])  # [M, 4, 2]
        polys = shapely.polygons(corners) if len(corners) else np.zeros(0, dtype=object)
        return np.where(self.valid[:, step], polys, None)  # type: ignore[arg-type, return-value]  # numpy's stubs: None is no ArrayLike

    def held(self, every: int) -> "PDMObservation":
        """The occupancy at a coarser time resolution: step t holds step ``every * (t // every)``
        (tuplan_garage's ``observation_sample_res``: its scorer sees the forecast every 0.2 s).

        :param every: steps between the kept forecast steps (1: unchanged).
        :return: the held observation.
        """
        if int(every) != every or every < 1:
            raise ForecastError(f"observation sample steps must be a positive integer, got {every!r}")
        if every == 1:
            return self
        src = (np.arange(self.num_steps + 1) // int(every)) * int(every)  # [T+1]
        return dataclasses.replace(
            self, poses=self.poses[:, src], speeds=self.speeds[:, src], velocities=self.velocities[:, src], valid=self.valid[:, src]
        )

    @staticmethod
    def from_forecast(
        forecast: AgentForecast,
        ego_state: np.ndarray,
        previously_collided: Sequence[str] = (),
        modes: str = MODES_MOST_LIKELY,
        vehicle: VehicleParameters = PACIFICA,
    ) -> "PDMObservation":
        """Occupancy from a forecast.

        :param forecast: the motion model's output.
        :param ego_state: [EgoIndex.SIZE] present ego state (rear axle).
        :param previously_collided: track ids that intersected ego at an earlier step.
        :param modes: "most_likely" (one future per agent) or "all" (every future is an obstacle).
        :param vehicle: ego geometry.
        :return: the observation.
        """
        if modes == MODES_MOST_LIKELY:
            fc = forecast.most_likely()
            assert fc.velocities is not None  # AgentForecast.__post_init__ sets it
            poses, vel = fc.poses[:, 0], fc.velocities[:, 0]  # [M, T+1, 3], [M, T+1, 2]
            ids, track_ids = fc.ids, fc.ids
            types, sizes, valid = fc.types, fc.sizes, fc.valid
        elif modes == MODES_ALL:
            n, k = forecast.num_agents, forecast.num_modes
            assert forecast.velocities is not None  # AgentForecast.__post_init__ sets it
            poses = forecast.poses.reshape(n * k, -1, 3)
            vel = forecast.velocities.reshape(n * k, -1, 2)
            track_ids = np.repeat(forecast.ids, k)
            ids = np.array([f"{t}{_MODE_SEPARATOR}{m}" if k > 1 else str(t) for t in forecast.ids for m in range(k)], dtype=object)
            types, sizes = np.repeat(forecast.types, k), np.repeat(forecast.sizes, k, axis=0)
            valid = np.repeat(forecast.valid, k, axis=0)
        else:
            raise ForecastError(f"unknown observation modes '{modes}'; valid: {MODES_MOST_LIKELY!r}, {MODES_ALL!r}")
        ids = np.asarray(ids, dtype=object)
        static = types == int(AgentType.STATIC)
        speeds = np.where(static[:, None], 0.0, np.hypot(vel[..., 0], vel[..., 1]))
        ego_center = rear_axle_to_center(np.asarray(ego_state, dtype=np.float64)[: EgoIndex.HEADING + 1], vehicle)
        touching = (
            valid[:, 0] & boxes_intersect(ego_center[None], vehicle.length, vehicle.width, poses[:, 0], sizes[:, 0], sizes[:, 1])
            if len(ids)
            else np.zeros(0, dtype=bool)
        )
        earlier = np.isin(track_ids.astype(str), np.asarray(list(previously_collided), dtype=str)) if len(ids) else touching
        return PDMObservation(
            ids=ids,
            track_ids=np.asarray(track_ids, dtype=object),
            types=np.asarray(types, dtype=np.int64),
            sizes=np.asarray(sizes, dtype=np.float64),
            poses=np.asarray(poses, dtype=np.float64),
            speeds=speeds,
            velocities=np.asarray(vel, dtype=np.float64),
            valid=np.asarray(valid, dtype=bool),
            ignored=np.asarray(touching | earlier, dtype=bool),
            dt=forecast.dt,
        )
