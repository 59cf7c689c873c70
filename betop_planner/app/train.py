"""Training entry point: ``python -m betop_planner.app.train [hydra overrides]`` (or ``betop train``)
composes ``config/training/default.yaml``, builds the cache when ``data.build`` names scenarios,
then fits."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional, Sequence

from betop_planner.app.compose import compose
from betop_planner.app.wiring import build_cache_from_config, cache_build_requested
from betop_planner.training.trainer import _plain, fit, is_rank_zero


def main(argv: Optional[Sequence[str]] = None, command: Optional[str] = None) -> Path:
    """``python -m betop_planner.app.train [hydra overrides]``: build the cache if asked, then fit.

    :param argv: overrides (default ``sys.argv[1:]``).
    :param command: the command line recorded in the model card when the config has none
        (default: this module's command with the overrides).
    :return: the best checkpoint.
    """
    overrides = list(sys.argv[1:] if argv is None else argv)
    cfg = _plain(compose("training/default", overrides))
    if not cfg.get("command"):
        cfg["command"] = command or "python -m betop_planner.app.train " + " ".join(overrides)
    build = cfg["data"]["build"]
    if cache_build_requested(build):  # resumable: a finished cache is only re-checked
        build_cache_from_config(cfg)
    best = fit(cfg)
    if is_rank_zero():  # a ddp run's other ranks return too; one line is the run's answer
        print(f"best checkpoint: {best}")
    return best


if __name__ == "__main__":
    from betop_planner.common.interrupts import RunInterrupted

    try:
        main()
    except RunInterrupted as stop:  # a signal in the cache build or in training: one line and its status (130 / 143)
        print(f"python -m betop_planner.app.train: stopped by {stop}; rerun the same command to resume", file=sys.stderr)
        sys.exit(stop.exit_status)
