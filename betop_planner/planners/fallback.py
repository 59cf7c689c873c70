"""The safety net every learned or rule-based planner shares: a step that raises, or returns a plan
that cannot be driven, falls back to a brake and the report says why, so a planner inside a
simulation never crashes it.

Every plan a guarded step returns is checked (:func:`plan_problem`): a :class:`Trajectory` of the
right shape, finite, at least 8 s long, and dynamically possible for the vehicle: no step implies
more than :attr:`PlanLimits.max_acceleration` (a first step implying ~450 m/s^2 at 60 m/s is not a
plan) or a yaw rate the kinematic bicycle cannot reach at that speed. A plan that fails is replaced
by the planner's brake, recorded as ``invalid_plan: <what>``. The brake itself is made finite: with a
NaN ego state it would be NaN, so the guard then holds the last finite ego state of the history
(``non_finite_fallback``) — the simulator always gets something it can track.

Optionally (``blind_check``) the guard also notices when a planner plans blind — an empty map, no
route, ego far from every lane — and counts the agents whose present state is not finite (they are
dropped from learned features); see :mod:`betop_planner.planners.blind`.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional

import numpy as np

from betop_planner.common.geometry import wrap_angle
from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.planners.interface import AbstractPlanner, PlannerInput
from betop_planner.trajectory import Trajectory, TrajectoryError
from betop_planner.scene import Scene

MAX_RECORDED_FALLBACKS = 20  # the report keeps the first reasons; the count is always complete
REASON_INVALID_PLAN = "invalid_plan"
REASON_NON_FINITE_FALLBACK = "non_finite_fallback"


class PlanRejected(Exception):
    """A planner's step returned a plan the guard does not pass on (raised only in strict mode)."""


@dataclass(frozen=True)
class PlanLimits:
    """What a trackable plan may imply; far beyond comfort, so only impossible plans are refused.

    :param max_acceleration: [m/s^2] largest acceleration or deceleration from the present speed
        to the plan's first step, the step the controller tracks next (10 g: no car does it; later
        steps are not bounded, since a planner's hard stop behind a leader or the jump from BeTop's
        trunk to its branch at 3 s is still a plan the tracker follows).
    :param max_steering_angle: [rad] the kinematic bicycle's steering limit (nuPlan's pi / 3); the
        yaw-rate bound at speed v is ``v * tan(max_steering_angle) / wheel_base``.
    :param min_yaw_speed: [m/s] speed used in that bound below it, so heading noise of a plan that
        barely moves is not mistaken for an impossible turn.
    :param wheel_base: [m] of the vehicle.
    :param yaw_steps: steps from the present whose yaw rate is bounded (the first second).
    """

    max_acceleration: float = 100.0
    max_steering_angle: float = math.pi / 3.0
    min_yaw_speed: float = 10.0
    wheel_base: float = PACIFICA.wheel_base
    yaw_steps: int = 10

    @staticmethod
    def for_vehicle(vehicle: VehicleParameters) -> "PlanLimits":
        """:param vehicle: ego geometry. :return: the limits with its wheel base."""
        return PlanLimits(wheel_base=vehicle.wheel_base)


def plan_problem(trajectory: object, limits: PlanLimits = PlanLimits()) -> Optional[str]:
    """Why a planner's output cannot be driven, or None when it can.

    :param trajectory: what the planner returned.
    :param limits: dynamic bounds.
    :return: a one-line reason, or None.
    """
    if not isinstance(trajectory, Trajectory):
        return f"the planner returned {type(trajectory).__name__}, not a Trajectory"
    try:
        trajectory.validate()
    except TrajectoryError as error:
        return str(error)
    s, dt = trajectory.states, trajectory.dt
    segment = np.linalg.norm(np.diff(s[:, : EgoIndex.Y + 1], axis=0), axis=-1) / dt  # [T-1] speed between steps
    present = float(np.hypot(s[0, EgoIndex.VX], s[0, EgoIndex.VY]))
    speeds = np.concatenate([[present], segment])
    accel = abs(speeds[1] - speeds[0]) / dt  # the present speed against the first step's
    if accel > limits.max_acceleration:
        return f"step 1 implies {accel:.0f} m/s^2 at {present:.1f} m/s (limit {limits.max_acceleration:g} m/s^2)"
    n = min(limits.yaw_steps, len(segment))
    yaw_rate = np.abs(wrap_angle(np.diff(s[: n + 1, EgoIndex.HEADING]))) / dt  # [n]
    bound = np.maximum(segment[:n], limits.min_yaw_speed) * math.tan(limits.max_steering_angle) / limits.wheel_base
    over = yaw_rate - bound
    k = int(np.argmax(over))
    if over[k] > 0:
        return f"step {k + 1} implies a yaw rate of {yaw_rate[k]:.2f} rad/s at {segment[k]:.1f} m/s (limit {bound[k]:.2f} rad/s)"
    return None


def hold_last_finite_state(scene: Scene, template: Optional[Trajectory] = None) -> Trajectory:
    """A standstill at ego's last finite state: the fallback of last resort, always finite.

    :param scene: the present scene (its ego history is searched from the present backwards).
    :param template: a trajectory whose length and step to copy (default 8 s at 0.1 s).
    :return: the held trajectory.
    """
    history = np.asarray(scene.ego_history, dtype=np.float64)
    finite_rows = np.nonzero(np.isfinite(history).all(-1))[0]
    held = np.zeros(EgoIndex.SIZE)
    if len(finite_rows):
        held[: EgoIndex.HEADING + 1] = history[finite_rows[-1], : EgoIndex.HEADING + 1]
    else:  # no whole finite state: keep the finite parts of the present pose
        pose = history[-1, : EgoIndex.HEADING + 1]
        held[: EgoIndex.HEADING + 1] = np.where(np.isfinite(pose), pose, 0.0)
    num, dt = (len(template.states), template.dt) if template is not None and len(template.states) >= 2 else (81, 0.1)
    time_s = scene.time_s if math.isfinite(scene.time_s) else 0.0
    return Trajectory(np.repeat(held[None], num, 0), time_s, dt)


class FallbackGuard:
    """Runs a planning step and, when it raises or returns an undrivable plan, returns the fallback instead.

    :param strict: re-raise instead of falling back (debugging / tests).
    :param max_recorded: how many reasons the report keeps.
    :param limits: dynamic bounds of a drivable plan.
    :param blind_check: also record when the planner plans blind and count non-finite agents
        (:class:`~betop_planner.planners.blind.BlindMonitor`); a blind step that cannot be planned
        meaningfully falls back.
    """

    def __init__(
        self,
        strict: bool = False,
        max_recorded: int = MAX_RECORDED_FALLBACKS,
        limits: PlanLimits = PlanLimits(),
        blind_check: bool = False,
    ) -> None:
        from betop_planner.planners.blind import BlindMonitor  # blind imports this module's names

        self.strict = strict
        self.max_recorded = max_recorded
        self.limits = limits
        self.count = 0
        self.records: List[Dict[str, object]] = []
        self.kinds: Dict[str, int] = {}
        self.blind: Optional[BlindMonitor] = BlindMonitor() if blind_check else None

    def reset(self) -> None:
        """Forget the fallbacks of a previous scenario."""
        self.count, self.records, self.kinds = 0, [], {}
        if self.blind is not None:
            self.blind.reset()

    def _record(self, iteration: int, kind: str, reason: str) -> None:
        self.count += 1
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        if len(self.records) < self.max_recorded:
            self.records.append({"iteration": int(iteration), "reason": reason})

    def run(
        self,
        iteration: int,
        plan: Callable[[], Trajectory],
        fallback: Callable[[], Trajectory],
        scene: Optional[Scene] = None,
    ) -> Trajectory:
        """:param iteration: simulation iteration (for the report). :param plan: the planning step.
        :param fallback: the safe trajectory (normally a brake).
        :param scene: the present scene; when given, the plan is checked (:func:`plan_problem`) and
            a non-finite fallback is replaced by :func:`hold_last_finite_state`.
        :return: the plan, or the fallback if it raised or was refused."""
        try:
            if scene is not None and self.blind is not None:
                blind = self.blind.check(scene)
                if blind is not None:  # nothing meaningful to plan with: brake, with the reason recorded
                    self._record(iteration, "blind", f"blind: {blind}")
                    return self._safe(iteration, fallback, scene)
            trajectory = plan()
            if scene is not None:
                problem = plan_problem(trajectory, self.limits)
                if problem is not None:
                    raise PlanRejected(problem)
            return trajectory
        except PlanRejected as error:
            if self.strict:
                raise
            self._record(iteration, REASON_INVALID_PLAN, f"{REASON_INVALID_PLAN}: {error}")
        except Exception as error:  # a planner must not stop the simulation; the report says why
            if self.strict:
                raise
            self._record(iteration, type(error).__name__, f"{type(error).__name__}: {error}")
        return self._safe(iteration, fallback, scene)

    def _safe(self, iteration: int, fallback: Callable[[], Trajectory], scene: Optional[Scene]) -> Trajectory:
        """The fallback, made finite when a scene says how (a NaN ego state makes a NaN brake)."""
        try:
            trajectory: Optional[Trajectory] = fallback()
            problem = plan_problem(trajectory, PlanLimits(max_acceleration=np.inf, max_steering_angle=math.pi / 2 - 1e-9))
        except Exception as error:  # noqa: BLE001 - the brake itself failed: hold instead
            trajectory, problem = None, f"{type(error).__name__}: {error}"
            if scene is None:
                raise
        if problem is None or scene is None:
            return trajectory
        self.kinds[REASON_NON_FINITE_FALLBACK] = self.kinds.get(REASON_NON_FINITE_FALLBACK, 0) + 1
        if len(self.records) < self.max_recorded:
            self.records.append({"iteration": int(iteration),
                                 "reason": f"{REASON_NON_FINITE_FALLBACK}: the brake is unusable ({problem}); holding the last finite ego state"})
        return hold_last_finite_state(scene, trajectory if isinstance(trajectory, Trajectory) else None)

    def report(self) -> Dict[str, object]:
        """:return: ``num_fallbacks``, their kinds, the first recorded ``fallbacks`` and, with
        ``blind_check``, the blind-step and non-finite-agent counts."""
        out: Dict[str, object] = {"num_fallbacks": self.count, "fallback_kinds": dict(self.kinds), "fallbacks": list(self.records)}
        if self.blind is not None:
            out.update(self.blind.report())
        return out


class GuardedPlanner(AbstractPlanner):
    """A planner whose every step is timed and guarded: subclasses write ``_plan`` and ``_braking``.

    Subclasses set ``self._map`` in ``initialize`` (None before), ``self._timer`` (a
    :class:`~betop_planner.planners.baselines.StepTimer`) and ``self._guard`` (a :class:`FallbackGuard`).
    """

    @abc.abstractmethod
    def _plan(self, scene: Scene) -> Trajectory:
        """:param scene: the present scene. :return: the plan (may raise: the guard brakes instead)."""

    @abc.abstractmethod
    def _braking(self, scene: Scene) -> Trajectory:
        """:param scene: the present scene. :return: the fallback brake."""

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: the scene. :return: the plan, or a brake when planning raised or the plan was refused."""
        if self._map is None:
            raise RuntimeError(f"{type(self).__name__}.initialize() must be called before compute_planner_trajectory()")
        self._timer.start()
        scene = current_input.scene
        try:
            return self._guard.run(current_input.iteration, lambda: self._plan(scene), lambda: self._braking(scene), scene)
        finally:
            self._timer.stop()
