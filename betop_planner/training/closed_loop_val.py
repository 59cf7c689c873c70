"""Choose checkpoints by closed-loop driving, not only by open-loop error.

Open-loop minADE ranks checkpoints poorly as planners (a lower minADE checkpoint has driven worse
in this project's runs more than once). :class:`ClosedLoopValidation` runs the BeTop planner with
the weights being trained through the built-in simulator on a small fixed list of val-suite
scenarios every ``every_n_train_steps`` steps (and at the end of training), logs the mean score
as ``val/closed_loop_score`` (CLS-NR by default), and exports the best weights so far as their own
checkpoint (``best_closed_loop.pt`` beside ``best.pt``, with its model card).

A few scenarios rank checkpoints noisily (in 0.6.2's runs the hook's best on 11 scenarios was the
worst of four on 99 others), so with ``keep_all`` every evaluated checkpoint is also kept
(``closed_loop/step_<N>.pt``) for a choice on a larger held-out val set afterwards.
"""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, cast

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from betop_planner.features.spec import FEATURE_SPEC_VERSION
from betop_planner.model.checkpoint import save_checkpoint, write_model_card
from betop_planner.training.grad_shares import card_fields

logger = logging.getLogger(__name__)

CLOSED_LOOP_METRIC = "val/closed_loop_score"


@dataclass(frozen=True)
class ClosedLoopValConfig:
    """:param scenarios: (type, seed) pairs simulated each time (keep them few: each costs ~149 planner steps).
    :param every_n_train_steps: steps between evaluations (also once at the end of training).
    :param challenge: challenge name (``cls_nr``, ``cls_r``).
    :param checkpoint_name: file the best weights by this score are exported to.
    :param keep_all: also export every evaluated checkpoint to ``closed_loop/step_<N>.pt``.
    :param planner: the BeTop preset that drives (``betop``, or ``betop_network``: the network's
        own plans only, the choice that measures the network rather than the scorer's extras).
    """

    scenarios: Tuple[Tuple[str, int], ...]
    every_n_train_steps: int = 400
    challenge: str = "cls_nr"
    checkpoint_name: str = "best_closed_loop.pt"
    keep_all: bool = False
    planner: str = "betop"

    def __post_init__(self) -> None:
        if not self.scenarios:
            raise ValueError("closed_loop_val.scenarios must name at least one scenario")
        if int(self.every_n_train_steps) != self.every_n_train_steps or self.every_n_train_steps < 1:
            raise ValueError(f"closed_loop_val.every_n_train_steps must be a positive integer, got {self.every_n_train_steps!r}")
        if not isinstance(self.keep_all, bool):
            raise ValueError(f"closed_loop_val.keep_all must be true or false, got {self.keep_all!r}")
        from betop_planner.planners.betop.config import PRESETS

        if self.planner not in PRESETS:
            raise ValueError(f"closed_loop_val.planner must be one of {sorted(PRESETS)}, got {self.planner!r}")


def closed_loop_score(
    model: torch.nn.Module, scenarios: Sequence[Tuple[str, int]], challenge: str = "cls_nr", planner: str = "betop"
) -> Dict[str, float]:
    """Mean closed-loop score of the BeTop planner driven by ``model`` on ``scenarios``.

    :param model: a BeTopNet (a copy is put in eval mode; the caller's model is not touched).
    :param scenarios: (type, seed) pairs.
    :param challenge: challenge name.
    :param planner: the BeTop preset (``betop_planner.planners.betop.config.PRESETS``).
    :return: ``score`` (mean), ``num_scenarios``, ``num_failed`` and ``seconds``.
    """
    # lazy: training does not need the simulator unless this hook is on
    from betop_planner.metrics import score_history
    from betop_planner.planners.betop.config import preset_config
    from betop_planner.planners.betop.planner import BeTopPlanner
    from betop_planner.scenarios.generator import generate
    from betop_planner.sim.engine import simulate

    start = time.perf_counter()
    driver = BeTopPlanner(preset_config(planner), model=copy.deepcopy(model).cpu().eval(), name=planner)
    scores: List[float] = []
    failed = 0
    for scenario_type, seed in scenarios:
        history = simulate(generate(scenario_type, int(seed)), driver, challenge)
        if history.failure:
            failed += 1
        scores.append(float(score_history(history)["score"]))
    return {
        "score": float(np.mean(scores)),
        "num_scenarios": float(len(scores)),
        "num_failed": float(failed),
        "seconds": time.perf_counter() - start,
    }


class ClosedLoopValidation(Callback):
    """Every N training steps, drive the val scenarios with the current weights; keep the best.

    :param config: scenarios, cadence, challenge.
    :param output_dir: where the best checkpoint is written.
    :param model_config: stored in the checkpoint.
    :param data_summary: stored in the checkpoint.
    :param command: training command for the model card.
    :param lineage: warm-start facts for the model card (``init_from``, ``lineage``).
    """

    def __init__(
        self,
        config: ClosedLoopValConfig,
        output_dir: Path,
        model_config: Mapping[str, object],
        data_summary: Mapping[str, object],
        command: str = "",
        lineage: Optional[Mapping[str, object]] = None,
    ) -> None:
        self.config = config
        self.lineage = dict(lineage or {})
        self.path = Path(output_dir) / config.checkpoint_name
        self.model_config = dict(model_config)
        self.data_summary = dict(data_summary)
        self.command = command
        self.best: Optional[float] = None
        self.history: List[Dict[str, float]] = []
        self._rank_zero = True  # this process writes the checkpoints (rank 0 of a ddp run; set per evaluation)
        self._last_step = -1
        self._best_step = -1
        self._best_training: Dict[str, object] = {}

    def state_dict(self) -> Dict[str, object]:
        """:return: what a resumed run must remember."""
        return {
            "best": self.best,
            "history": list(self.history),
            "last_step": self._last_step,
            "best_step": self._best_step,
            "best_training": dict(self._best_training),
        }

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        """:param state_dict: restored on resume."""
        self.best = state_dict.get("best")
        self.history = list(state_dict.get("history", []))
        self._last_step = int(state_dict.get("last_step", -1))
        self._best_step = int(state_dict.get("best_step", -1))
        self._best_training = dict(state_dict.get("best_training", {}))

    def _evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule, log: bool = True) -> None:
        step = int(trainer.global_step)
        if step == self._last_step:
            return
        self._last_step = step
        # With several ranks, rank 0 drives the scenarios and the others wait for its result in the
        # broadcast: every rank then logs (and selects by) the same score; only rank 0 writes files.
        result: Optional[Dict[str, float]] = None
        self._rank_zero = bool(getattr(trainer, "is_global_zero", True))
        if self._rank_zero:
            # cast: the training module's network (Module.__getattr__ types any attribute Tensor | Module)
            result = closed_loop_score(cast(torch.nn.Module, pl_module.model), self.config.scenarios, self.config.challenge, self.config.planner)
        if int(getattr(trainer, "world_size", 1)) > 1:
            result = trainer.strategy.broadcast(result, src=0)
        assert result is not None
        result["step"] = float(step)
        self.history.append(result)
        logger.info(
            "closed-loop validation at step %d: %s %.4f over %d scenarios (%.0f s)",
            step,
            self.config.challenge,
            result["score"],
            int(result["num_scenarios"]),
            result["seconds"],
        )
        if log:  # Lightning refuses self.log() once training has ended
            pl_module.log(CLOSED_LOOP_METRIC, result["score"], on_step=True, on_epoch=False, batch_size=1)
        if self.config.keep_all:
            self._export_kept(pl_module, step, result["score"])
        if self.best is None or result["score"] > self.best:
            self.best = result["score"]
            self._best_step = step
            self._best_training = self._training(pl_module, step, self._selected_by())
            self._export(pl_module, self.path, step, self.best, self._best_training)

    def step_path(self, step: int) -> Path:
        """:param step: a global step the closed loop was evaluated at.
        :return: where ``keep_all`` exports that step's weights."""
        return self.path.parent / "closed_loop" / f"step_{int(step)}.pt"

    def _selected_by(self) -> str:
        return f"{CLOSED_LOOP_METRIC} ({self.config.planner}, {self.config.challenge}, max) over {len(self.config.scenarios)} val scenarios"

    def _export_kept(self, pl_module: L.LightningModule, step: int, score: float) -> None:
        training = self._training(pl_module, step, f"every closed-loop evaluation (keep_all); {self._selected_by()}")
        self._export(pl_module, self.step_path(step), step, score, training)

    def _training(self, pl_module: L.LightningModule, step: int, selected_by: str) -> Dict[str, object]:
        training: Dict[str, object] = {
            "command": self.command,
            "global_step": step,
            "selected_by": selected_by,
            "closed_loop_scenarios": ",".join(f"{t}:{s}" for t, s in self.config.scenarios),
            "finished_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
            **self.lineage,
        }
        # the gradient shares measured so far (step 0 and the latest epoch end), as best.pt's card has them
        training.update(card_fields(getattr(pl_module, "grad_shares", None) or {}))
        return training

    def _export(self, pl_module: L.LightningModule, path: Path, step: int, score: float, training: Mapping[str, object]) -> None:
        if not self._rank_zero:
            return  # one writer: rank 0
        # Open-loop validation metrics go in only when they were measured on these very weights:
        # the last validation may be an epoch old when the closed loop runs mid-epoch.
        same = int(getattr(pl_module, "last_val_step", -1)) == step
        metrics = {**(getattr(pl_module, "last_val_metrics", {}) if same else {}), CLOSED_LOOP_METRIC: float(score)}
        path.parent.mkdir(parents=True, exist_ok=True)
        model = cast(torch.nn.Module, pl_module.model)  # cast: its network (Module.__getattr__ types attributes Tensor | Module)
        save_checkpoint(path, model, self.model_config, self.data_summary, metrics, dict(training), FEATURE_SPEC_VERSION)
        write_model_card(path)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """A validation at an evaluated step (an epoch's end) adds its open-loop metrics to that step's checkpoints."""
        step = int(trainer.global_step)
        self._rank_zero = bool(getattr(trainer, "is_global_zero", True))
        if getattr(trainer, "sanity_checking", False) or int(getattr(pl_module, "last_val_step", -1)) != step:
            return
        if self._best_step == step and self.path.exists():
            assert self.best is not None  # set with _best_step
            self._export(pl_module, self.path, step, float(self.best), self._best_training)
        if self.config.keep_all and self._last_step == step and self.step_path(step).exists():
            self._export_kept(pl_module, step, float(self.history[-1]["score"]))

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: object) -> None:
        """Evaluate every N optimizer steps."""
        step = int(trainer.global_step)
        if step > 0 and step % int(self.config.every_n_train_steps) == 0:
            self._evaluate(trainer, pl_module)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Evaluate the final weights too."""
        self._evaluate(trainer, pl_module, log=False)


def closed_loop_val_config(node: Optional[Mapping[str, Any]]) -> Optional[ClosedLoopValConfig]:
    """:param node: the training config's ``closed_loop_val`` node (``scenarios: null`` disables).
    :return: the config, or None when disabled."""
    if not node or not node.get("scenarios"):
        return None
    from betop_planner.scenarios.suites import parse_scenarios

    scenarios = tuple((str(t), int(s)) for t, s in parse_scenarios(str(node["scenarios"])))
    return ClosedLoopValConfig(
        scenarios=scenarios,
        every_n_train_steps=int(node.get("every_n_train_steps", 400)),
        challenge=str(node.get("challenge", "cls_nr")),
        checkpoint_name=str(node.get("checkpoint_name", "best_closed_loop.pt")),
        keep_all=node.get("keep_all", False),  # checked in ClosedLoopValConfig
        planner=str(node.get("planner", "betop")),
    )


__all__ = ["CLOSED_LOOP_METRIC", "ClosedLoopValConfig", "ClosedLoopValidation", "closed_loop_score", "closed_loop_val_config"]
