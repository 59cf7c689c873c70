"""End-to-end: the ``betop`` command over a few synthetic scenarios, and what its numbers mean."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from betop_planner.app.cli import main
from betop_planner.metrics import closed_loop_metrics
from betop_planner.planners.registry import build_planner
from betop_planner.scenarios import generate
from betop_planner.sim.engine import simulate


def _read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_simulate_writes_results_and_reruns_identically(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["simulate", "planner=constant_velocity", "scenarios=stop_and_go:10000,cut_in:10000", "workers=1", f"output_dir={out}"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "stop_and_go" in printed and "ALL" in printed
    rows = _read_csv(out / "scenario_metrics.csv")
    assert [r["scenario"] for r in rows] == ["stop_and_go/10000", "cut_in/10000"]
    summary = json.loads((out / "metrics_summary.json").read_text())
    assert summary["aggregate"]["num_scenarios"] == 2
    assert 0.0 <= summary["aggregate"]["score"] <= 1.0
    # a fresh run (no resume) gives the same numbers: the whole chain is deterministic
    fresh = tmp_path / "fresh"
    assert main(args[:-1] + [f"output_dir={fresh}", "resume=false"]) == 0
    again = _read_csv(fresh / "scenario_metrics.csv")
    strip = lambda rs: [{k: v for k, v in r.items() if not k.startswith("latency")} for r in rs]  # noqa: E731
    assert strip(again) == strip(rows)


def test_bad_scenario_spec_is_a_clear_error(tmp_path, capsys):
    assert main(["simulate", "scenarios=no_such_type:1", f"output_dir={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert "no_such_type" in err and "cut_in" in err  # names the bad type and the valid ones
    assert main(["simulate", "challenge=nope", "scenarios=cut_in:1", f"output_dir={tmp_path}"]) == 2
    assert "unknown challenge" in capsys.readouterr().err


def test_config_composes_with_overrides(capsys):
    assert main(["simulate", "--cfg", "planner=log_replay", "suite=mini"]) == 0
    printed = capsys.readouterr().out
    assert "name: log_replay" in printed and "suite: mini" in printed


@pytest.mark.slow
def test_expert_beats_constant_velocity_which_collides_or_stalls():
    """The scenarios are interactive enough that a blind constant-velocity plan fails some of them."""
    specs = [("stop_and_go", 10000), ("cyclist_alongside", 10000), ("signalized_intersection", 10000), ("cut_in", 10000)]
    expert, cv, failures = [], [], 0
    for t, s in specs:
        log = generate(t, s)
        e = closed_loop_metrics(simulate(log, build_planner("log_replay"), "cls_nr"))
        c = closed_loop_metrics(simulate(log, build_planner("constant_velocity"), "cls_nr"))
        expert.append(e["score"])
        cv.append(c["score"])
        failed = min(c["no_ego_at_fault_collisions"], c["drivable_area_compliance"], c["ego_is_making_progress"]) < 1.0
        failures += int(failed)
    assert failures >= 2, f"constant velocity failed only {failures} of {len(specs)} interactive scenarios"
    assert np.mean(expert) > np.mean(cv) + 0.3, (expert, cv)


def test_render_writes_a_frame_of_the_simulated_run(tmp_path, capsys):
    out = tmp_path / "frame.gif"
    assert main(["render", "planner=constant_velocity", "scenario=cut_in:10000", "iteration=5", f"output={out}"]) == 0
    png = out.with_suffix(".png")
    assert png.exists() and png.stat().st_size > 1000
    assert "wrote" in capsys.readouterr().out


def test_history_scene_matches_the_log_in_open_loop():
    log = generate("stop_and_go", 10000)
    history = simulate(log, build_planner("constant_velocity"), "ols")
    for it in (0, 30, 149):
        mine, logged = history.scene_at(it), log.scene_at(it)
        np.testing.assert_allclose(mine.ego_history, logged.ego_history)
        np.testing.assert_allclose(mine.agents.states[mine.agents.valid], logged.agents.states[logged.agents.valid])
        assert mine.traffic_lights == logged.traffic_lights


def _packaged_checkpoints() -> list:
    """:return: the names of the checkpoints shipped in the package (``betop_planner/checkpoints/*.pt``)."""
    import betop_planner

    return sorted(p.name for p in (Path(betop_planner.__file__).parent / "checkpoints").glob("*.pt"))


def test_every_packaged_model_card_has_its_checkpoint():
    """A card whose checkpoint was removed (as the legacy ones were in 0.10.0) is removed with it;
    the shipped default is among the checkpoints."""
    import betop_planner
    from betop_planner.planners.betop.shipped import SHIPPED_CHECKPOINT

    cards = sorted(p.stem for p in (Path(betop_planner.__file__).parent / "checkpoints").glob("*.md"))
    assert cards == [Path(name).stem for name in _packaged_checkpoints()]
    assert SHIPPED_CHECKPOINT.name in _packaged_checkpoints()


@pytest.mark.parametrize("name", _packaged_checkpoints())
def test_packaged_checkpoints_load_and_carry_their_card(name):
    """Every checkpoint in the package loads strictly into the planner's model and has a model card
    naming its weights and test metrics."""
    pytest.importorskip("torch")
    from betop_planner.model.build import betop_model_factory
    from betop_planner.model.checkpoint import load_checkpoint, model_card_path
    from betop_planner.planners.betop.shipped import SHIPPED_CHECKPOINT

    path = SHIPPED_CHECKPOINT.parent / name
    assert path.is_file() and path.stat().st_size <= 25 * 2**20
    loaded = load_checkpoint(path, betop_model_factory)  # strict; verifies the weights' sha256
    card = model_card_path(path).read_text()
    assert loaded.weights_sha256 in card and "ego_minADE (test)" in card and "topo_auc (test)" in card


def test_main_job_runs_the_shipped_betop_planner(tmp_path, capsys):
    """`betop simulate` defaults to the BeTop planner with the checkpoint shipped in the package."""
    pytest.importorskip("torch")
    from betop_planner.model.checkpoint import model_card_path, read_checkpoint
    from betop_planner.planners.betop.shipped import SHIPPED_CHECKPOINT

    assert SHIPPED_CHECKPOINT.is_file() and SHIPPED_CHECKPOINT.stat().st_size <= 25 * 2**20
    payload = read_checkpoint(SHIPPED_CHECKPOINT)  # verifies the weights' sha256
    card = model_card_path(SHIPPED_CHECKPOINT).read_text()
    assert payload["weights_sha256"] in card and "ego_minADE (test)" in card and "topo_auc (test)" in card
    assert main(["simulate", "scenarios=cut_in:10000", "workers=1", f"output_dir={tmp_path}"]) == 0
    assert "planner=betop " in capsys.readouterr().out
    row = _read_csv(tmp_path / "scenario_metrics.csv")[0]
    assert row["planner_name"] == "betop" and row["status"] == "ok", row
