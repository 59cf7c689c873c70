"""The component-ablation rows (benchmarks/ablation_components.py) switch off what they name.

Each row's overrides go through the training config and the BeTop wiring exactly as `betop train`
composes them; on generated scenes the switched-off mechanism must be inert (no gradient share,
plans blind to topology noise, one branch per trunk) while the full row keeps it at work.
"""

from __future__ import annotations

import dataclasses
import json

import pytest

torch = pytest.importorskip("torch")

from benchmark_modules import load_benchmark  # noqa: E402

from betop_planner.app.compose import compose  # noqa: E402
from betop_planner.features.builder import build_sample  # noqa: E402
from betop_planner.features.collate import collate_samples  # noqa: E402
from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402
from betop_planner.training.components import betop_components  # noqa: E402
from betop_planner.training.grad_shares import gradient_shares  # noqa: E402

torch.set_num_threads(1)
ablation = load_benchmark("ablation_components")
SMALL = {
    "d_model": 32,
    "num_heads": 2,
    "ffn_dim": 64,
    "num_encoder_layers": 1,
    "num_decoder_layers": 2,
    "map_hidden_dim": 16,
    "topo_hidden_dim": 16,
    "dropout": 0.0,
    "velocity_prior": True,
}


@pytest.fixture(scope="module")
def scenes():
    samples = [build_sample(generate(kind, 201), 40) for kind in ("lane_change_dense_traffic", "zipper_merge", "cut_in")]
    return collate_samples(samples)


def _row(name: str):
    row = next(r for r in ablation.ROWS if r.name == name)
    cfg = compose("training/default", list(row.overrides))
    components = betop_components({"model": {**SMALL, **dict(cfg.model)}, "loss": dict(cfg.loss)})
    torch.manual_seed(0)
    return components, BeTopNet(ModelConfig(**components.model_config))


def _shares(components, model, batch):
    model.train()
    losses = components.loss_fn(model(batch), batch)
    return gradient_shares(model, components.loss_fn.weighted_terms(losses)).shares


def _topology_noise_moves_plans(model, batch) -> bool:
    model.eval()
    with torch.no_grad():
        clean = model(batch)["plan"]
        handles = [
            layer.register_forward_hook(lambda m, i, o: o + 5.0 * torch.randn_like(o))
            for layer in model.modules()
            if type(layer).__name__ == "TopoHead"
        ]
        noisy = model(batch)["plan"]
        for handle in handles:
            handle.remove()
    return not torch.allclose(clean, noisy, atol=1e-6)


def test_rows_are_the_paper_table(scenes):
    assert [r.name for r in ablation.ROWS] == ["full", "no_branched_plan", "no_cost_learning", "betop_only", "no_local_attention", "encoders_only"]
    assert len({r.overrides for r in ablation.ROWS}) == len(ablation.ROWS)


def test_full_row_keeps_every_mechanism_at_work(scenes):
    components, model = _row("full")
    shares = _shares(components, model, scenes)
    assert shares["planning/contingency"] > 0.01 and shares["encoder/topology"] > 0.01
    assert _topology_noise_moves_plans(model, scenes)
    assert model(scenes)["branch_logits"].shape[-1] == components.model_config["num_branches"] > 1


def test_each_row_switches_off_what_it_names(scenes):
    components, model = _row("no_cost_learning")
    assert _shares(components, model, scenes)["planning/contingency"] == 0.0
    components, model = _row("no_branched_plan")
    out = model(scenes)
    assert out["branch_logits"].shape[-1] == 1 and out["plan"].shape[1] == components.model_config["num_modes"]
    for name in ("no_local_attention", "betop_only", "encoders_only"):
        components, model = _row(name)
        assert not _topology_noise_moves_plans(model, scenes), name  # dense attention: topology guides nothing
    components, model = _row("encoders_only")
    shares = _shares(components, model, scenes)
    assert shares["encoder/topology"] == 0.0 and shares["planning/contingency"] == 0.0
    components, model = _row("betop_only")
    shares = _shares(components, model, scenes)
    assert shares["encoder/topology"] > 0.01 and shares["planning/contingency"] == 0.0


def test_table_reads_finished_rows(tmp_path):
    import json

    folder = tmp_path / "full" / "cls_nr"
    folder.mkdir(parents=True)
    (folder / "metrics_summary.json").write_text(json.dumps({"aggregate": {"score": 0.5}}))
    (tmp_path / "full" / "best_closed_loop.md").write_text("| global_step | 1600 |\n| val/closed_loop_score | 0.8441 |\n")
    text = ablation.table(type("A", (), {"out": tmp_path})())
    first, second = text.splitlines()[2:4]
    assert first == "| 0 | BeTopNet (full) | 0.500 | – | – | – | 0.876 | 0.902 | 0.857 | 1600 | 0.844 |"
    assert second.startswith("| 1 | No branched plan | – | – | – | – |") and second.endswith("| – | – |")
    assert dataclasses.is_dataclass(ablation.ROWS[0])


def test_simulate_runs_the_named_cells_in_order(tmp_path, monkeypatch):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / ablation.CHECKPOINT).write_bytes(b"")
    commands = []
    monkeypatch.setattr(ablation.subprocess, "call", lambda command: commands.append(command) or 0)
    assert ablation.main(["simulate", "--out", str(tmp_path), "--rows", "full,no_cost_learning", "--cells", "pdms,cls_nr"]) == 1
    assert [c[3] for c in commands] == ["pdm_score", "simulate"]  # the order asked for; the untrained row is a failure
    assert f"output_dir={tmp_path / 'full' / ablation.PDM_FOLDER}" in commands[0]
    assert "challenge=cls_nr" in commands[1]
    (tmp_path / "full" / "cls_nr").mkdir()
    (tmp_path / "full" / "cls_nr" / "metrics_summary.json").write_text(json.dumps({"aggregate": {"score": 0.5}}))
    commands.clear()
    assert ablation.main(["simulate", "--out", str(tmp_path), "--rows", "full", "--cells", "cls_nr,ols"]) == 0
    assert [c[3] for c in commands] == ["simulate"] and "challenge=ols" in commands[0]  # the finished cell is skipped
    with pytest.raises(SystemExit, match="unknown cells"):
        ablation.main(["simulate", "--out", str(tmp_path), "--cells", "cls"])
