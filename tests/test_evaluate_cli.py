"""``betop evaluate``: a checkpoint's open-loop metrics on a suite, the baseline beside them, the card."""

import dataclasses

import pytest

torch = pytest.importorskip("torch")

from model_fixtures import TINY_PLANNER_MODEL  # noqa: E402

from betop_planner.app.cli import main  # noqa: E402
from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.model.checkpoint import model_card_path, save_checkpoint, write_model_card  # noqa: E402
from betop_planner.training.trainer import constant_velocity_metrics, evaluate  # noqa: E402

TINY = ModelConfig(**TINY_PLANNER_MODEL)
SPEC = {"num_agents": 9, "num_polylines": 48}


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, BeTopNet(TINY).eval(), dataclasses.asdict(TINY), {"train_feature_spec": SPEC}, {"val/x": 1.0})
    write_model_card(path)
    return path


def test_evaluate_prints_model_and_baseline_and_records_them_in_the_card(tiny_checkpoint, tmp_path, capsys):
    cache = tmp_path / "cache"
    args = ["evaluate", f"checkpoint={tiny_checkpoint}", "scenarios=cut_in:10000", "sample_every=50", "workers=1", f"cache_dir={cache}", "card=true"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "ego_minADE" in out and "const. vel." in out
    # the cache was built with the sizes the model was trained on (its data summary), not the defaults
    from betop_planner.training.cache import CacheReader

    assert CacheReader(cache).manifest["feature_spec"]["num_agents"] == 9
    model = evaluate(tiny_checkpoint, cache)
    baseline = constant_velocity_metrics(cache)
    card = model_card_path(tiny_checkpoint).read_text()
    # the heading names what the numbers depend on (scenarios, sampling), not paths or workers
    assert "## Test metrics: `betop evaluate scenarios='cut_in:10000' sample_every=50`" in card
    assert f"{model['ego_minADE']:.4f}" in card and f"{baseline['ego_minADE']:.4f}" in card
    # a rewrite of the card (e.g. after more training) keeps the recorded test section
    write_model_card(tiny_checkpoint)
    assert "## Test metrics: `betop evaluate" in model_card_path(tiny_checkpoint).read_text()
    # other weights saved over the file (a retrained model) get a card without the old model's numbers
    torch.manual_seed(1)
    save_checkpoint(tiny_checkpoint, BeTopNet(TINY).eval(), dataclasses.asdict(TINY), {"train_feature_spec": SPEC}, {})
    write_model_card(tiny_checkpoint, extra_sections={"Reproduce": {"step": "retrained"}})
    rewritten = model_card_path(tiny_checkpoint).read_text()
    assert "## Test metrics" not in rewritten and "| step | retrained |" in rewritten


def test_evaluate_names_a_missing_checkpoint(tmp_path, capsys):
    assert main(["evaluate", f"checkpoint={tmp_path / 'nope.pt'}", "scenarios=cut_in:10000"]) == 2
    assert "nope.pt" in capsys.readouterr().err
