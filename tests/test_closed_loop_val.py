"""Closed-loop validation during training: drive val scenarios, export the best weights by score."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from model_fixtures import TINY_MODEL

from betop_planner.model import BeTopNet, ModelConfig
from betop_planner.model.build import betop_model_factory, model_config_dict
from betop_planner.model.checkpoint import load_checkpoint
from betop_planner.training.closed_loop_val import (
    CLOSED_LOOP_METRIC,
    ClosedLoopValConfig,
    ClosedLoopValidation,
    closed_loop_score,
    closed_loop_val_config,
)

torch.set_num_threads(1)

SCENARIOS = (("cut_in", 200),)


def _model(seed: int) -> BeTopNet:
    torch.manual_seed(seed)
    return BeTopNet(ModelConfig(**TINY_MODEL))


def test_config_parsing_and_errors():
    assert closed_loop_val_config({"scenarios": None}) is None
    cfg = closed_loop_val_config({"scenarios": "cut_in:200-201,stop_and_go:200", "every_n_train_steps": 50})
    assert cfg.scenarios == (("cut_in", 200), ("cut_in", 201), ("stop_and_go", 200)) and cfg.every_n_train_steps == 50
    with pytest.raises(ValueError, match="every_n_train_steps"):
        ClosedLoopValConfig(SCENARIOS, every_n_train_steps=0)
    with pytest.raises(ValueError, match="keep_all must be true or false, got 'no'"):
        closed_loop_val_config({"scenarios": "cut_in:200", "keep_all": "no"})


def test_closed_loop_score_drives_the_given_weights():
    model = _model(0)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    result = closed_loop_score(model, SCENARIOS)
    assert 0.0 <= result["score"] <= 1.0 and result["num_scenarios"] == 1.0
    assert model.training  # the caller's model is untouched (a copy is evaluated)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


class _Module(SimpleNamespace):
    def log(self, name, value, **kwargs):
        self.logged[name] = value


def test_best_weights_by_score_are_exported(tmp_path, monkeypatch):
    """The second evaluation scores lower: the file keeps the first weights; a third, higher, replaces them."""
    scores = iter([0.5, 0.2, 0.9])
    monkeypatch.setattr(
        "betop_planner.training.closed_loop_val.closed_loop_score",
        lambda model, scenarios, challenge, planner: {"score": next(scores), "num_scenarios": 1.0, "num_failed": 0.0, "seconds": 0.0},
    )
    config = model_config_dict(TINY_MODEL)
    hook = ClosedLoopValidation(ClosedLoopValConfig(SCENARIOS, every_n_train_steps=10), tmp_path, config, {"n": 1})
    models = [_model(1), _model(2), _model(3)]
    for step, model in zip((10, 20, 30), models):
        module = _Module(model=model, logged={}, last_val_metrics={})
        hook.on_train_batch_end(SimpleNamespace(global_step=step), module)
        assert module.logged[CLOSED_LOOP_METRIC] is not None
        loaded = load_checkpoint(hook.path, betop_model_factory)
        expected = models[0] if step < 30 else models[2]
        for key, value in expected.state_dict().items():
            assert torch.equal(loaded.model.state_dict()[key], value), (step, key)
    assert hook.best == 0.9 and [h["step"] for h in hook.history] == [10.0, 20.0, 30.0]
    assert loaded.metrics[CLOSED_LOOP_METRIC] == pytest.approx(0.9)
    hook.on_train_batch_end(SimpleNamespace(global_step=35), _Module(model=models[0], logged={}))  # not a multiple
    assert len(hook.history) == 3
    restored = ClosedLoopValidation(ClosedLoopValConfig(SCENARIOS), tmp_path, config, {})
    restored.load_state_dict(hook.state_dict())
    assert restored.best == 0.9 and len(restored.history) == 3


def test_open_loop_metrics_enter_only_when_measured_on_the_same_weights(tmp_path, monkeypatch):
    """A mid-epoch closed-loop best carries no stale validation metrics; the validation at that step adds them."""
    monkeypatch.setattr(
        "betop_planner.training.closed_loop_val.closed_loop_score",
        lambda model, scenarios, challenge, planner: {"score": 0.7, "num_scenarios": 1.0, "num_failed": 0.0, "seconds": 0.0},
    )
    config = model_config_dict(TINY_MODEL)
    hook = ClosedLoopValidation(ClosedLoopValConfig(SCENARIOS, every_n_train_steps=10), tmp_path, config, {"n": 1})
    module = _Module(
        model=_model(1), logged={}, last_val_metrics={"val/ego_minADE": 9.0}, last_val_step=5, grad_shares={"step0": {"planning/contingency": 0.25}}
    )
    hook.on_train_batch_end(SimpleNamespace(global_step=10), module)
    loaded = load_checkpoint(hook.path, betop_model_factory)
    stored = loaded.metrics
    assert "val/ego_minADE" not in stored and stored[CLOSED_LOOP_METRIC] == pytest.approx(0.7)
    assert loaded.training["grad_share_step0/planning/contingency"] == pytest.approx(0.25)  # the card shows the shares
    module.last_val_metrics, module.last_val_step = {"val/ego_minADE": 1.5}, 10
    hook.on_validation_end(SimpleNamespace(global_step=10, sanity_checking=False), module)
    stored = load_checkpoint(hook.path, betop_model_factory).metrics
    assert stored["val/ego_minADE"] == pytest.approx(1.5) and stored[CLOSED_LOOP_METRIC] == pytest.approx(0.7)
    module.last_val_metrics, module.last_val_step = {"val/ego_minADE": 2.5}, 20
    hook.on_validation_end(SimpleNamespace(global_step=20, sanity_checking=False), module)  # not the best step
    assert load_checkpoint(hook.path, betop_model_factory).metrics["val/ego_minADE"] == pytest.approx(1.5)


def test_keep_all_exports_every_evaluated_checkpoint(tmp_path, monkeypatch):
    """With keep_all each evaluation leaves its own weights and score; without it only the best file exists."""
    scores = iter([0.5, 0.2, 0.5, 0.2])
    monkeypatch.setattr(
        "betop_planner.training.closed_loop_val.closed_loop_score",
        lambda model, scenarios, challenge, planner: {"score": next(scores), "num_scenarios": 1.0, "num_failed": 0.0, "seconds": 0.0},
    )
    config = model_config_dict(TINY_MODEL)
    assert closed_loop_val_config({"scenarios": "cut_in:200", "keep_all": True}).keep_all
    models = [_model(1), _model(2)]
    for keep_all, out in ((True, tmp_path / "all"), (False, tmp_path / "best_only")):
        hook = ClosedLoopValidation(ClosedLoopValConfig(SCENARIOS, every_n_train_steps=10, keep_all=keep_all), out, config, {"n": 1})
        for step, model in zip((10, 20), models):
            hook.on_train_batch_end(SimpleNamespace(global_step=step), _Module(model=model, logged={}, last_val_metrics={}))
        assert [p.name for p in sorted(out.glob("closed_loop/*.pt"))] == (["step_10.pt", "step_20.pt"] if keep_all else [])
    second = load_checkpoint(tmp_path / "all" / "closed_loop" / "step_20.pt", betop_model_factory)
    assert second.metrics[CLOSED_LOOP_METRIC] == pytest.approx(0.2) and second.training["global_step"] == 20
    assert "keep_all" in second.training["selected_by"]
    for key, value in models[1].state_dict().items():
        assert torch.equal(second.model.state_dict()[key], value), key
    best = load_checkpoint(hook.path, betop_model_factory)  # the best file still holds the first (higher) weights
    assert best.metrics[CLOSED_LOOP_METRIC] == pytest.approx(0.5)
    # a validation at the kept step adds its open-loop metrics to that step's file
    module = _Module(model=models[1], logged={}, last_val_metrics={"val/ego_minADE": 1.25}, last_val_step=20)
    kept_hook = ClosedLoopValidation(ClosedLoopValConfig(SCENARIOS, keep_all=True), tmp_path / "all", config, {"n": 1})
    kept_hook.load_state_dict({"last_step": 20, "history": [{"step": 20.0, "score": 0.2}], "best": 0.5, "best_step": 10})
    kept_hook.on_validation_end(SimpleNamespace(global_step=20, sanity_checking=False), module)
    assert load_checkpoint(tmp_path / "all" / "closed_loop" / "step_20.pt", betop_model_factory).metrics["val/ego_minADE"] == pytest.approx(1.25)


def test_the_preset_that_drives_is_configurable(tmp_path, monkeypatch):
    """``closed_loop_val.planner`` reaches the scorer and the card; an unknown preset is named."""
    seen = []
    monkeypatch.setattr(
        "betop_planner.training.closed_loop_val.closed_loop_score",
        lambda model, scenarios, challenge, planner: seen.append(planner) or {"score": 0.5, "num_scenarios": 1.0, "num_failed": 0.0, "seconds": 0.0},
    )
    cfg = closed_loop_val_config({"scenarios": "cut_in:200", "planner": "betop_network"})
    assert cfg.planner == "betop_network" and closed_loop_val_config({"scenarios": "cut_in:200"}).planner == "betop"
    hook = ClosedLoopValidation(cfg, tmp_path, model_config_dict(TINY_MODEL), {"n": 1})
    hook.on_train_batch_end(SimpleNamespace(global_step=cfg.every_n_train_steps), _Module(model=_model(1), logged={}, last_val_metrics={}))
    assert seen == ["betop_network"] and "betop_network" in hook._best_training["selected_by"]
    with pytest.raises(ValueError, match="closed_loop_val.planner must be one of"):
        closed_loop_val_config({"scenarios": "cut_in:200", "planner": "pdm_closed"})


def test_closed_loop_score_drives_the_network_preset(monkeypatch):
    """The network preset's planner is the one that drives (its name and its options)."""
    built = []
    from betop_planner.planners.betop import planner as betop_module

    original = betop_module.BeTopPlanner.__init__

    def spy(self, config=None, *args, **kwargs):
        built.append((kwargs.get("name"), config))
        original(self, config, *args, **kwargs)

    monkeypatch.setattr(betop_module.BeTopPlanner, "__init__", spy)
    closed_loop_score(_model(0), SCENARIOS, planner="betop_network")
    assert built[0][0] == "betop_network" and built[0][1].candidates.centreline == 0 and built[0][1].candidates.braked == 0
