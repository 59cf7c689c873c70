"""The safety net every learned or rule-based planner shares: a step that raises, or returns a plan
that cannot be driven, falls back to a brake and the report says why, so a planner inside a
simulation never crashes it.

Every plan a guarded step returns is checked over its whole horizon (:func:`plan_problem`): a
:class:`Trajectory` of the right shape, finite, at least 8 s long, and dynamically possible for the
vehicle at every step, judged from its poses: no step longer than a bounded speed allows
(:attr:`PlanLimits.max_speed`: a plan that jumps 200 m between two steps is not a plan), no
longitudinal acceleration beyond :attr:`PlanLimits.max_acceleration`, from the present speed to
the first step (a first step implying ~450 m/s^2 at 60 m/s is not a plan) and between the mean
speeds of consecutive half seconds after it (a plan reversing at 30 m/s is not one either), and no yaw rate the kinematic bicycle cannot reach at that
speed (a heading flipped by 3 rad for one step is not a turn). A plan that fails is replaced by the
planner's brake, recorded as ``invalid_plan: <what>``. The brake itself is made finite: with a NaN
ego state it would be NaN, so the guard then holds the last finite ego state of the history
(``non_finite_fallback``) — the simulator always gets something it can track.

``initialize()`` is guarded as well (:class:`GuardedPlanner`): when it raises (an empty route, a
route the map does not hold, an empty map), the reason is kept and every step of the scenario
brakes, recorded as ``initialize_failed: <what>``, instead of the simulation losing the planner.

Optionally (``blind_check``) the guard also notices when a planner plans blind — an empty map, no
route, ego far from every lane — and counts the agents whose present state is not finite (they are
dropped from learned features); see :mod:`betop_planner.planners.blind`.
"""

from __future__ import annotations

import abc
import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional, cast

import numpy as np

from betop_planner.common.geometry import wrap_angle
from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.planners.interface import AbstractPlanner, PlannerInitialization, PlannerInput
from betop_planner.scene import Scene
from betop_planner.trajectory import Trajectory, TrajectoryError

if TYPE_CHECKING:  # for annotations only: baselines imports this module
    from betop_planner.maps.map_model import RoadMap
    from betop_planner.planners.baselines import StepTimer

MAX_RECORDED_FALLBACKS = 20  # the report keeps the first reasons; the count is always complete
REASON_INVALID_PLAN = "invalid_plan"
REASON_NON_FINITE_FALLBACK = "non_finite_fallback"
REASON_INITIALIZE = "initialize_failed"


class PlanRejected(Exception):
    """A planner's step returned a plan the guard does not pass on (raised only in strict mode)."""


@dataclass(frozen=True)
class PlanLimits:
    """What a trackable plan may imply at any step; far beyond comfort, so that only impossible
    plans are refused.

    The bounds sit well above what real plans show (IDM, PDM-Closed, BeTop, BeTop-PDM and log replay
    over the ``mini`` suite, every scenario type, CLS-NR and CLS-R; the largest values measured are
    in brackets): BeTop's network plans are jittery (step lengths of 0.2-1.8 m in a row at 10 m/s,
    headings turning by 0.4 rad in a step, a jump where the 3 s trunk meets its branch), and IDM's
    and PDM's proposals stop dead at a leader's rear in one step; the tracker follows all of them.

    :param max_speed: [m/s] fastest speed a step's length may imply (144 km/h, beyond nuPlan's urban
        roads); ego's present speed when it is faster, so that a brake from a higher speed passes.
    :param step_slack: [m] added to every step's allowed length (BeTop's trunk-to-branch seam: 3.9 m
        in one step; the limit at 40 m/s is 6 m).
    :param max_acceleration: [m/s^2] largest longitudinal acceleration or deceleration (10 g: no car
        does it) of the present speed against the plan's first step, the step the controller tracks
        next (IDM 59, BeTop 12), and of every later ``accel_window_s``'s mean speed against the
        window before it (BeTop 52, IDM 24, PDM-Closed 22, log replay 4.5): per step, a dead stop
        from 14 m/s is 140 m/s^2 and BeTop's jitter up to 365 m/s^2, while over 0.5 s a plan
        that reverses at 25 m/s, or speeds up beyond the speed bound, still shows.
    :param accel_window_s: [s] the window of those mean speeds.
    :param max_steering_angle: [rad] the kinematic bicycle's steering limit (nuPlan's pi / 3); the
        yaw-rate bound at speed v is ``v * tan(max_steering_angle) / wheel_base + yaw_rate_slack``
        at every step (BeTop reaches 39 % of it, IDM 35 %).
    :param min_yaw_speed: [m/s] speed used in that bound below it, so heading noise of a plan that
        barely moves is not mistaken for an impossible turn.
    :param yaw_rate_slack: [rad/s] added to that bound (a network's heading jitter).
    :param wheel_base: [m] of the vehicle.
    """

    max_speed: float = 40.0
    step_slack: float = 2.0
    max_acceleration: float = 100.0
    accel_window_s: float = 0.5
    max_steering_angle: float = math.pi / 3.0
    min_yaw_speed: float = 10.0
    yaw_rate_slack: float = 3.0
    wheel_base: float = PACIFICA.wheel_base

    @staticmethod
    def for_vehicle(vehicle: VehicleParameters) -> "PlanLimits":
        """:param vehicle: ego geometry. :return: the limits with its wheel base."""
        return PlanLimits(wheel_base=vehicle.wheel_base)


@dataclass(frozen=True)
class PlanMotion:
    """A plan's motion between consecutive states, from its poses (segment k joins states k and
    k + 1: it is step k + 1 in messages).

    :param step_length: [T-1] distance travelled in each step [m].
    :param speed: [T-1] longitudinal speed of each step (along its mean heading; negative backwards) [m/s].
    :param yaw_rate: [T-1] absolute heading change of each step over the step [rad/s].
    :param present_speed: [m/s] ego's present longitudinal speed (states[0]'s body-frame vx).
    :param dt: [s] step.
    """

    step_length: np.ndarray
    speed: np.ndarray
    yaw_rate: np.ndarray
    present_speed: float
    dt: float

    @staticmethod
    def of(trajectory: Trajectory) -> "PlanMotion":
        """:param trajectory: a validated (finite) plan. :return: its motion."""
        s, dt = trajectory.states, trajectory.dt
        delta = np.diff(s[:, : EgoIndex.Y + 1], axis=0)  # [T-1, 2]
        turn = wrap_angle(np.diff(s[:, EgoIndex.HEADING]))  # [T-1]
        mid = s[:-1, EgoIndex.HEADING] + 0.5 * turn  # each step's mean heading
        along = delta[:, 0] * np.cos(mid) + delta[:, 1] * np.sin(mid)
        return PlanMotion(np.linalg.norm(delta, axis=-1), along / dt, np.abs(turn) / dt, float(s[0, EgoIndex.VX]), dt)


def _step_length_problem(motion: PlanMotion, limits: PlanLimits) -> Optional[str]:
    """:return: the first step longer than the speed bound allows, or None."""
    speed_bound = max(limits.max_speed, abs(motion.present_speed))
    allowed = speed_bound * motion.dt + limits.step_slack
    over = motion.step_length > allowed
    if not over.any():
        return None
    k = int(np.argmax(over))  # the first one
    return (
        f"step {k + 1} moves {motion.step_length[k]:.1f} m in {motion.dt:g} s (limit {allowed:.1f} m: {speed_bound:g} m/s + {limits.step_slack:g} m)"
    )


def _yaw_rate_problem(motion: PlanMotion, limits: PlanLimits) -> Optional[str]:
    """:return: the first step turning faster than the bicycle can at its speed, or None."""
    speed = motion.step_length / motion.dt
    reach = math.tan(limits.max_steering_angle) / limits.wheel_base
    bound = np.maximum(speed, limits.min_yaw_speed) * reach + limits.yaw_rate_slack
    over = motion.yaw_rate > bound
    if not over.any():
        return None
    k = int(np.argmax(over))
    return f"step {k + 1} implies a yaw rate of {motion.yaw_rate[k]:.2f} rad/s at {speed[k]:.1f} m/s (limit {bound[k]:.2f} rad/s)"


def _acceleration_problem(motion: PlanMotion, limits: PlanLimits) -> Optional[str]:
    """:return: the first acceleration beyond the bound: step 1 against the present speed, then
    each window's mean speed against the window before it; or None."""
    first = abs(motion.speed[0] - motion.present_speed) / motion.dt
    if first > limits.max_acceleration:
        return f"step 1 implies {first:.0f} m/s^2 at {motion.present_speed:.1f} m/s (limit {limits.max_acceleration:g} m/s^2)"
    w = max(int(round(limits.accel_window_s / motion.dt)), 1)
    if len(motion.speed) < 2 * w:
        return None
    travelled = np.concatenate([[0.0], np.cumsum(motion.speed)])  # [T], in units of dt
    mean = (travelled[w:] - travelled[:-w]) / w  # [T-w], mean speed of steps k + 1 .. k + w
    accel = np.abs(mean[w:] - mean[:-w]) / (w * motion.dt)  # window k + w against window k
    over = accel > limits.max_acceleration
    if not over.any():
        return None
    k = int(np.argmax(over))
    return (
        f"steps {k + 1}-{k + 2 * w} imply {accel[k]:.0f} m/s^2: their mean speed goes from {mean[k]:.1f} to "
        f"{mean[k + w]:.1f} m/s within {w * motion.dt:g} s (limit {limits.max_acceleration:g} m/s^2)"
    )


#: in this order: a jump or a flipped heading also implies a huge acceleration, but is named for what it is
_DYNAMIC_CHECKS = (_step_length_problem, _yaw_rate_problem, _acceleration_problem)


def plan_problem(trajectory: object, limits: Optional[PlanLimits] = PlanLimits()) -> Optional[str]:
    """Why a planner's output cannot be driven, or None when it can.

    :param trajectory: what the planner returned.
    :param limits: dynamic bounds, checked at every step of the horizon (None: shape, finiteness
        and length only).
    :return: a one-line reason, or None.
    """
    if not isinstance(trajectory, Trajectory):
        return f"the planner returned {type(trajectory).__name__}, not a Trajectory"
    try:
        trajectory.validate()
    except TrajectoryError as error:
        return str(error)
    if limits is None:
        return None
    motion = PlanMotion.of(trajectory)
    for check in _DYNAMIC_CHECKS:
        problem = check(motion, limits)
        if problem is not None:
            return problem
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
        self.initialize_failure: Optional[str] = None

    def reset(self) -> None:
        """Forget the fallbacks (and a failed initialisation) of a previous scenario."""
        self.count, self.records, self.kinds = 0, [], {}
        self.initialize_failure = None
        if self.blind is not None:
            self.blind.reset()

    def fail_initialization(self, reason: str) -> None:
        """Remember why ``initialize()`` failed: every step of this scenario then brakes with it.

        :param reason: one line, e.g. ``MapError: empty route (IDM planner, scenario 'x')``.
        """
        self.initialize_failure = " ".join(reason.split())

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
        :return: the plan, or the fallback if it raised or was refused (always the fallback after a
            failed initialisation: the planner has nothing valid to plan on)."""
        if self.initialize_failure is not None:
            # one record says why (the first braked step); the count has every step
            self.count += 1
            self.kinds[REASON_INITIALIZE] = self.kinds.get(REASON_INITIALIZE, 0) + 1
            if self.kinds[REASON_INITIALIZE] == 1 and len(self.records) < self.max_recorded:
                self.records.append({"iteration": int(iteration), "reason": f"{REASON_INITIALIZE}: {self.initialize_failure}"})
            return self._safe(iteration, fallback, scene)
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
            problem = plan_problem(trajectory, None)  # a brake need only be trackable: shape, finite, long enough
        except Exception as error:  # noqa: BLE001 - the brake itself failed: hold instead
            trajectory, problem = None, f"{type(error).__name__}: {error}"
            if scene is None:
                raise
        if problem is None or scene is None:
            # cast: reached only when fallback() returned (had it raised, a missing scene re-raises and a scene leaves a problem)
            return cast(Trajectory, trajectory)
        self.kinds[REASON_NON_FINITE_FALLBACK] = self.kinds.get(REASON_NON_FINITE_FALLBACK, 0) + 1
        if len(self.records) < self.max_recorded:
            self.records.append(
                {
                    "iteration": int(iteration),
                    "reason": f"{REASON_NON_FINITE_FALLBACK}: the brake is unusable ({problem}); holding the last finite ego state",
                }
            )
        return hold_last_finite_state(scene, trajectory if isinstance(trajectory, Trajectory) else None)

    def report(self) -> Dict[str, object]:
        """:return: ``num_fallbacks``, their kinds, the first recorded ``fallbacks``, after a failed
        initialisation its reason (``initialize_failure``) and, with ``blind_check``, the blind-step
        and non-finite-agent counts."""
        out: Dict[str, object] = {"num_fallbacks": self.count, "fallback_kinds": dict(self.kinds), "fallbacks": list(self.records)}
        if self.initialize_failure is not None:
            out["initialize_failure"] = self.initialize_failure
        if self.blind is not None:
            out.update(self.blind.report())
        return out


def _guarded_initialize(initialize: Callable[[Any, PlannerInitialization], None]) -> Callable[[Any, PlannerInitialization], None]:
    """Wrap a :class:`GuardedPlanner` subclass's ``initialize``: a failure is kept, not raised.

    :param initialize: the subclass's own method.
    :return: the method that records its failure in the guard (re-raised with ``strict``).
    """

    @functools.wraps(initialize)
    def guarded(self: "GuardedPlanner", initialization: PlannerInitialization) -> None:
        self._guard.reset()  # a failure of the previous scenario must not outlive it
        try:
            initialize(self, initialization)
        except Exception as error:  # any cause: the steps brake with it and the report says why
            if self._guard.strict:
                raise
            # the planner may have failed before resetting its statistics
            self._timer.reset()
            self._guard.reset()
            self._guard.fail_initialization(f"{type(error).__name__}: {error}")

    return guarded


class GuardedPlanner(AbstractPlanner):
    """A planner whose every step is timed and guarded: subclasses write ``initialize``, ``_plan`` and ``_braking``.

    Subclasses set ``self._map`` in ``initialize`` (None before), ``self._timer`` (a
    :class:`~betop_planner.planners.baselines.StepTimer`) and ``self._guard`` (a :class:`FallbackGuard`).
    A subclass's ``initialize`` is wrapped when the class is created (:func:`_guarded_initialize`),
    so that every guarded planner, present or future, turns a failed initialisation (an empty route,
    a route the map does not hold, an empty map) into a brake at every step with the reason in its
    report, as a failed step is, instead of the simulator losing the planner for the scenario.
    """

    # set by every subclass (see above); declared for the checks below
    _map: Optional[RoadMap]
    _timer: StepTimer
    _guard: FallbackGuard

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "initialize" in cls.__dict__:
            setattr(cls, "initialize", _guarded_initialize(cls.__dict__["initialize"]))  # setattr: mypy refuses assigning to a method

    @abc.abstractmethod
    def _plan(self, scene: Scene) -> Trajectory:
        """:param scene: the present scene. :return: the plan (may raise: the guard brakes instead)."""

    @abc.abstractmethod
    def _braking(self, scene: Scene) -> Trajectory:
        """:param scene: the present scene. :return: the fallback brake."""

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: the scene. :return: the plan, or a brake when planning raised, the plan
        was refused or ``initialize`` failed."""
        if self._map is None and self._guard.initialize_failure is None:
            raise RuntimeError(f"{type(self).__name__}.initialize() must be called before compute_planner_trajectory()")
        self._timer.start()
        scene = current_input.scene
        try:
            return self._guard.run(current_input.iteration, lambda: self._plan(scene), lambda: self._braking(scene), scene)
        finally:
            self._timer.stop()
