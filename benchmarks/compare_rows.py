"""Are two results folders the same closed-loop run? Every scenario row compared field by field.

A restructuring that must not change behaviour is checked by running the same suite before and
after it (``betop simulate ... output_dir=A`` on the old code, ``output_dir=B`` on the new) and::

    python benchmarks/compare_rows.py A B [A2 B2 ...]

Compared exactly (no tolerance): each row's status, failure and error, its planner calls and
fallbacks, every metric value, and, for the BeTop planners, the source of every executed step
(``plan_source_steps``), which is the chosen candidate's source at each step. Timings, digests and
config hashes are not compared (they change from run to run, or with the option names). Exit status
0 when every pair agrees, 1 otherwise (each difference printed), 2 for a folder without rows.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Sequence

#: the row fields that say what the run did (the rest are timings, digests and hashes)
COMPARED = ("status", "failure", "error", "num_planner_calls", "planner_fallbacks", "metrics", "plan_sources", "plan_source_steps")


def read_rows(folder: Path) -> Dict[str, dict]:
    """:param folder: a results folder. :return: scenario id -> its row (``metrics_summary.json`` and hidden files left out)."""
    rows = {}
    for path in sorted(folder.glob("*.json")):
        if path.name == "metrics_summary.json" or path.name.startswith("."):
            continue
        row = json.loads(path.read_text(encoding="utf-8"))
        rows[str(row["scenario_id"])] = row
    return rows


def differences(before: Dict[str, dict], after: Dict[str, dict]) -> List[str]:
    """:return: one line per scenario and field that differ (a scenario missing on one side included)."""
    lines = [f"{sid}: only in the first folder" for sid in sorted(set(before) - set(after))]
    lines += [f"{sid}: only in the second folder" for sid in sorted(set(after) - set(before))]
    for sid in sorted(set(before) & set(after)):
        for key in COMPARED:
            a, b = before[sid].get(key), after[sid].get(key)
            if a != b:
                detail = {m: (a[m], b.get(m)) for m in a if a[m] != b.get(m)} if isinstance(a, dict) and isinstance(b, dict) else (a, b)
                lines.append(f"{sid}: {key} differs: {detail}")
    return lines


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="pairs of results folders: before after [before after ...]")
    args = parser.parse_args(argv)
    if len(args.folders) % 2:
        parser.error("folders come in pairs (before after)")
    status = 0
    for before, after in zip(args.folders[::2], args.folders[1::2]):
        rows_a, rows_b = read_rows(before), read_rows(after)
        if not rows_a or not rows_b:
            print(f"{before if not rows_a else after}: no scenario rows", file=sys.stderr)
            return 2
        diff = differences(rows_a, rows_b)
        steps = sum(int(r.get("num_planner_calls") or 0) for r in rows_a.values())
        verdict = "identical" if not diff else f"{len(diff)} differences"
        print(f"{before} vs {after}: {len(rows_a)} scenarios, {steps} planner steps: {verdict}")
        for line in diff:
            print(f"  {line}")
        status = status or int(bool(diff))
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
