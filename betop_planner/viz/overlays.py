"""What a planner saw and decided, kept per iteration for renders.

:class:`OverlayRecorder` wraps any planner; after each step it asks the planner for its last
decision (``last_step``, as :class:`~betop_planner.planners.betop.step_record.BeTopStep` carries it: every
branched plan with its score, the agents' predictions, ego's topology) and keeps it as
:class:`~betop_planner.viz.render.RenderOverlays` by iteration. Planners without ``last_step``
record nothing and render as before.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

import numpy as np

from betop_planner.planners.interface import AbstractPlanner, PlannerInitialization, PlannerInput
from betop_planner.trajectory import Trajectory
from betop_planner.viz.render import RenderOverlays

#: plans drawn per frame (highest scores first); 36 branches are legible, more are not needed
MAX_PLANS_DRAWN = 36


def overlays_from_step(step: Any, num_scene_agents: int, title: Optional[str] = None) -> Optional[RenderOverlays]:
    """Turn a BeTop step record into render overlays (world frame).

    :param step: an object with BeTopStep's fields (``plans_xy``, ``scores``, ``predictions``,
        ``prediction_probs``, ``prediction_agent_index``, ``topology_scores``, ``fallback``).
    :param num_scene_agents: agents of the scene drawn (topology scores are scattered onto them).
    :param title: frame title (the fallback reason is appended when the step braked).
    :return: the overlays, or None when the step carries no plans (a non-finite network output).
    """
    plans = np.asarray(step.plans_xy, dtype=np.float64)  # [K, T, 2]
    if plans.ndim != 3 or plans.shape[0] == 0:
        return None
    scores = np.asarray(step.scores, dtype=np.float64)  # [K]
    if not np.isfinite(scores).any():  # a braking step: show the plans it rejected, uniformly
        scores = np.zeros(len(plans))
    order = np.argsort(-np.where(np.isfinite(scores), scores, -np.inf), kind="stable")[:MAX_PLANS_DRAWN]
    index = np.asarray(step.prediction_agent_index, dtype=np.int64)  # [N]
    topology = np.zeros(num_scene_agents)
    inside = (index >= 0) & (index < num_scene_agents)
    topology[index[inside]] = np.asarray(step.topology_scores, dtype=np.float64)[inside]
    drawn = scores[order]
    floor = drawn[np.isfinite(drawn)].min() if np.isfinite(drawn).any() else 0.0
    drawn = np.where(np.isfinite(drawn), drawn, floor)  # plans "pdm" mode did not score: lowest colour
    if step.fallback:
        title = f"{title or ''}  fallback: {step.fallback}".strip()
    return RenderOverlays(
        predictions=np.asarray(step.predictions, dtype=np.float64),
        prediction_probs=np.asarray(step.prediction_probs, dtype=np.float64),
        prediction_agent_index=index,
        ego_plans=plans[order],
        ego_plan_scores=drawn,
        topology_scores=topology,
        title=title,
    )


class OverlayRecorder(AbstractPlanner):
    """A planner that delegates to another and records its per-step decisions for renders.

    :param planner: the planner to run.
    :param num_scene_agents: agents in the scenes it plans on (for the topology overlay).
    """

    def __init__(self, planner: AbstractPlanner, num_scene_agents: int) -> None:
        self.planner = planner
        self.num_scene_agents = int(num_scene_agents)
        self.overlays: Dict[int, RenderOverlays] = {}

    def name(self) -> str:
        """:return: the wrapped planner's name."""
        return self.planner.name()

    def initialize(self, initialization: PlannerInitialization) -> None:
        """:param initialization: passed on; recorded overlays are cleared."""
        self.overlays.clear()
        self.planner.initialize(initialization)

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: passed on. :return: the wrapped planner's trajectory (its decision recorded)."""
        trajectory = self.planner.compute_planner_trajectory(current_input)
        step = getattr(self.planner, "last_step", None)
        if step is not None:
            overlay = overlays_from_step(step, self.num_scene_agents)
            if overlay is not None:
                self.overlays[int(current_input.iteration)] = overlay
        return trajectory

    def generate_planner_report(self) -> Dict[str, object]:
        """:return: the wrapped planner's report."""
        return self.planner.generate_planner_report()
