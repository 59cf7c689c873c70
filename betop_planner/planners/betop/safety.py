"""The BeTop planner's safety net: the checks that replace a step's plan with a straight brake.

- A non-finite network output (plans, scores, or a valid agent's predictions) brakes.
- Every trunk passing within ``imminent_distance`` of a predicted agent within ``imminent_steps``
  (all plans collide at once; the footprint clearance, 0.2 m since 0.7.0, 0.5 m before) brakes.

Each brake is counted by reason and its first :data:`MAX_RECORDED_FALLBACKS` are recorded with the
iteration; an exception inside a step is the guard's (``planners/fallback.py``), not this net's.
"""

from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np
from torch import Tensor

from betop_planner.common.state import DT, NUM_FUTURE_STEPS, EgoIndex
from betop_planner.model.costs import trunk_marginal_clearance
from betop_planner.planners.baselines import braking_speeds, straight_line_trajectory
from betop_planner.scene import Scene
from betop_planner.trajectory import Trajectory

REASON_NON_FINITE = "non_finite_output"
REASON_IMMINENT = "imminent_collision"
REASON_EXCEPTION = "exception"
MAX_RECORDED_FALLBACKS = 20


def nearest_agent_distance(
    trunk_xy: Tensor,
    agent_xy: Tensor,
    agent_valid: Tensor,
    num_steps: int,
    agent_size: Optional[Tensor] = None,
    trunk_clearance: Optional[Tensor] = None,
) -> Tensor:
    """Distance of each trunk to the nearest predicted agent mode over its first steps.

    :param trunk_xy: [B, M, >= num_steps, 2] ego trunks ([..., 3] with heading, with ``agent_size``).
    :param agent_xy: [B, A, Mp, >= num_steps, 2] marginal predictions (slot 0 = ego, ignored;
        [..., 3] with ``agent_size``).
    :param agent_valid: [B, A] bool.
    :param num_steps: steps checked (from the first future step).
    :param agent_size: [B, A, 2] (length, width): footprint clearance (0 = the boxes overlap);
        None: rear axle to box centre.
    :param trunk_clearance: [B, M, >= num_steps] per-step nearest distances when already computed.
    :return: [B, M] minimum distance [m] (FAR_DISTANCE with no other agent).
    """
    if trunk_clearance is None:
        trunk_clearance = trunk_marginal_clearance(trunk_xy[:, :, :num_steps], agent_xy, agent_valid, agent_size)
    return trunk_clearance[:, :, :num_steps].amin(dim=-1)


def imminent_collision(
    trunk_xy: Tensor,
    agent_xy: Tensor,
    agent_valid: Tensor,
    num_steps: int,
    threshold: float,
    agent_size: Optional[Tensor] = None,
    trunk_clearance: Optional[Tensor] = None,
) -> Tensor:
    """Every trunk passes within ``threshold`` of some predicted agent mode within its first steps.

    :param trunk_xy: [B, M, t_b, 2] ([..., 3] with ``agent_size``).
    :param agent_xy: [B, A, Mp, T, 2] ([..., 3] with ``agent_size``).
    :param agent_valid: [B, A] bool.
    :param num_steps: steps checked.
    :param threshold: [m] distance (footprint clearance with ``agent_size``) counted as a collision.
    :param agent_size: [B, A, 2] or None (see :func:`nearest_agent_distance`).
    :param trunk_clearance: [B, M, >= num_steps] per-step nearest distances when already computed.
    :return: [B] bool.
    """
    nearest = nearest_agent_distance(trunk_xy, agent_xy, agent_valid, num_steps, agent_size, trunk_clearance)
    return (nearest < threshold).all(dim=-1)


def braking_trajectory(scene: Scene, decel: float) -> Trajectory:
    """:param scene: the present scene. :param decel: [m/s^2]. :return: a straight brake from ego's state."""
    ego = scene.ego_state
    speed = float(ego[EgoIndex.VX]) if np.isfinite(ego[EgoIndex.VX]) else 0.0
    return straight_line_trajectory(ego, braking_speeds(speed, decel, NUM_FUTURE_STEPS, DT), scene.time_s, DT)


class SafetyRecord:
    """The safety net's brakes over one scenario: counts by reason and the first few with their iteration."""

    def __init__(self) -> None:
        self.reasons: Dict[str, int] = {}
        self.records: List[Dict[str, object]] = []
        self.reset()

    def reset(self) -> None:
        """Forget the previous scenario."""
        self.reasons = {REASON_NON_FINITE: 0, REASON_IMMINENT: 0}
        self.records = []

    def add(self, iteration: int, reason: str, detail: str) -> None:
        """:param iteration: the step. :param reason: a ``REASON_*``. :param detail: what the check saw."""
        self.reasons[reason] += 1
        if len(self.records) < MAX_RECORDED_FALLBACKS:
            self.records.append({"iteration": int(iteration), "reason": f"{reason}: {detail}"})

    def report(self, guard: Dict[str, object]) -> Dict[str, object]:
        """The fallback part of the planner's report: the net's brakes with the guard's.

        :param guard: the guard's report (``num_fallbacks``: its exceptions, ``fallbacks``: their records).
        :return: ``num_fallbacks``, ``fallback_reasons``, ``num_<reason>_fallbacks`` and ``fallbacks``.
        """
        reasons = dict(self.reasons)
        reasons[REASON_EXCEPTION] = int(guard["num_fallbacks"])  # type: ignore[call-overload]  # an int in every guard report
        records = sorted(list(guard["fallbacks"]) + self.records, key=lambda r: int(r["iteration"]))  # type: ignore[call-overload]
        return {
            "num_fallbacks": int(sum(reasons.values())),
            "fallback_reasons": reasons,
            # the same counts as flat numbers, so summaries that keep only numbers (the nuPlan
            # runner report) can tell the safety net's brakes from failures
            **{f"num_{reason}_fallbacks": int(n) for reason, n in reasons.items()},
            "fallbacks": records[:MAX_RECORDED_FALLBACKS],
        }


def imminent_detail(distance: float, steps: int) -> str:
    """:return: what the imminent-collision check saw, in words."""
    return f"every trunk passes within {distance} m of a predicted agent within {steps} steps"
