"""Trainer: schedule, fit -> checkpoint -> evaluate, determinism, resume (stand-in model); slow end-to-end with BeTopNet."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import Callback
from omegaconf import OmegaConf
from training_fixtures import TINY_CONFIG, FakeBuilder, fake_log_factory, tiny_extractor, tiny_factory, tiny_loss

from betop_planner.app.compose import compose
from betop_planner.model.checkpoint import load_checkpoint, model_card_path
from betop_planner.training.cache import CacheConfig, build_cache
from betop_planner.training.dataset import stack_collate
from betop_planner.training.trainer import (
    OptimConfig,
    TrainingComponents,
    TrainingConfigError,
    evaluate,
    fit,
    lr_factor,
)

COMPONENTS = TrainingComponents(tiny_factory, dict(TINY_CONFIG), tiny_loss, tiny_extractor, stack_collate)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cache")
    scenarios = [("cut_in", s) for s in range(10)]
    build_cache(root, scenarios, fake_log_factory, FakeBuilder(), CacheConfig(sample_every=3, scenarios_per_shard=2))
    return root  # 5 shards x 20 samples


def _cfg(cache: Path, out: Path, *extra: str):
    return compose(
        "training/default",
        [
            f"data.cache_dir={cache}",
            f"output_dir={out}",
            "data.val_fraction=0.2",
            "trainer.max_epochs=2",
            "trainer.batch_size=8",
            "trainer.every_n_train_steps=null",
            "scheduler.warmup_steps=3",
            "optimizer.lr=3e-3",
            "command=pytest",
            "trainer.num_threads=1",
            *extra,
        ],
    )


def _last_weights(out: Path):
    return torch.load(out / "lightning" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]


def test_lr_schedule_warmup_then_decay():
    cosine = OptimConfig(lr=1e-4, warmup_steps=10, min_lr_ratio=0.1)
    assert lr_factor(0, 110, cosine) == pytest.approx(0.1)
    assert lr_factor(9, 110, cosine) == pytest.approx(1.0)
    assert lr_factor(10, 110, cosine) == pytest.approx(1.0)
    assert lr_factor(60, 110, cosine) == pytest.approx(0.1 + 0.9 * 0.5)
    assert lr_factor(110, 110, cosine) == pytest.approx(0.1)
    assert lr_factor(500, 110, cosine) == pytest.approx(0.1)
    step = OptimConfig(scheduler="step", warmup_steps=0, step_size=5, gamma=0.5)
    assert [lr_factor(s, 100, step) for s in (0, 4, 5, 12)] == [1.0, 1.0, 0.5, 0.25]
    assert lr_factor(50, 100, OptimConfig(scheduler="constant", warmup_steps=4)) == 1.0
    with pytest.raises(TrainingConfigError, match="scheduler.name"):
        OptimConfig(scheduler="linear")
    defaults = compose("training/default", [])
    assert defaults.optimizer.lr == pytest.approx(1e-4) and defaults.trainer.grad_clip == 5.0


def test_without_validation_the_final_weights_are_exported(cache, tmp_path):
    best = fit(_cfg(cache, tmp_path / "noval", "data.val_fraction=0.0", "trainer.max_epochs=1", "trainer.limit_train_batches=2"), COMPONENTS)
    loaded = load_checkpoint(best, tiny_factory)
    assert loaded.metrics == {} and loaded.training["epochs"] == 1 and loaded.training["global_step"] == 2
    assert "val_samples_used" not in loaded.data_summary


class _StopAfterFirstEpoch(Callback):
    """Ends the run after epoch 0 like an interruption would (the schedule still spans 2 epochs)."""

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        trainer.should_stop = True


@pytest.fixture(scope="module")
def full_run(cache, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("full")
    fit(_cfg(cache, out, "augmentation.enabled=true"), COMPONENTS)
    return out


def test_fit_exports_checkpoint_card_logs_and_evaluate_agrees(cache, full_run):
    best = full_run / "best.pt"
    assert model_card_path(best).exists()
    loaded = load_checkpoint(best, tiny_factory)
    assert loaded.data_summary["train_samples_used"] == 80 and loaded.data_summary["val_samples_used"] == 20
    assert loaded.training["command"] == "pytest" and "CPUs" in loaded.training["hardware"]
    assert loaded.training["epochs"] in (1, 2) and loaded.training["duration_s"] > 0
    recorded = loaded.metrics
    for key in ("val/ego_minADE", "val/ego_minFDE", "val/ego_miss_rate", "val/agent_minADE", "val/topo_accuracy", "val/topo_auc"):
        assert np.isfinite(recorded[key])
    # the same checkpoint re-evaluated on the validation shards gives the recorded numbers
    val_shards = loaded.data_summary["val_shards"]
    metrics = evaluate(best, cache, COMPONENTS, batch_size=7, shards=val_shards)
    assert metrics["num_samples"] == 20
    assert metrics["ego_minADE"] == pytest.approx(recorded["val/ego_minADE"], rel=1e-5)
    assert metrics["topo_auc"] == pytest.approx(recorded["val/topo_auc"], rel=1e-5)
    rows = list(csv.DictReader(open(next((full_run / "logs").rglob("metrics.csv")))))
    val_rows = [r for r in rows if r.get("val/ego_minADE")]
    assert len(val_rows) == 2  # validated every epoch
    train_losses = [float(r["train/total_epoch"]) for r in rows if r.get("train/total_epoch")]
    assert train_losses[-1] < train_losses[0]
    assert "| val/ego_minADE |" in model_card_path(best).read_text()


def test_interrupted_run_resumes_to_the_same_weights_and_seed_matters(cache, full_run, tmp_path):
    cut = tmp_path / "cut"
    fit(_cfg(cache, cut, "augmentation.enabled=true"), COMPONENTS, callbacks=[_StopAfterFirstEpoch()])
    assert torch.load(cut / "lightning" / "last.ckpt", weights_only=False)["global_step"] == 10  # 80 / 8
    first_epoch = _last_weights(cut)
    fit(_cfg(cache, cut, "augmentation.enabled=true"), COMPONENTS)  # resume=auto picks up last.ckpt
    full, resumed = _last_weights(full_run), _last_weights(cut)
    assert sorted(full) == sorted(resumed)
    for k in full:
        torch.testing.assert_close(full[k], resumed[k], rtol=0, atol=0)
    other = tmp_path / "other_seed"
    fit(_cfg(cache, other, "augmentation.enabled=true", "seed=5"), COMPONENTS, callbacks=[_StopAfterFirstEpoch()])
    assert any(not torch.equal(first_epoch[k], _last_weights(other)[k]) for k in first_epoch)
    with pytest.raises(TrainingConfigError, match="resume: checkpoint .*absent.ckpt does not exist"):
        fit(_cfg(cache, tmp_path / "x", f"resume={tmp_path / 'absent.ckpt'}"), COMPONENTS)


# --------------------------------------------------------------------------------------------
# End to end with the real generator, feature builder, BeTopNet and losses
# --------------------------------------------------------------------------------------------


TINY_BETOP = [
    "+model.d_model=32",
    "+model.num_heads=2",
    "+model.ffn_dim=64",
    "+model.num_encoder_layers=1",
    "+model.num_decoder_layers=1",
    "+model.num_modes=3",
    "+model.num_branches=2",
    "+model.topo_top_k=4",
    "+model.num_interactive=2",
    "+model.map_hidden_dim=16",
    "+model.topo_hidden_dim=16",
    "+model.pos_frequencies=4",
    "+model.dropout=0.0",
]
# scenes where ego yields or turns, so that a constant-velocity rollout is a beatable baseline
E2E_TYPES = ("pedestrian_crossing", "unsignalized_intersection", "unprotected_left_turn")


def test_betop_extractor_shapes_and_masks():
    wiring = pytest.importorskip("betop_planner.training.components")
    if not wiring.real_modules_available():
        pytest.skip(f"real pipeline modules missing: {wiring.missing_modules()}")
    model_fixtures = pytest.importorskip("model_fixtures")
    overrides = {k.lstrip("+").split(".")[1]: v for k, v in (o.split("=") for o in TINY_BETOP)}
    overrides = {k: float(v) if "." in v else int(v) for k, v in overrides.items()}
    config = wiring.model_config_dict(overrides)
    torch.manual_seed(0)
    model = wiring.betop_model_factory(config).eval()
    batch = model_fixtures.random_batch(2, num_agents=5, num_polylines=6, seed=3, valid_agents=4)
    with torch.no_grad():
        pb = wiring.betop_extractor(model(batch), batch)
    k = config["num_modes"] * config["num_branches"]
    assert pb.ego_plans.shape == (2, k, 80, 2) and pb.ego_plan_scores.shape == (2, k)
    assert pb.agent_preds.shape == (2, 4, config["num_modes"], 80, 2)
    np.testing.assert_array_equal(pb.ego_target, batch["agent_future"][:, 0, :, :2].numpy())
    assert pb.topo_logits.shape == pb.topo_labels.shape == pb.topo_mask.shape == (2, 5, 5)
    assert not pb.topo_mask[:, np.arange(5), np.arange(5)].any()  # no self pairs
    invalid = ~batch["agent_mask"].numpy()
    assert invalid.any()
    assert not pb.topo_mask[invalid].any() and not pb.agent_target_mask[invalid[:, 1:]].any()
    with pytest.raises(wiring.WiringError, match=r"model: unknown field\(s\) \['d_modle'\]"):
        wiring.model_config_dict({"d_modle": 3})


@pytest.mark.slow
def test_end_to_end_beats_constant_velocity(tmp_path):
    wiring = pytest.importorskip("betop_planner.training.components")
    if not wiring.real_modules_available():
        pytest.skip(f"real pipeline modules missing: {wiring.missing_modules()}")
    from betop_planner.app.train import main
    from betop_planner.training.cache import CacheReader
    from betop_planner.training.dataset import ShardedDataset
    from betop_planner.training.trainer import constant_velocity_metrics

    cache_dir = tmp_path / "cache"
    scenarios = ",".join(f"{t}:0-1" for t in E2E_TYPES)
    overrides = [
        f"data.cache_dir={cache_dir}",
        f"output_dir={tmp_path / 'run'}",
        f"data.build.scenarios='{scenarios}'",
        "data.build.scenarios_per_shard=1",
        "data.val_fraction=0.2",
        "+spec.num_agents=9",
        "+spec.num_polylines=48",
        "trainer.max_epochs=15",
        "trainer.batch_size=8",
        "trainer.num_threads=1",
        "trainer.grad_clip=1.0",
        "optimizer.lr=5e-3",
        "scheduler.warmup_steps=10",
        "+loss.ade_weight=1.0",
        *TINY_BETOP,
    ]
    best = main(overrides)  # builds the cache with the real generator + builder, then fits BeTopNet + its losses
    assert CacheReader(cache_dir).manifest["feature_spec"]["num_agents"] == 9
    components = wiring.betop_components({})
    loaded = load_checkpoint(best, components.model_factory)
    assert loaded.model_config["d_model"] == 32 and "data.build.scenarios" in loaded.training["command"]
    val = loaded.data_summary["val_shards"]
    metrics = evaluate(best, cache_dir, components, shards=val)
    assert metrics["ego_minADE"] == pytest.approx(loaded.metrics["val/ego_minADE"], rel=1e-4)
    # constant-velocity baseline on the same validation samples, checked against a direct computation
    baseline = constant_velocity_metrics(cache_dir, shards=val)["ego_minADE"]
    ds = ShardedDataset(CacheReader(cache_dir), val)
    errors = []
    for i in range(len(ds)):
        s = ds[i]
        t = np.arange(1, s["agent_future"].shape[1] + 1)[:, None] * 0.1  # [T, 1]
        gap = np.linalg.norm(s["agent_history"][0, -1, 4:6] * t - s["agent_future"][0, :, :2], axis=-1)  # [T]
        errors.append(gap[s["agent_future_mask"][0]].mean())
    assert baseline == pytest.approx(float(np.mean(errors)), rel=1e-6)
    assert math.isfinite(metrics["ego_minADE"]) and metrics["ego_minADE"] < baseline, (metrics, baseline)


def test_validation_loss_works_with_a_deep_decoder(tmp_path):
    """Validation runs the model in eval mode: its loss must still see every decoder layer."""
    wiring = pytest.importorskip("betop_planner.training.components")
    if not wiring.real_modules_available():
        pytest.skip(f"real pipeline modules missing: {wiring.missing_modules()}")
    from model_fixtures import random_batch

    from betop_planner.model import BeTopNet, ModelConfig
    from betop_planner.training.losses import betop_loss

    model = BeTopNet(
        ModelConfig(
            d_model=32,
            num_heads=2,
            ffn_dim=64,
            num_encoder_layers=1,
            num_decoder_layers=2,
            num_modes=3,
            num_branches=2,
            topo_top_k=4,
            num_interactive=2,
        )
    ).eval()
    batch = random_batch(2, 5, 6, seed=1)
    with torch.no_grad():
        losses = betop_loss(model(batch), batch)
    assert torch.isfinite(losses["total"]) and "layer1_total" in losses


# The paper-size recipe of docs/nuplan_training.md section 6, less what needs GPUs and nuPlan data.
PAPER_RECIPE = [
    "trainer.max_epochs=25",
    "optimizer.lr=1e-4",
    "optimizer.weight_decay=0.01",
    "scheduler.name=step",
    "scheduler.step_size=1000",
    "scheduler.gamma=0.5",
    "scheduler.warmup_steps=500",
    "trainer.every_n_train_steps=1000",
    "resume=auto",
]


@pytest.mark.slow
def test_paper_recipe_dry_run(tmp_path):
    """Two CPU steps of the paper-size model with the documented recipe: it builds, trains and exports."""
    wiring = pytest.importorskip("betop_planner.training.components")
    if not wiring.real_modules_available():
        pytest.skip(f"real pipeline modules missing: {wiring.missing_modules()}")
    from betop_planner.app.train import main

    overrides = [
        f"data.cache_dir={tmp_path / 'cache'}",
        f"output_dir={tmp_path / 'run'}",
        "data.build.scenarios=cut_in:0-1",
        "data.build.sample_every=50",
        "data.build.scenarios_per_shard=1",
        "data.val_fraction=0.5",
        "+spec.num_polylines=64",
        *PAPER_RECIPE,
        # CPU dry run: two steps at batch 2 instead of 25 epochs of 4 x 32 on GPUs
        "trainer.max_epochs=1",
        "trainer.limit_train_batches=2",
        "trainer.limit_val_batches=1",
        "trainer.batch_size=2",
        "trainer.num_threads=1",
    ]
    best = main(overrides)
    loaded = load_checkpoint(best, wiring.betop_components({}).model_factory)
    cfg = loaded.model_config
    assert (cfg["d_model"], cfg["num_encoder_layers"], cfg["num_decoder_layers"]) == (128, 4, 4)
    assert (cfg["num_modes"], cfg["num_branches"], cfg["branch_steps"], cfg["num_interactive"]) == (6, 6, 30, 4)
    assert loaded.training["global_step"] == 2 and "grad_share_step0/planning/contingency" in loaded.training


def test_warm_start_copies_the_parent_weights_and_records_the_lineage(cache, full_run, tmp_path):
    """init_from: step 0 starts from the parent's weights (not a fresh init), the card names the parent,
    and a checkpoint of other shapes is refused with one line naming the difference."""
    parent = full_run / "best.pt"
    parent_state = load_checkpoint(parent, tiny_factory).model.state_dict()
    seen = {}

    class _FirstBatch(Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
            if trainer.global_step == 0:
                seen.update({k: v.detach().clone() for k, v in pl_module.model.state_dict().items()})

    child = fit(
        _cfg(cache, tmp_path / "warm", f"init_from={parent}", "trainer.max_epochs=1", "trainer.limit_train_batches=2"),
        COMPONENTS,
        callbacks=[_FirstBatch()],
    )
    assert all(torch.equal(seen[k], v) for k, v in parent_state.items())
    cold = fit(_cfg(cache, tmp_path / "cold", "seed=5", "trainer.max_epochs=1", "trainer.limit_train_batches=2"), COMPONENTS)
    training = load_checkpoint(child, tiny_factory).training
    assert training["init_from"] == str(parent) and training["lineage"].startswith(f"{parent} (weights ")
    assert training["init_from_config_changes"] == "none"
    assert "| lineage |" in model_card_path(child).read_text()
    grandchild = fit(_cfg(cache, tmp_path / "warm2", f"init_from={child}", "trainer.max_epochs=1", "trainer.limit_train_batches=1"), COMPONENTS)
    assert load_checkpoint(grandchild, tiny_factory).training["lineage"].endswith(training["lineage"])
    wider = TrainingComponents(tiny_factory, {**TINY_CONFIG, "hidden": 32}, tiny_loss, tiny_extractor, stack_collate)
    with pytest.raises(TrainingConfigError, match="does not fit the model being trained"):
        fit(_cfg(cache, tmp_path / "bad", f"init_from={cold}", "trainer.max_epochs=1"), wider)


def test_cache_scenarios_accept_a_quoted_string_or_a_list_of_entries():
    """Hydra reads an unquoted `train,val` as a sweep: both the quoted string and the list form give the same scenarios."""
    from betop_planner.app.wiring import scenario_list

    text = scenario_list({"scenarios": "cut_in:3-4,stop_and_go:7"})
    assert text == [("cut_in", 3), ("cut_in", 4), ("stop_and_go", 7)]
    assert scenario_list({"scenarios": ["cut_in:3-4", "stop_and_go:7"]}) == text
    assert scenario_list({"scenarios": [["cut_in", 3]]}) == [("cut_in", 3)]
    composed = compose("training/default", ["data.build.scenarios=[cut_in:3-4,stop_and_go:7]"])
    assert scenario_list(composed.data.build) == text


def test_max_time_bounds_a_run_and_still_exports(cache, tmp_path):
    """trainer.max_time (the bounded device runs): a run stops at the limit, long before its epochs end,
    and still exports its best checkpoint."""
    best = fit(_cfg(cache, tmp_path / "timed", "trainer.max_epochs=500", "trainer.max_time=00:00:00:01"), COMPONENTS)
    steps = load_checkpoint(best, tiny_factory).training["global_step"]
    assert best.exists() and 0 < steps < 500


def test_warm_start_adds_zero_started_modules_and_records_them(tmp_path):
    """A route-attending BeTopNet warm-starts from one without route attention: every shared tensor
    is the parent's, the new ones keep their zero-started initialisation, and the card counts them."""
    from model_fixtures import TINY_MODEL

    from betop_planner.model.build import betop_model_factory
    from betop_planner.model.checkpoint import save_checkpoint
    from betop_planner.training.trainer import warm_start

    torch.manual_seed(0)
    parent_cfg = dict(TINY_MODEL)
    parent = betop_model_factory(parent_cfg)
    path = save_checkpoint(tmp_path / "parent.pt", parent, parent_cfg, {"cache": "none"})
    child_cfg = {**parent_cfg, "route_attention": True}
    torch.manual_seed(1)
    child = betop_model_factory(child_cfg)
    facts = warm_start(child, child_cfg, path, betop_model_factory)
    state = child.state_dict()
    assert all(torch.equal(state[k], v) for k, v in parent.state_dict().items())
    added = [k for k in state if k.startswith("route_layers.")]
    assert added and all(not state[k].any() for k in added if k.split(".")[2] == "out")
    assert facts["init_from_new_parameters"] == f"{sum(state[k].numel() for k in added)} in route_layers (zero-started)"
    assert "route_attention: '<absent>' -> True" in facts["init_from_config_changes"]
    # the other way round a tensor would be lost: refused
    with pytest.raises(TrainingConfigError, match="unexpected keys"):
        routed_path = save_checkpoint(tmp_path / "routed.pt", child, child_cfg, {"cache": "none"})
        warm_start(betop_model_factory(parent_cfg), parent_cfg, routed_path, betop_model_factory)


def test_extra_caches_join_the_training_samples_and_an_incomplete_cache_needs_consent(cache, tmp_path):
    """data.extra_cache_dirs adds another cache's samples (the card lists it); an unfinished cache is
    refused unless data.allow_incomplete=true, and a mistyped value names its key."""
    import json

    from betop_planner.training.trainer import make_loaders

    extra = tmp_path / "extra"
    build_cache(extra, [("cut_in", s) for s in range(20, 24)], fake_log_factory, FakeBuilder(), CacheConfig(sample_every=3, scenarios_per_shard=2))
    plain = lambda *extra_args: OmegaConf.to_container(_cfg(cache, tmp_path / "out", "data.val_fraction=0.0", *extra_args), resolve=True)  # noqa: E731
    alone, _, _ = make_loaders(plain(), stack_collate)
    joined, _, summary = make_loaders(plain(f"data.extra_cache_dirs=[{extra}]"), stack_collate)
    assert len(joined.dataset) == len(alone.dataset) + 40  # 4 more scenarios of 10 samples
    assert summary["train_extra_caches"][0]["cache"] == str(extra) and summary["train_num_samples"] == len(joined.dataset)
    seen = {joined.dataset.sample_id(i)[0] for i in range(len(joined.dataset))}
    assert {"cut_in/0020", "cut_in/0023", "cut_in/0000"} <= seen
    manifest = json.loads((extra / "manifest.json").read_text())
    (extra / "manifest.json").write_text(json.dumps({**manifest, "complete": False}))
    with pytest.raises(Exception, match="incomplete"):
        make_loaders(plain(f"data.extra_cache_dirs=[{extra}]"), stack_collate)
    _, _, summary = make_loaders(plain(f"data.extra_cache_dirs=[{extra}]", "data.allow_incomplete=true"), stack_collate)
    assert summary["train_extra_caches"][0]["complete"] is False
    with pytest.raises(Exception, match="data.allow_incomplete"):
        make_loaders(plain("data.allow_incomplete=maybe"), stack_collate)
    with pytest.raises(TrainingConfigError, match="must be a list"):
        make_loaders(plain(f"data.extra_cache_dirs={extra}"), stack_collate)
    # a cache of other samples (another key) cannot join: one line naming it
    other = tmp_path / "other_schema"

    def with_extra_key(log, iteration):
        return {**FakeBuilder()(log, iteration), "extra_key": np.zeros(2, np.float32)}

    build_cache(other, [("cut_in", 30)], fake_log_factory, with_extra_key, CacheConfig(sample_every=3, scenarios_per_shard=2))
    with pytest.raises(Exception, match=f"{other}: its sample schema differs"):
        make_loaders(plain(f"data.extra_cache_dirs=[{other}]"), stack_collate)


_KILLED_RUN = """
import os, signal, sys
sys.path.insert(0, {tests!r})
from lightning.pytorch.callbacks import Callback
from training_fixtures import TINY_CONFIG, tiny_extractor, tiny_factory, tiny_loss
from betop_planner.app.compose import compose
from betop_planner.training.dataset import stack_collate
from betop_planner.training.trainer import TrainingComponents, fit

class Kill(Callback):
    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step == {kill_at}:
            os.kill(os.getpid(), signal.SIGKILL)  # no clean-up of any kind, as a crash or an OOM kill

components = TrainingComponents(tiny_factory, {{**TINY_CONFIG, "dropout": 0.3}}, tiny_loss, tiny_extractor, stack_collate)
fit(compose("training/default", {overrides!r}), components, callbacks=[Kill()] if {kill_at} >= 0 else [])
"""


@pytest.mark.parametrize("kill_at", [3, 13])
def test_a_run_killed_mid_epoch_resumes_bit_for_bit(cache, tmp_path, kill_at):
    """kill -9 mid-epoch (step 3 of epoch 0, step 13 = 3 into epoch 1), then resume=auto: the final
    weights, optimiser state and best.pt weights equal an uninterrupted run's exactly (dropout on,
    augmentation on)."""
    import hashlib
    import subprocess
    import sys

    def run(out: Path, kill: int) -> subprocess.CompletedProcess:
        overrides = [
            f"data.cache_dir={cache}",
            f"output_dir={out}",
            "data.val_fraction=0.2",
            "trainer.max_epochs=2",
            "trainer.batch_size=8",
            "trainer.every_n_train_steps=2",
            "scheduler.warmup_steps=3",
            "optimizer.lr=3e-3",
            "command=pytest",
            "trainer.num_threads=1",
            "augmentation.enabled=true",
        ]
        script = _KILLED_RUN.format(tests=str(Path(__file__).parent), kill_at=kill, overrides=overrides)
        return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)

    full, cut = tmp_path / "full", tmp_path / "cut"
    assert run(full, -1).returncode == 0
    killed = run(cut, kill_at)
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert torch.load(cut / "lightning" / "last.ckpt", weights_only=True)["global_step"] == kill_at - 1  # last even step
    resumed = run(cut, -1)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    a = torch.load(full / "lightning" / "last.ckpt", weights_only=True)
    b = torch.load(cut / "lightning" / "last.ckpt", weights_only=True)
    assert a["global_step"] == b["global_step"] == 20
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    for sa, sb in zip(a["optimizer_states"][0]["state"].values(), b["optimizer_states"][0]["state"].values()):
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    digest = lambda p: hashlib.sha256(b"".join(t.numpy().tobytes() for t in load_checkpoint(p, tiny_factory).model.state_dict().values())).hexdigest()  # noqa: E731
    assert digest(full / "best.pt") == digest(cut / "best.pt")


def test_bad_resume_files_are_refused_in_one_line_naming_the_file(cache, full_run, tmp_path):
    """Truncated, foreign, code-carrying and mismatched resume files: one line naming the file, and
    never torch's advice to load with weights_only=False."""
    import pickle

    good = (full_run / "lightning" / "last.ckpt").read_bytes()
    cases = {
        "truncated": good[: len(good) // 2],
        "foreign": b"this is not a checkpoint at all",
        "pickle_code": pickle.dumps({"state_dict": {}, "payload": __import__("collections").OrderedDict}),
    }
    torch.save({"state_dict": {}, "epoch": 0}, tmp_path / "not_lightning.ckpt")
    other = {**torch.load(full_run / "lightning" / "last.ckpt", weights_only=True)}
    other["state_dict"] = {k + "_renamed": v for k, v in other["state_dict"].items()}
    torch.save(other, tmp_path / "other_model.ckpt")
    for name, data in cases.items():
        (tmp_path / f"{name}.ckpt").write_bytes(data)
    expect = {
        "truncated": "is not a readable training state",
        "foreign": "is not a readable training state",
        "pickle_code": "holds objects other than tensors",
        "not_lightning": "is not a Lightning training state",
        "other_model": "does not fit the model being trained",
    }
    for name, message in expect.items():
        path = tmp_path / f"{name}.ckpt"
        with pytest.raises(TrainingConfigError) as info:
            fit(_cfg(cache, tmp_path / f"out_{name}", f"resume={path}"), COMPONENTS)
        text = str(info.value)
        assert message in text and str(path) in text and "\n" not in text, text
        assert "weights_only" not in text
