"""Markdown benchmark table: one row per planner, CLS-NR / CLS-R / OLS, PDMScore with its
sub-scores, the interactive closed loop (CLS-I, ``cls_i``) with the share of scenarios where ego
passed its key agents first, the network's share of the executed steps (``net``: BeTop planners,
from the CLS-NR run's ``plan_sources``), and the planner step latency (p50 / p95) of the CLS-NR run.

Reads the ``metrics_summary.json`` files that ``betop simulate`` and ``betop pdm_score`` write,
laid out as ``<root>/<planner>/<challenge>/`` with challenge folders ``cls_nr``, ``cls_r``,
``ols``, ``cls_i`` (or the long names) and ``pdm_score_v1.0``:

    for p in log_replay constant_velocity constant_acceleration idm pdm_closed betop betop_pdm; do
      for c in cls_nr cls_r ols; do
        betop simulate planner=$p challenge=$c suite=inter workers=2 output_dir=runs/$p/$c; done
      betop pdm_score planner=$p suite=inter workers=2 output_dir=runs/$p/pdm_score_v1.0; done
    python benchmarks/baseline_table.py --root runs

A planner variant (e.g. BeTop with the authors' PDM scoring) is any other folder name under
``<root>``; list it in ``--planners``. Latency is the mean over scenarios of each scenario's
median (p50) and 95th percentile (p95) step time, measured in the same run as the scores.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Dict, Optional

CHALLENGES = {
    "CLS-NR": ("closed_loop_nonreactive_agents", "cls_nr"),
    "CLS-R": ("closed_loop_reactive_agents", "cls_r"),
    "OLS": ("open_loop_boxes", "ols"),
    "CLS-I": ("closed_loop_interactive_agents", "cls_i"),
}
NETWORK_SOURCES = ("network_top1", "network_other")
PDM_FOLDER = "pdm_score_v1.0"
PDM_SUB_SCORES = {"NC": "nc", "DAC": "dac", "DDC": "ddc", "TTC": "ttc", "C": "c", "EP": "ep"}
DEFAULT_PLANNERS = "log_replay,constant_velocity,constant_acceleration,idm,pdm_closed,betop,betop_pdmscoring,betop_pdm"


def _read(folder: Path) -> Optional[Dict[str, object]]:
    path = folder / "metrics_summary.json"
    if not path.exists():
        return None
    summary = json.loads(path.read_text())
    return None if summary.get("partial") else summary  # a stopped run's summary is not a result


def _summary(folder: Path) -> Optional[Dict[str, float]]:
    summary = _read(folder)
    return None if summary is None else summary["aggregate"]


def network_share(folder: Path) -> Optional[float]:
    """:param folder: a run's folder. :return: the share of executed steps the network's own plans drove, None without sources."""
    summary = _read(folder)
    shares = None if summary is None else summary.get("plan_sources")
    return None if not shares else float(sum(shares.get(k, 0.0) for k in NETWORK_SOURCES))


def ego_first_share(folder: Path) -> Optional[float]:
    """:param folder: an interactive run's folder.
    :return: the share of scenarios with a key conflict where ego passed its key agents first."""
    summary = _read(folder)
    value = None if summary is None else summary.get("ego_passed_first")
    return None if value is None else float(value)


def _fmt(value: Optional[float], digits: int = 3) -> str:
    return "–" if value is None or value != value else f"{value:.{digits}f}"


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--planners", default=DEFAULT_PLANNERS)
    args = parser.parse_args()
    header = (
        ["planner"]
        + list(CHALLENGES)
        + ["ego first (CLS-I)", "net"]
        + ["PDMS"]
        + [f"PDMS {k}" for k in PDM_SUB_SCORES]
        + ["step p50 ms", "step p95 ms", "scenarios"]
    )
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for planner in args.planners.split(","):
        summaries = {
            name: next((s for f in folders if (s := _summary(args.root / planner / f)) is not None), None) for name, folders in CHALLENGES.items()
        }
        pdm = _summary(args.root / planner / PDM_FOLDER)
        if pdm is None and all(s is None for s in summaries.values()):
            continue
        row = [planner] + [_fmt(s["score"]) if s else "–" for s in summaries.values()]
        folder_of = {
            name: next((args.root / planner / f for f in folders if (args.root / planner / f).exists()), None) for name, folders in CHALLENGES.items()
        }
        row.append(_fmt(ego_first_share(folder_of["CLS-I"])) if folder_of["CLS-I"] else "–")
        row.append(_fmt(network_share(folder_of["CLS-NR"])) if folder_of["CLS-NR"] else "–")
        row.append(_fmt(pdm["score"]) if pdm else "–")
        row += [_fmt(pdm.get(key)) if pdm else "–" for key in PDM_SUB_SCORES.values()]
        nr = summaries["CLS-NR"]
        row += [_fmt(nr.get("latency_p50_ms"), 1) if nr else "–", _fmt(nr.get("latency_p95_ms"), 1) if nr else "–"]
        count = nr or pdm
        row.append(str(int(count["num_scenarios"])) if count else "–")
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
