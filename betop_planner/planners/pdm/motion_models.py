"""Motion models: what PDM-Closed (and PDMScore) assume the other agents will do.

Every model answers :meth:`MotionModel.predict` with an :class:`AgentForecast`: box-centre poses
of each agent over the horizon at the planner's step, index 0 being the present. A model may
return ``K`` alternative futures per agent with probabilities; PDM's observation then uses the
most likely one or all of them (see :class:`~betop_planner.planners.pdm.observation.PDMObservation`).

- :class:`ConstantVelocityMotionModel` is PDM-Closed's own forecast (``PDMObjectManager``):
  agents move along their heading (flipped when they drive backwards) at their present speed;
  static objects stay where they are.
- :class:`LogReplayMotionModel` replays the logged futures of a :class:`ScenarioLog`
  (non-reactive agents; what PDMScore / navsim's metric cache score against).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from betop_planner.common.geometry import wrap_angle
from betop_planner.common.state import AgentIndex, AgentType, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters, rear_axle_to_center
from betop_planner.scene import AgentTracks, ScenarioLog, Scene

try:  # Python >= 3.8
    from typing import Protocol
except ImportError:  # pragma: no cover
    from typing_extensions import Protocol  # type: ignore


class ForecastError(ValueError):
    """A forecast has inconsistent shapes or non-finite valid poses."""


@dataclass(frozen=True)
class AgentForecast:
    """Predicted futures of N agents over T + 1 steps (index 0 = present).

    :param ids: [N] track ids (str).
    :param types: [N] AgentType values.
    :param sizes: [N, 2] box (length, width).
    :param poses: [N, T+1, 3] or [N, K, T+1, 3] box-centre (x, y, heading), world frame.
    :param valid: [N, T+1] True where the agent exists.
    :param dt: [s] step.
    :param probabilities: [N, K] mode probabilities (None for a single future).
    :param velocities: [N, (K,) T+1, 2] world-frame velocities; None = finite differences of the poses.
    """

    ids: np.ndarray
    types: np.ndarray
    sizes: np.ndarray
    poses: np.ndarray
    valid: np.ndarray
    dt: float
    probabilities: Optional[np.ndarray] = None
    velocities: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=object).reshape(-1)
        n = len(ids)
        poses = np.asarray(self.poses, dtype=np.float64)
        if poses.ndim == 3:
            poses = poses[:, None]
        if poses.ndim != 4 or poses.shape[0] != n or poses.shape[-1] != 3:
            raise ForecastError(f"forecast poses must be [N={n}, T+1, 3] or [N, K, T+1, 3], got {np.shape(self.poses)}")
        k, t = poses.shape[1], poses.shape[2]
        valid = np.asarray(self.valid, dtype=bool)
        if valid.shape != (n, t):
            raise ForecastError(f"forecast valid must be [{n}, {t}], got {valid.shape}")
        probs = self.probabilities
        if probs is None:
            if k != 1:
                raise ForecastError(f"a forecast with K={k} futures needs probabilities [N, K]")
            probs = np.ones((n, 1))
        probs = np.asarray(probs, dtype=np.float64)
        if probs.shape != (n, k):
            raise ForecastError(f"forecast probabilities must be [{n}, {k}], got {probs.shape}")
        vel = self.velocities
        if vel is None:
            vel = np.gradient(poses[..., :2], self.dt, axis=2) if t > 1 else np.zeros(poses.shape[:-1] + (2,))
        vel = np.asarray(vel, dtype=np.float64)
        if vel.ndim == 3:
            vel = vel[:, None]
        if vel.shape != poses.shape[:-1] + (2,):
            raise ForecastError(f"forecast velocities must be {poses.shape[:-1] + (2,)}, got {vel.shape}")
        mask = np.broadcast_to(valid[:, None, :], poses.shape[:-1])
        if not np.isfinite(poses[mask]).all():
            bad = sorted({str(ids[i]) for i in np.nonzero(~np.isfinite(poses).all(-1) & mask)[0]})
            raise ForecastError(f"forecast holds non-finite valid poses for agents {bad[:5]}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ForecastError(f"forecast dt must be positive, got {self.dt}")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "types", np.asarray(self.types, dtype=np.int64).reshape(n))
        object.__setattr__(self, "sizes", np.asarray(self.sizes, dtype=np.float64).reshape(n, 2))
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "probabilities", probs)
        object.__setattr__(self, "velocities", np.where(mask[..., None], vel, 0.0))

    @property
    def num_agents(self) -> int:
        """:return: N."""
        return len(self.ids)

    @property
    def num_modes(self) -> int:
        """:return: K."""
        return self.poses.shape[1]

    @property
    def num_steps(self) -> int:
        """:return: T (steps after the present)."""
        return self.poses.shape[2] - 1

    def most_likely(self) -> "AgentForecast":
        """:return: the single-future forecast of each agent's most probable mode."""
        assert self.probabilities is not None and self.velocities is not None  # __post_init__ sets both
        best = np.argmax(self.probabilities, axis=1)  # [N]
        rows = np.arange(self.num_agents)
        return AgentForecast(
            self.ids,
            self.types,
            self.sizes,
            self.poses[rows, best],
            self.valid,
            self.dt,
            velocities=self.velocities[rows, best],
        )

    @staticmethod
    def empty(num_steps: int, dt: float) -> "AgentForecast":
        """:param num_steps: T. :param dt: [s]. :return: a forecast without agents."""
        return AgentForecast(
            np.zeros(0, dtype=object),
            np.zeros(0, dtype=np.int64),
            np.zeros((0, 2)),
            np.zeros((0, num_steps + 1, 3)),
            np.zeros((0, num_steps + 1), dtype=bool),
            dt,
        )


class MotionModel(Protocol):
    """Anything that forecasts the other agents of a scene."""

    def predict(self, scene: Scene, horizon_steps: int, dt: float) -> AgentForecast:
        """:param scene: the present scene. :param horizon_steps: T. :param dt: [s] step.
        :return: forecast over T + 1 steps (index 0 = present)."""
        ...


def _check_horizon(horizon_steps: int, dt: float) -> None:
    if int(horizon_steps) != horizon_steps or horizon_steps < 0:
        raise ForecastError(f"horizon_steps must be a non-negative integer, got {horizon_steps!r}")
    if not (np.isfinite(dt) and dt > 0):
        raise ForecastError(f"dt must be positive, got {dt!r}")


@dataclass(frozen=True)
class ConstantVelocityMotionModel:
    """PDM-Closed's forecast: constant speed along the (direction-corrected) heading.

    :param radius: [m] agents farther than this from ego's box centre are dropped (PDM's map radius).
    :param vehicle: ego geometry (where its box centre lies).
    """

    radius: float = 50.0
    vehicle: VehicleParameters = PACIFICA

    def predict(self, scene: Scene, horizon_steps: int, dt: float) -> AgentForecast:
        """:param scene: present scene. :param horizon_steps: T. :param dt: [s].
        :return: forecast of the agents observed now."""
        _check_horizon(horizon_steps, dt)
        agents = scene.agents
        present = agents.states[:, -1]  # [N, 5]
        # measured from ego's box centre, as PDMObservation measures its map radius
        ego_center = rear_axle_to_center(scene.ego_state[: EgoIndex.HEADING + 1], self.vehicle)
        keep = agents.valid[:, -1] & (np.linalg.norm(present[:, :2] - ego_center[:2], axis=-1) <= self.radius)
        idx = np.nonzero(keep)[0]
        if len(idx) == 0:
            return AgentForecast.empty(int(horizon_steps), dt)
        st = present[idx]
        heading = st[:, AgentIndex.HEADING]
        vxy = st[:, AgentIndex.VX : AgentIndex.VY + 1]  # [A, 2]
        speed = np.hypot(vxy[:, 0], vxy[:, 1])
        # PDMObjectManager: an agent whose velocity points backwards moves along heading + pi
        forward = np.abs(wrap_angle(heading - np.arctan2(vxy[:, 1], vxy[:, 0]))) < np.pi / 2
        move = np.where(forward, heading, heading + np.pi)
        static = agents.types[idx] == int(AgentType.STATIC)
        dxy = np.where(static[:, None], 0.0, np.stack([np.cos(move), np.sin(move)], -1) * speed[:, None])  # [A, 2]
        times = dt * np.arange(int(horizon_steps) + 1)  # [T+1]
        poses = np.empty((len(idx), len(times), 3))
        poses[..., :2] = st[:, None, :2] + times[None, :, None] * dxy[:, None]
        poses[..., 2] = heading[:, None]
        vel = np.broadcast_to(dxy[:, None], (len(idx), len(times), 2))
        return AgentForecast(
            agents.ids[idx],
            agents.types[idx],
            agents.sizes[idx],
            poses,
            np.ones((len(idx), len(times)), dtype=bool),
            dt,
            velocities=vel,
        )


class LogReplayMotionModel:
    """The logged futures of a scenario (non-reactive agents), including agents that appear later.

    :param log: the scenario log the scenes come from.
    :param radius: [m] agents never within this distance of ego's present rear axle over the horizon are dropped.
    """

    def __init__(self, log: ScenarioLog, radius: float = 100.0) -> None:
        self._log = log
        self._radius = float(radius)

    def predict(self, scene: Scene, horizon_steps: int, dt: float) -> AgentForecast:
        """:param scene: a scene of the log. :param horizon_steps: T. :param dt: [s], must be the log's step.
        :return: logged states over [now, now + T]; steps past the log's end are invalid."""
        _check_horizon(horizon_steps, dt)
        log = self._log
        if scene.scenario_id != log.scenario_id:
            raise ForecastError(f"log replay of '{log.scenario_id}' asked about scene of '{scene.scenario_id}'")
        if abs(dt - log.dt) > 1e-9:
            raise ForecastError(f"log replay needs dt = the log's step {log.dt}, got {dt}")
        k = log.step_index(scene.iteration)
        t = int(horizon_steps) + 1
        tracks: AgentTracks = log.agents.slice_time(k, min(k + t, log.num_steps))
        states = np.zeros((tracks.num_agents, t, AgentIndex.SIZE))
        valid = np.zeros((tracks.num_agents, t), dtype=bool)
        states[:, : tracks.num_steps] = tracks.states
        valid[:, : tracks.num_steps] = tracks.valid
        near = (np.linalg.norm(states[..., :2] - scene.ego_state[:2], axis=-1) <= self._radius) & valid
        keep = near.any(axis=1)
        idx = np.nonzero(keep)[0]
        if len(idx) == 0:
            return AgentForecast.empty(int(horizon_steps), dt)
        st = np.where(valid[idx, :, None], states[idx], 0.0)
        return AgentForecast(
            tracks.ids[idx],
            tracks.types[idx],
            tracks.sizes[idx],
            st[..., :3],
            valid[idx],
            dt,
            velocities=st[..., AgentIndex.VX : AgentIndex.VY + 1],
        )
