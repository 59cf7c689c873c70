"""Checkpoint format: exact round trip, strict load errors naming the difference, model card."""

from __future__ import annotations

import torch
import pytest
from training_fixtures import TINY_CONFIG, TinyPlanner, tiny_factory

from betop_planner.training.checkpoint import (
    CheckpointError,
    load_checkpoint,
    model_card_path,
    read_checkpoint,
    save_checkpoint,
    weights_sha256,
    write_model_card,
)

DATA = {"cache": "cache/train", "num_samples": 120, "config_hash": "abc"}
TRAINING = {"command": "python -m betop_planner.training.trainer seed=1", "duration_s": 12.5, "hardware": "2 CPUs"}


def _saved(tmp_path, config=TINY_CONFIG, name="best.pt"):
    torch.manual_seed(0)
    model = TinyPlanner(config)
    path = save_checkpoint(tmp_path / name, model, config, DATA, {"val/ego_minADE": 0.75}, TRAINING)
    return model, path


def _rewrite(path, edit):
    payload = read_checkpoint(path)
    edit(payload)
    payload["weights_sha256"] = weights_sha256(payload["state_dict"])
    torch.save(payload, path)


def test_round_trip_is_exact(tmp_path):
    model, path = _saved(tmp_path)
    loaded = load_checkpoint(path, tiny_factory)
    assert loaded.model_config == TINY_CONFIG and loaded.data_summary == DATA
    assert loaded.metrics == {"val/ego_minADE": 0.75} and loaded.training["duration_s"] == 12.5
    assert loaded.weights_sha256 == weights_sha256(model.state_dict())
    batch = {"agent_history": torch.randn(2, 4, 3, 8)}
    model.eval()
    torch.testing.assert_close(loaded.model(batch)["traj"], model(batch)["traj"], rtol=0, atol=0)
    assert not list(tmp_path.glob("*.tmp"))


def test_weights_hash_depends_on_values_only():
    a, b = TinyPlanner(TINY_CONFIG), TinyPlanner(TINY_CONFIG)
    b.load_state_dict(a.state_dict())
    assert weights_sha256(a.state_dict()) == weights_sha256(b.state_dict())
    with torch.no_grad():
        b.traj.bias[0] += 1e-3
    assert weights_sha256(a.state_dict()) != weights_sha256(b.state_dict())


def test_spec_version_mismatch(tmp_path):
    _, path = _saved(tmp_path)
    with pytest.raises(CheckpointError, match="trained on feature spec 'betop-features-v1', this code builds 'betop-features-v2'"):
        load_checkpoint(path, tiny_factory, expected_spec_version="betop-features-v2")


def test_head_size_mismatch_names_the_tensor(tmp_path):
    _, path = _saved(tmp_path)
    bigger = lambda cfg: TinyPlanner({**cfg, "num_modes": 4})  # noqa: E731 - a factory that disagrees
    with pytest.raises(CheckpointError, match=r"shape mismatches \(2\).*traj.bias: checkpoint \(48,\) vs model \(64,\)"):
        load_checkpoint(path, bigger)


def test_missing_and_unexpected_keys(tmp_path):
    _, path = _saved(tmp_path)
    _rewrite(path, lambda p: p["state_dict"].pop("topo.bias"))
    with pytest.raises(CheckpointError, match=r"missing keys \(1\): \['topo.bias'\]"):
        load_checkpoint(path, tiny_factory)
    _, path = _saved(tmp_path, name="extra.pt")
    _rewrite(path, lambda p: p["state_dict"].update({"extra.weight": torch.zeros(2)}))
    with pytest.raises(CheckpointError, match=r"unexpected keys \(1\): \['extra.weight'\]"):
        load_checkpoint(path, tiny_factory)


def test_tampered_weights_and_foreign_files(tmp_path):
    _, path = _saved(tmp_path)
    payload = read_checkpoint(path)
    payload["state_dict"]["traj.bias"] += 1.0
    torch.save(payload, path)  # hash not updated
    with pytest.raises(CheckpointError, match="weights sha256 .* does not match"):
        load_checkpoint(path, tiny_factory)
    torch.save({"state_dict": {}}, tmp_path / "lightning.ckpt")
    with pytest.raises(CheckpointError, match="format 'None' is not 'betop-checkpoint-v1'"):
        load_checkpoint(tmp_path / "lightning.ckpt", tiny_factory)
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="junk.pt cannot be read"):
        load_checkpoint(tmp_path / "junk.pt", tiny_factory)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "absent.pt", tiny_factory)


def test_expected_config_and_unbuildable_config(tmp_path):
    _, path = _saved(tmp_path)
    with pytest.raises(CheckpointError, match="model config differs: .'hidden: checkpoint 16 vs expected 32'."):
        load_checkpoint(path, tiny_factory, expected_model_config={**TINY_CONFIG, "hidden": 32})
    _rewrite(path, lambda p: p["model_config"].pop("hidden"))
    with pytest.raises(CheckpointError, match="cannot build the model from its config"):
        load_checkpoint(path, tiny_factory)


def test_model_card_lists_command_data_duration_hardware_metrics(tmp_path):
    _, path = _saved(tmp_path)
    card = write_model_card(path)
    assert card == model_card_path(path) == tmp_path / "best.md"
    text = card.read_text()
    for needle in (TRAINING["command"], "| num_samples | 120 |", "| duration_s | 12.5000 |", "| hardware | 2 CPUs |",
                   "| val/ego_minADE | 0.7500 |", read_checkpoint(path)["weights_sha256"], '"num_modes": 3'):
        assert needle in text
