"""Per-scenario metric rows, nuPlan's aggregation over scenarios, and atomic CSV + JSON output.

Aggregation follows ``WeightedAverageMetricAggregator`` (``_group_scenario_type_metric``,
``_group_final_score_metric`` in
``nuplan/planning/metrics/aggregator/weighted_average_metric_aggregator.py``): the final
``score`` is the mean of the scenario scores (per-type means weighted by their scenario counts),
each final sub-metric is the sum of its available values divided by the total number of
scenarios. Per scenario type we report means; nuPlan's parquet holds per-type *sums* of the
sub-metrics (only its per-type ``score`` is a mean), which is a display quirk we do not copy.
"""

from __future__ import annotations

import csv
import io
import json
from collections import defaultdict
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, SupportsFloat, Tuple, cast

import numpy as np

from betop_planner.common.io import atomic_write_text
from betop_planner.history import Challenge, SimulationHistory
from betop_planner.metrics.closed_loop import closed_loop_metrics
from betop_planner.metrics.open_loop import open_loop_metrics

ID_COLUMNS: Tuple[str, ...] = (
    "scenario",
    "scenario_type",
    "seed",
    "planner_name",
    "challenge",
    "status",
    "failure",
    "error",
)
RESULTS_CSV = "scenario_metrics.csv"
RESULTS_JSON = "metrics_summary.json"


class ReportError(ValueError):
    """Rows cannot be aggregated or written (missing columns, empty input)."""


def score_history(history: SimulationHistory) -> Dict[str, float]:
    """:param history: a run. :return: its challenge's sub-scores and ``score`` (open or closed loop)."""
    if history.challenge == Challenge.OPEN_LOOP:
        return open_loop_metrics(history)
    return closed_loop_metrics(history)


def scenario_row(history: SimulationHistory) -> Dict[str, object]:
    """:param history: a run. :return: one row: identifiers, every sub-score and ``score``."""
    row: Dict[str, object] = {
        "scenario": history.log.scenario_id,
        "scenario_type": history.log.scenario_type,
        "planner_name": history.planner_name,
        "challenge": history.challenge.value,
    }
    row.update(score_history(history))
    return row


def _metric_columns(rows: Sequence[Dict[str, object]]) -> List[str]:
    cols: List[str] = []
    for r in rows:
        for k in r:
            if k not in ID_COLUMNS and k != "score" and k not in cols:
                cols.append(k)
    return cols


def aggregate(rows: List[Dict[str, object]]) -> Dict[str, float]:
    """nuPlan's aggregate over scenarios.

    :param rows: per-scenario rows (each with ``scenario_type`` and ``score``).
    :return: ``score``, each sub-metric and ``num_scenarios`` over all rows, plus
        ``<scenario_type>/<name>`` means per scenario type.
    """
    if not rows:
        raise ReportError("cannot aggregate zero scenario rows")
    for i, r in enumerate(rows):
        for k in ("scenario_type", "score"):
            if k not in r:
                raise ReportError(f"row {i} ({r.get('scenario', '?')}) lacks '{k}'")
    cols = _metric_columns(rows) + ["score"]
    total = len(rows)
    out: Dict[str, float] = {"num_scenarios": float(total)}
    for c in cols:
        # cast: the metric columns hold numbers (score_history's values)
        vals = [float(cast(SupportsFloat, r[c])) for r in rows if r.get(c) is not None]
        out[c] = float(np.sum(vals) / total) if vals else float("nan")
    by_type: Dict[str, List[Dict[str, object]]] = defaultdict(list)
    for r in rows:
        by_type[str(r["scenario_type"])].append(r)
    for t in sorted(by_type):
        group = by_type[t]
        out[f"{t}/num_scenarios"] = float(len(group))
        for c in cols:
            vals = [float(cast(SupportsFloat, r[c])) for r in group if r.get(c) is not None]  # cast: as above
            out[f"{t}/{c}"] = float(np.mean(vals)) if vals else float("nan")
    return out


def _finite_or_none(values: Mapping[str, object]) -> Dict[str, object]:
    # strict JSON has no NaN / inf: a metric nobody reported becomes null
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in values.items()}


def plan_source_shares(counts: Sequence[Mapping[str, int]]) -> Optional[Dict[str, float]]:
    """The share of executed steps by plan source, over every step of every scenario.

    :param counts: per scenario, source -> executed steps (the rows of a planner that reports them).
    :return: source -> share (summing to 1), None when no step was counted.
    """
    totals: Dict[str, int] = defaultdict(int)
    for c in counts:
        for source, n in c.items():
            totals[str(source)] += int(n)
    steps = sum(totals.values())
    return {k: v / steps for k, v in totals.items()} if steps else None


def write_results(
    rows: List[Dict[str, object]], out_dir: Path, num_planned: Optional[int] = None, extra: Optional[Mapping[str, object]] = None
) -> Tuple[Path, Path]:
    """Write per-scenario rows (CSV) and rows + aggregate (JSON), each atomically.

    The JSON says whether the rows are the whole run: ``partial`` (true when fewer rows than
    planned, e.g. a run stopped by Ctrl-C), ``num_scenarios_finished`` and
    ``num_scenarios_planned``; the aggregate is over the finished rows only.

    :param rows: per-scenario rows.
    :param out_dir: output folder (created).
    :param num_planned: how many scenarios the run had (default: ``len(rows)``, a complete run).
    :param extra: more top-level fields of the JSON (e.g. ``plan_sources``).
    :return: (csv path, json path).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = aggregate(rows)
    cols = [c for c in ID_COLUMNS if any(c in r for r in rows)] + _metric_columns(rows) + ["score"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({c: r.get(c, "") for c in cols})
    csv_path, json_path = out_dir / RESULTS_CSV, out_dir / RESULTS_JSON
    atomic_write_text(csv_path, buf.getvalue())
    planned = len(rows) if num_planned is None else int(num_planned)
    payload = {
        "partial": len(rows) < planned,
        "num_scenarios_finished": len(rows),
        "num_scenarios_planned": planned,
        **dict(extra or {}),
        "aggregate": _finite_or_none(summary),
        "scenarios": [_finite_or_none(r) for r in rows],
    }
    atomic_write_text(json_path, json.dumps(payload, indent=2, default=float, allow_nan=False) + "\n")
    return csv_path, json_path
