"""The closed-loop simulator: nuPlan's stepping over a :class:`~betop_planner.scene.ScenarioLog`.

Stepping (nuPlan's ``Simulation`` + ``StepSimulationTimeController``): a log of I iterations
(150 at 0.1 s) gives I ego states; the planner is called at iterations 0 .. I-2 (149 calls) and
after each call the ego controller and the agent policy advance one step. The history buffer a
planner sees holds the last ``log.num_history + 1`` (21) states of ego and agents, oldest first;
at iteration 0 its past is the log's (nuPlan fills its buffer from the scenario's past), its
present the simulated iteration-0 state. nuPlan's own buffer is one state longer (22: it adds one
database interval to the 2 s duration); the project's contract is 21, so that is what we hand over.

Challenges (nuPlan's ``open_loop_boxes`` / ``closed_loop_nonreactive_agents`` /
``closed_loop_reactive_agents`` experiment configs):

- OPEN_LOOP: ego replays the log (``LogPlaybackController``), agents replay the log; the planner is
  still called every step and its trajectories are recorded for the open-loop metrics.
- CLOSED_LOOP_NONREACTIVE: the controller (nuPlan's two-stage LQR + kinematic bicycle by default)
  tracks the planner's trajectory; agents replay the log.
- CLOSED_LOOP_REACTIVE: as above, with vehicles as IDM agents (:class:`~betop_planner.sim.idm_agents.IDMAgents`).
- CLOSED_LOOP_INTERACTIVE (not nuPlan's): the synthetic scenario's own driver moves every actor,
  the simulated ego among them (:class:`~betop_planner.sim.interactive_agents.InteractiveAgents`).

Oracle planners (``requires_scenario = True``, e.g. log replay) receive the log through
``planner.initialize_with_log(log)``, called right before ``planner.initialize``; any other planner
never sees the log. A planner with ``requires_scenario = True`` and no such method is a failure.

Failure isolation (nuPlan aborts the simulation and reports no metrics; we keep the run so metrics
can still be computed and a failure is scored, not lost): when ``initialize`` or
``compute_planner_trajectory`` raises, returns something that is not a :class:`Trajectory`, a
trajectory that fails :meth:`Trajectory.validate` (non-finite, empty, shorter than 8 s), one that
starts at the wrong time, or one the controller cannot track, the simulator records
``SimulationHistory.failure = "iteration <i>: <reason>"``, stops calling the planner, and from that
iteration on drives ego by an emergency brake: a constant deceleration to standstill along its
present heading (integrated exactly, not through the controller, so the braking is the same
whatever controller is used). The brake trajectory is recorded in place of the planner's for the
remaining iterations (so ``trajectories`` always has I-1 entries) and their ``step_times_s`` are NaN.
In open loop ego keeps replaying the log after a failure.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Protocol, Tuple, Union

import numpy as np

from betop_planner.common.state import DT, EgoIndex
from betop_planner.history import Challenge, SimulationHistory
from betop_planner.planners.baselines import braking_speeds, straight_line_trajectory
from betop_planner.planners.interface import AbstractPlanner, PlannerInitialization, PlannerInput
from betop_planner.scene import AgentTracks, ScenarioLog, Scene
from betop_planner.sim.agents import AgentPolicy, LogReplayAgents
from betop_planner.sim.idm_agents import IDMAgents, IDMAgentsConfig
from betop_planner.trajectory import MIN_PLAN_HORIZON_S, Trajectory

#: [m/s^2] deceleration of the emergency brake after a planner failure; just inside nuPlan's
#: comfort bound on longitudinal deceleration (-4.05 m/s^2) so the brake alone is not a comfort failure
EMERGENCY_DECELERATION = 4.0
#: [s] how far a trajectory's start may be from the present iteration's time
START_TIME_TOLERANCE_S = 1e-3


class SimulationError(ValueError):
    """The simulator was given something it cannot run (a bad log, a bad configuration)."""


class PlannerFailure(Exception):
    """Why one planner step could not be used; the message becomes ``SimulationHistory.failure``."""


class EgoController(Protocol):
    """What the simulator needs of an ego controller (``betop_planner.control.controller``).

    ``step`` maps the present state, the trajectory to track and the present time to the state one
    step later. A controller may also define ``reset()``; the simulator calls it before each run.
    """

    def step(self, ego_state: np.ndarray, trajectory: Trajectory, time_s: float, dt: float = DT) -> np.ndarray:
        """Advance ego one step.

        :param ego_state: [EgoIndex.SIZE] present state.
        :param trajectory: the plan to track.
        :param time_s: [s] present time.
        :param dt: [s] step.
        :return: [EgoIndex.SIZE] state at ``time_s + dt``.
        """


def default_controller() -> EgoController:
    """:return: nuPlan's default ego controller (two-stage: LQR tracker + kinematic bicycle)."""
    from betop_planner.control.controller import TwoStageController  # lazy: the sim imports without it

    return TwoStageController()


def emergency_brake_trajectory(
    ego_state: np.ndarray,
    time_s: float,
    num_steps: int,
    dt: float = DT,
    deceleration: float = EMERGENCY_DECELERATION,
) -> Trajectory:
    """Constant deceleration to standstill along the present heading.

    :param ego_state: [EgoIndex.SIZE] present state.
    :param time_s: [s] present time.
    :param num_steps: steps after the present.
    :param dt: [s] step.
    :param deceleration: [m/s^2] positive deceleration.
    :return: the braking trajectory, states[0] = ego_state.
    """
    speed = float(np.hypot(ego_state[EgoIndex.VX], ego_state[EgoIndex.VY]))
    return straight_line_trajectory(ego_state, braking_speeds(speed, deceleration, num_steps, dt), time_s, dt)


def _brake_step(ego_state: np.ndarray, dt: float, deceleration: float) -> np.ndarray:
    """One exact step of the emergency brake.

    :param ego_state: [EgoIndex.SIZE] present state.
    :param dt: [s] step.
    :param deceleration: [m/s^2] positive deceleration.
    :return: [EgoIndex.SIZE] state after dt: speed lowered (not below 0), pose advanced along the heading.
    """
    v = max(float(np.hypot(ego_state[EgoIndex.VX], ego_state[EgoIndex.VY])), 0.0)
    t_stop = min(dt, v / deceleration)
    dist = v * t_stop - 0.5 * deceleration * t_stop**2
    out = np.zeros_like(ego_state)
    h = ego_state[EgoIndex.HEADING]
    out[EgoIndex.X] = ego_state[EgoIndex.X] + dist * np.cos(h)
    out[EgoIndex.Y] = ego_state[EgoIndex.Y] + dist * np.sin(h)
    out[EgoIndex.HEADING] = h
    out[EgoIndex.VX] = max(v - deceleration * dt, 0.0)
    out[EgoIndex.AX] = -deceleration if out[EgoIndex.VX] > 0.0 else 0.0
    return out


@dataclass(frozen=True)
class SimulatorConfig:
    """Knobs of :class:`Simulator`.

    :param challenge: which of nuPlan's three challenges.
    :param min_plan_horizon_s: [s] shortest trajectory accepted from a planner.
    :param emergency_deceleration: [m/s^2] brake after a planner failure.
    :param idm: reactive agent parameters (used by CLOSED_LOOP_REACTIVE only).
    """

    challenge: Challenge = Challenge.CLOSED_LOOP_NONREACTIVE
    min_plan_horizon_s: float = MIN_PLAN_HORIZON_S
    emergency_deceleration: float = EMERGENCY_DECELERATION
    idm: IDMAgentsConfig = IDMAgentsConfig()

    def __post_init__(self) -> None:
        object.__setattr__(self, "challenge", Challenge.parse(self.challenge))
        if not (np.isfinite(self.min_plan_horizon_s) and self.min_plan_horizon_s >= 0):
            raise SimulationError(f"SimulatorConfig.min_plan_horizon_s must be >= 0, got {self.min_plan_horizon_s}")
        if not (np.isfinite(self.emergency_deceleration) and self.emergency_deceleration > 0):
            raise SimulationError(f"SimulatorConfig.emergency_deceleration must be positive, got {self.emergency_deceleration}")


class Simulator:
    """Runs one planner over one scenario log and returns its :class:`SimulationHistory`.

    :param config: challenge and failure handling.
    :param controller: ego controller for the closed-loop challenges; ``None`` builds nuPlan's
        two-stage controller lazily (unused in open loop).
    :param agent_policy_factory: builds the agent policy per run; ``None`` picks log replay or IDM by challenge.
    """

    def __init__(
        self,
        config: Optional[SimulatorConfig] = None,
        controller: Optional[EgoController] = None,
        agent_policy_factory: Optional[Callable[[], AgentPolicy]] = None,
    ) -> None:
        self._config = config or SimulatorConfig()
        self._controller = controller
        self._agent_policy_factory = agent_policy_factory

    @property
    def config(self) -> SimulatorConfig:
        """:return: the configuration."""
        return self._config

    def _make_agent_policy(self) -> AgentPolicy:
        if self._agent_policy_factory is not None:
            return self._agent_policy_factory()
        if self._config.challenge == Challenge.CLOSED_LOOP_REACTIVE:
            return IDMAgents(self._config.idm)
        if self._config.challenge == Challenge.CLOSED_LOOP_INTERACTIVE:
            from betop_planner.sim.interactive_agents import InteractiveAgents  # lazy: it rebuilds scenarios

            return InteractiveAgents()
        return LogReplayAgents()

    @property
    def controller(self) -> Optional[EgoController]:
        """:return: the ego controller (built on first use), or None in open loop where the log drives ego."""
        if self._config.challenge == Challenge.OPEN_LOOP:
            return None
        if self._controller is None:
            self._controller = default_controller()
        return self._controller

    def run(self, log: ScenarioLog, planner: AbstractPlanner) -> SimulationHistory:
        """Simulate a scenario.

        :param log: the scenario.
        :param planner: the planner (initialised here, once per run).
        :return: the history: I ego states, agents over I iterations, I-1 trajectories.
        """
        if not isinstance(log, ScenarioLog):
            raise SimulationError(f"Simulator.run needs a ScenarioLog, got {type(log).__name__}")
        if log.num_iterations < 2:
            raise SimulationError(f"scenario '{log.scenario_id}' has {log.num_iterations} iterations; at least 2 are needed")
        cfg = self._config
        wall_start = time.perf_counter()
        controller = self.controller
        if controller is not None and hasattr(controller, "reset"):
            controller.reset()
        policy = self._make_agent_policy()

        h, n_iter, dt = log.num_history, log.num_iterations, log.dt
        tracks = log.agents
        # rolling buffers over log time [0, h + n_iter): the past is the log's, the rest is simulated
        ego = np.zeros((h + n_iter, EgoIndex.SIZE))  # [H + I, 9]
        ego[: h + 1] = log.ego[: h + 1]
        agent_states = np.zeros((tracks.num_agents, h + n_iter, tracks.states.shape[2]))  # [N, H + I, 5]
        agent_valid = np.zeros((tracks.num_agents, h + n_iter), dtype=bool)  # [N, H + I]
        agent_states[:, :h] = tracks.states[:, :h]
        agent_valid[:, :h] = tracks.valid[:, :h]
        agent_states[:, h], agent_valid[:, h] = policy.initialize(log, ego[h])
        ego_view, states_view, valid_view = ego.view(), agent_states.view(), agent_valid.view()
        for view in (ego_view, states_view, valid_view):
            view.flags.writeable = False  # planners get read-only windows of the buffers

        trajectories: List[Trajectory] = []
        step_times = np.full(n_iter - 1, np.nan)
        failure: Optional[str] = None
        failure_iteration: Optional[int] = None
        planner_name = planner_display_name(planner)
        controller_s = agents_s = 0.0  # [s] time spent moving ego and agents
        try:
            self._initialize_planner(planner, log)
        except PlannerFailure as exc:
            failure, failure_iteration = f"iteration 0: {exc}", 0

        for i in range(n_iter - 1):
            k = h + i
            time_s = i * dt
            trajectory: Optional[Trajectory] = None
            if failure is None:
                scene = Scene(
                    scenario_id=log.scenario_id,
                    iteration=i,
                    time_s=time_s,
                    map=log.map,
                    route_roadblock_ids=log.route_roadblock_ids,
                    mission_goal=log.mission_goal,
                    ego_history=ego_view[i : k + 1],
                    agents=AgentTracks(tracks.ids, tracks.types, tracks.sizes, states_view[:, i : k + 1], valid_view[:, i : k + 1]),
                    traffic_lights=log.traffic_lights.at(k),
                )
                try:
                    trajectory, step_times[i] = self._plan(planner, PlannerInput(iteration=i, scene=scene), time_s)
                except PlannerFailure as exc:
                    failure, failure_iteration = f"iteration {i}: {exc}", i

            tick = time.perf_counter()
            next_ego: Optional[np.ndarray] = None
            if cfg.challenge == Challenge.OPEN_LOOP:
                next_ego = log.ego[k + 1]
            elif trajectory is not None:
                assert controller is not None  # None only in open loop (the branch above)
                try:
                    next_ego = self._track(controller, ego[k], trajectory, time_s, dt)
                except PlannerFailure as exc:
                    failure, failure_iteration, trajectory = f"iteration {i}: {exc}", i, None
            if trajectory is None:
                trajectory = emergency_brake_trajectory(ego[k], time_s, _num_steps(cfg.min_plan_horizon_s, dt), dt, cfg.emergency_deceleration)
            if next_ego is None:
                next_ego = _brake_step(ego[k], dt, cfg.emergency_deceleration)
            trajectories.append(trajectory)
            ego[k + 1] = next_ego
            tock = time.perf_counter()
            agent_states[:, k + 1], agent_valid[:, k + 1] = policy.propagate(i, ego[k])
            controller_s += tock - tick
            agents_s += time.perf_counter() - tock

        wall_s = time.perf_counter() - wall_start
        planner_time_s = float(np.nansum(step_times))
        report: Dict[str, object] = {
            "planner_report": _planner_report(planner),
            "agents_report": policy.report(),
            "failure_iteration": failure_iteration,
            "num_planner_calls": int(np.isfinite(step_times).sum()),  # calls whose trajectory was used
            "sim_wall_s": wall_s,
            "sim_overhead_s": wall_s - planner_time_s,
            "controller_s": controller_s,
            "agents_s": agents_s,
        }
        return SimulationHistory(
            log=log,
            challenge=cfg.challenge,
            ego=ego[h:].copy(),
            agents=AgentTracks(tracks.ids, tracks.types, tracks.sizes, agent_states[:, h:].copy(), agent_valid[:, h:].copy()),
            trajectories=trajectories,
            planner_name=planner_name,
            step_times_s=step_times,
            failure=failure,
            report=report,
        )

    # ------------------------------------------------------------------ steps
    @staticmethod
    def _initialize_planner(planner: AbstractPlanner, log: ScenarioLog) -> None:
        """Hand an oracle its log, then initialise; any exception becomes a :class:`PlannerFailure`."""
        try:
            if getattr(planner, "requires_scenario", False):
                hook = getattr(planner, "initialize_with_log", None)
                if hook is None:
                    raise PlannerFailure(f"planner '{planner_display_name(planner)}' sets requires_scenario but has no initialize_with_log(log)")
                hook(log)
            planner.initialize(
                PlannerInitialization(
                    map=log.map,
                    route_roadblock_ids=log.route_roadblock_ids,
                    mission_goal=log.mission_goal,
                    scenario_id=log.scenario_id,
                )
            )
        except PlannerFailure:
            raise
        except Exception as exc:  # noqa: BLE001 - any planner bug is isolated to this scenario
            raise PlannerFailure(f"planner initialization raised {type(exc).__name__}: {exc}") from exc

    def _plan(self, planner: AbstractPlanner, planner_input: PlannerInput, time_s: float) -> Tuple[Trajectory, float]:
        """Call the planner and check its answer.

        :return: (trajectory, wall time of the call [s]); :class:`PlannerFailure` when unusable.
        """
        start = time.perf_counter()
        try:
            trajectory = planner.compute_planner_trajectory(planner_input)
        except Exception as exc:  # noqa: BLE001 - any planner bug is isolated to this scenario
            raise PlannerFailure(f"planner raised {type(exc).__name__}: {exc}") from exc
        elapsed = time.perf_counter() - start
        if not isinstance(trajectory, Trajectory):
            raise PlannerFailure(f"planner returned {type(trajectory).__name__}, not a Trajectory")
        try:
            trajectory.validate(self._config.min_plan_horizon_s)
        except ValueError as exc:
            raise PlannerFailure(f"invalid trajectory: {exc}") from exc
        if not abs(trajectory.start_time_s - time_s) <= START_TIME_TOLERANCE_S:
            raise PlannerFailure(f"invalid trajectory: it starts at {trajectory.start_time_s:.3f} s, the present is {time_s:.3f} s")
        return trajectory, elapsed

    @staticmethod
    def _track(controller: EgoController, ego_state: np.ndarray, trajectory: Trajectory, time_s: float, dt: float) -> np.ndarray:
        """Advance ego by the controller; an exception or non-finite state becomes a :class:`PlannerFailure`."""
        try:
            nxt = np.asarray(controller.step(ego_state.copy(), trajectory, time_s, dt), dtype=np.float64)
        except Exception as exc:  # noqa: BLE001 - an untrackable plan fails this scenario only
            raise PlannerFailure(f"controller could not track the trajectory: {type(exc).__name__}: {exc}") from exc
        if nxt.shape != (EgoIndex.SIZE,) or not np.isfinite(nxt).all():
            raise PlannerFailure(f"controller produced an invalid ego state (shape {nxt.shape}) from the trajectory")
        return nxt


def _num_steps(horizon_s: float, dt: float) -> int:
    return max(int(np.ceil(horizon_s / dt - 1e-9)), 1)


def planner_display_name(planner: AbstractPlanner) -> str:
    """:param planner: a planner. :return: its ``name()``, or its class name when ``name()`` raises."""
    try:
        return str(planner.name())
    except Exception:  # noqa: BLE001 - a broken name() must not stop the run
        return type(planner).__name__


def _planner_report(planner: AbstractPlanner) -> dict:
    try:
        return dict(planner.generate_planner_report())
    except Exception as exc:  # noqa: BLE001 - reports are diagnostics only
        return {"error": f"generate_planner_report raised {type(exc).__name__}: {exc}"}


def simulate(
    log: ScenarioLog,
    planner: AbstractPlanner,
    challenge: Union[Challenge, str] = Challenge.CLOSED_LOOP_NONREACTIVE,
    controller: Optional[EgoController] = None,
) -> SimulationHistory:
    """One-call convenience over :class:`Simulator`.

    :param log: the scenario.
    :param planner: the planner.
    :param challenge: challenge (enum or name, e.g. ``"cls_r"``).
    :param controller: ego controller; ``None`` for nuPlan's two-stage controller.
    :return: the simulation history.
    """
    return Simulator(SimulatorConfig(challenge=Challenge.parse(challenge)), controller=controller).run(log, planner)
