"""Markdown table of simulation results: one row per planner, CLS-NR / CLS-R / OLS and latency.

Reads the ``metrics_summary.json`` files that ``betop simulate`` writes, laid out as
``<root>/<planner>/<challenge>/metrics_summary.json``:

    for p in log_replay constant_velocity idm pdm_closed; do for c in cls_nr cls_r ols; do
      betop simulate planner=$p challenge=$c suite=test workers=2 output_dir=runs/$p/$c; done; done
    python benchmarks/baseline_table.py --root runs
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
}
SUB_METRICS = {  # of CLS-NR, shown beside the scores
    "NC": "no_ego_at_fault_collisions",
    "DAC": "drivable_area_compliance",
    "EP": "ego_progress_along_expert_route",
    "TTC": "time_to_collision_within_bound",
    "C": "ego_is_comfortable",
}


def _summary(folder: Path) -> Optional[Dict[str, float]]:
    path = folder / "metrics_summary.json"
    return json.loads(path.read_text())["aggregate"] if path.exists() else None


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--planners", default="log_replay,constant_velocity,constant_acceleration,idm,pdm_closed,betop,betop_pdm")
    args = parser.parse_args()
    header = ["planner"] + list(CHALLENGES) + [f"NR {k}" for k in SUB_METRICS] + ["step p50 ms (NR)", "scenarios"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for planner in args.planners.split(","):
        row = [planner]
        summaries = {}
        for name, folders in CHALLENGES.items():
            found = next((s for f in folders if (s := _summary(args.root / planner / f)) is not None), None)
            summaries[name] = found
            row.append(f"{found['score']:.3f}" if found else "–")
        nr = summaries["CLS-NR"]
        if all(s is None for s in summaries.values()):
            continue
        row += [f"{nr[m]:.3f}" if nr and m in nr else "–" for m in SUB_METRICS.values()]
        row.append(f"{nr['latency_p50_ms']:.1f}" if nr and nr.get("latency_p50_ms") == nr.get("latency_p50_ms") else "–")
        row.append(str(int(nr["num_scenarios"])) if nr else "–")
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
