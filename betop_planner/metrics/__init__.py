"""nuPlan's scoring over the core's :class:`~betop_planner.history.SimulationHistory`.

Closed loop (CLS-NR / CLS-R): :func:`closed_loop_metrics`; open loop (OLS):
:func:`open_loop_metrics`; :func:`score_history` picks by challenge; :func:`aggregate` and
:func:`write_results` summarise many runs as nuPlan's weighted-average aggregator does.
"""

from __future__ import annotations

from betop_planner.metrics.closed_loop import ClosedLoopConfig, closed_loop_metrics, weighted_score
from betop_planner.metrics.open_loop import OpenLoopConfig, open_loop_metrics
from betop_planner.metrics.report import aggregate, scenario_row, score_history, write_results
from betop_planner.metrics.samples import MetricInputError

__all__ = [
    "ClosedLoopConfig",
    "MetricInputError",
    "OpenLoopConfig",
    "aggregate",
    "closed_loop_metrics",
    "open_loop_metrics",
    "scenario_row",
    "score_history",
    "weighted_score",
    "write_results",
]
