"""The BeTop paper's component ablation (its table of "different components") on the synthetic suites.

Every row trains BeTopNet with the same data, seed, recipe and number of steps, differing only in
the overrides below, then drives the test suite (CLS-NR, CLS-R, OLS) and scores Synthetic-Inter
(PDMScore v1.0 at each scenario's start) with the BeTop planner at its defaults:

    python benchmarks/ablation_components.py train --cache cache/train --val-cache cache/val --out ablation
    python benchmarks/ablation_components.py simulate --out ablation --workers 2
    python benchmarks/ablation_components.py table --out ablation

(docs/ablation.md: the caches, the budget, the measured table.)

Each step resumes: a finished row's training is skipped (its ``best_closed_loop.pt`` exists), a
training run continues from its ``last.ckpt`` (``resume=auto``), and ``betop simulate`` skips
the scenarios it already wrote. ``--rows`` picks rows by name. The exit status is 1 when any
command failed (each failure is printed with its command).

How the paper's rows map onto this implementation (the paper names the components, not the
switches; these are the closest ones this model has):

- ``full``: the 0.5.0 defaults (K = 4 topology-guided attention, per-mode relations, contingency
  loss with branched plans).
- ``no_branched_plan``: one branch per trunk (``num_branches=1``): every trunk continues as one
  plan, and the joint cost sees one recombined joint mode.
- ``no_cost_learning``: no contingency loss (``contingency_weight=0``); the planner still scores
  plans with the (untrained) cost.
- ``betop_only``: BeTop labels supervise the topology head, but the attention is dense
  (K = 32 >= every other agent slot, so the topology guides nothing) and there is no contingency
  loss: "BeTop supervision only".
- ``no_local_attention``: dense attention (K = 32), everything else as ``full``.
- ``encoders_only``: no topology reasoning at all: dense attention, no topology loss
  (``topology_weight=0``) and no contingency loss, i.e. the encoder-decoder imitation model.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple


@dataclass(frozen=True)
class Row:
    """:param name: folder and row name. :param title: the paper's row. :param overrides: training overrides.
    :param paper: the paper's (OLS, CLS-NR, CLS) on nuPlan (its component table does not name the split)."""

    name: str
    title: str
    overrides: Tuple[str, ...]
    paper: Tuple[float, float, float]


DENSE = "+model.topo_top_k=32"  # 33 agent slots, ego's own excluded: K = 32 attends every other agent
ROWS = (
    Row("full", "BeTopNet (full)", (), (0.876, 0.902, 0.857)),
    Row("no_branched_plan", "No branched plan", ("+model.num_branches=1",), (0.879, 0.894, 0.830)),
    Row("no_cost_learning", "No cost learning", ("+loss.contingency_weight=0",), (0.882, 0.888, 0.807)),
    Row("betop_only", "BeTop (supervision) only", (DENSE, "+loss.contingency_weight=0"), (0.877, 0.876, 0.804)),
    Row("no_local_attention", "No local attention", (DENSE,), (0.871, 0.852, 0.804)),
    Row("encoders_only", "Encoders only", (DENSE, "+loss.contingency_weight=0", "+loss.topology_weight=0"), (0.867, 0.827, 0.784)),
)
# the small CPU variant of the shipped models, the same for every row
RECIPE = (
    "+model.d_model=64",
    "+model.num_heads=4",
    "+model.ffn_dim=256",
    "+model.num_encoder_layers=2",
    "+model.num_decoder_layers=2",
    "+model.velocity_prior=true",
    "+loss.ade_weight=1.0",
    "augmentation.enabled=true",
    "optimizer.lr=3e-4",
    "scheduler.warmup_steps=300",
    "trainer.num_threads=1",
    "resume=auto",
)
CHALLENGES = ("cls_nr", "cls_r", "ols")
PDMS_CELL = "pdms"  # Synthetic-Inter PDMScore
CELLS = (*CHALLENGES, PDMS_CELL)
PDM_FOLDER = "pdm_score_v1.0"
CHECKPOINT = "best_closed_loop.pt"


def _rows(names: Optional[str]) -> List[Row]:
    if not names:
        return list(ROWS)
    known = {r.name: r for r in ROWS}
    unknown = [n for n in names.split(",") if n not in known]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; choose from {sorted(known)}")
    return [known[n] for n in names.split(",")]


def _run(command: Sequence[str], failures: List[str]) -> None:
    print("+ " + " ".join(command), flush=True)
    if subprocess.call(list(command)) != 0:
        failures.append(" ".join(command))


def train(args: argparse.Namespace, failures: List[str]) -> None:
    """Train every row (closed-loop validation picks each row's checkpoint, as for the default model)."""
    epochs = 2
    for row in _rows(args.rows):
        out = args.out / row.name
        if (out / CHECKPOINT).exists() and (out / "best.pt").exists():
            print(f"{row.name}: trained", flush=True)
            continue
        _run(
            [
                sys.executable,
                "-m",
                "betop_planner.app.cli",
                "train",
                f"data.cache_dir={args.cache}",
                f"data.val_cache_dir={args.val_cache}",
                f"output_dir={out}",
                *RECIPE,
                f"seed={args.seed}",
                *row.overrides,
                f"trainer.max_epochs={epochs}",
                f"trainer.limit_train_batches={args.steps // epochs}",
                f"closed_loop_val.scenarios={args.closed_loop_val}",
                f"closed_loop_val.every_n_train_steps={args.steps // epochs}",
            ],
            failures,
        )


def simulate(args: argparse.Namespace, failures: List[str]) -> None:
    """Drive the test suite in the chosen challenges and score Synthetic-Inter with every row's model.

    Cells run in the order ``--cells`` names them, row by row, so a short session can take the
    main column (CLS-NR) for every row first: ``--cells cls_nr,pdms`` then ``--cells ols,cls_r``.
    """
    cells = _cells(args.cells)
    for row in _rows(args.rows):
        checkpoint = args.out / row.name / CHECKPOINT
        if not checkpoint.exists():
            failures.append(f"{row.name}: no {checkpoint} (run the train step first)")
            continue
        common = [f"planner.params.checkpoint={checkpoint}", "planner.params.num_threads=1", f"workers={args.workers}"]
        for cell in cells:
            if _score(args.out / row.name / (PDM_FOLDER if cell == PDMS_CELL else cell)) is not None:
                print(f"{row.name}/{cell}: done", flush=True)  # a finished cell (its summary is written last)
                continue
            if cell == PDMS_CELL:
                _run(
                    [
                        sys.executable,
                        "-m",
                        "betop_planner.app.cli",
                        "pdm_score",
                        "planner=betop",
                        "suite=inter",
                        f"output_dir={args.out / row.name / PDM_FOLDER}",
                        *common,
                    ],
                    failures,
                )
            else:
                _run(
                    [
                        sys.executable,
                        "-m",
                        "betop_planner.app.cli",
                        "simulate",
                        "planner=betop",
                        f"challenge={cell}",
                        f"suite={args.suite}",
                        f"output_dir={args.out / row.name / cell}",
                        *common,
                    ],
                    failures,
                )


def _cells(names: str) -> List[str]:
    cells = [c for c in names.split(",") if c]
    unknown = [c for c in cells if c not in CELLS]
    if unknown or not cells:
        raise SystemExit(f"unknown cells {unknown or names!r}; choose from {list(CELLS)}")
    return cells


def _score(folder: Path) -> Optional[float]:
    path = folder / "metrics_summary.json"
    if not path.exists():
        return None
    summary = json.loads(path.read_text())
    # a run stopped by Ctrl-C writes a summary of what finished, marked partial: not a finished cell
    return None if summary.get("partial") else float(summary["aggregate"]["score"])


def _card_value(card: Path, key: str) -> Optional[str]:
    """:return: the value of ``key`` in a model card's tables, or None."""
    if not card.exists():
        return None
    match = re.search(rf"^\| {re.escape(key)} \| ([^|]+) \|$", card.read_text(), re.MULTILINE)
    return match.group(1).strip() if match else None


def table(args: argparse.Namespace) -> str:
    """:return: the markdown table, ours beside the paper's, with each row's chosen checkpoint."""
    lines = [
        "| ID | components | CLS-NR | CLS-R | OLS | Inter PDMS | paper OLS | paper CLS-NR | paper CLS | chosen step | val CLS-NR (all:200) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, row in enumerate(ROWS):
        ours: Dict[str, Optional[float]] = {c: _score(args.out / row.name / c) for c in (*CHALLENGES, PDM_FOLDER)}
        cells = ["–" if v is None else f"{v:.3f}" for v in (ours["cls_nr"], ours["cls_r"], ours["ols"], ours[PDM_FOLDER])]
        card = (args.out / row.name / CHECKPOINT).with_suffix(".md")
        step, val = _card_value(card, "global_step"), _card_value(card, "val/closed_loop_score")
        chosen = ["–" if step is None else step, "–" if val is None else f"{float(val):.3f}"]
        lines.append(
            f"| {i} | {row.title} | " + " | ".join(cells) + " | " + " | ".join(f"{p:.3f}" for p in row.paper) + " | " + " | ".join(chosen) + " |"
        )
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """:return: the exit status (1 when a command failed)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("step", choices=("train", "simulate", "table"))
    parser.add_argument("--out", type=Path, required=True, help="one folder per row")
    parser.add_argument("--cache", type=Path, help="training cache (train)")
    parser.add_argument("--val-cache", type=Path, help="validation cache (train)")
    parser.add_argument("--steps", type=int, default=1600, help="optimizer steps of batch 32 per row (train)")
    parser.add_argument(
        "--seed", type=int, default=0, help="training seed of every row (train; another seed in another --out measures the seed-to-seed spread)"
    )
    parser.add_argument("--closed-loop-val", default="all:200", help="val scenarios choosing each row's checkpoint")
    parser.add_argument("--suite", default="test", help="suite driven in the three challenges (simulate)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cells", default=",".join(CELLS), help=f"cells to run, in order (simulate; default {','.join(CELLS)})")
    parser.add_argument("--rows", default=None, help="comma-separated row names (default all)")
    args = parser.parse_args(argv)
    failures: List[str] = []
    if args.step == "train":
        if args.cache is None or args.val_cache is None:
            parser.error("train needs --cache and --val-cache")
        if args.steps < 2 or args.steps % 2:
            parser.error(f"--steps must be an even number >= 2, got {args.steps}")
        train(args, failures)
    elif args.step == "simulate":
        simulate(args, failures)
    else:
        print(table(args))
    for failure in failures:
        print(f"FAILED: {failure}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
