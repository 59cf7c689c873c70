"""Checkpoint format: exact round trip, strict load errors naming the difference, model card."""

from __future__ import annotations

import pytest
import torch
from training_fixtures import TINY_CONFIG, TinyPlanner, tiny_factory

from betop_planner.model.checkpoint import (
    CheckpointError,
    load_checkpoint,
    model_card_path,
    model_config_sha256,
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


def _rewrite(path, edit, rehash_config=True):
    payload = read_checkpoint(path)
    edit(payload)
    payload["weights_sha256"] = weights_sha256(payload["state_dict"])
    if rehash_config and "model_config_sha256" in payload:  # a deliberate rewrite, digests kept consistent
        payload["model_config_sha256"] = model_config_sha256(payload["model_config"])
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
    with pytest.raises(CheckpointError, match="junk.pt is a text file, not a torch checkpoint"):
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
    for needle in (
        TRAINING["command"],
        "| num_samples | 120 |",
        "| duration_s | 12.5000 |",
        "| hardware | 2 CPUs |",
        "| val/ego_minADE | 0.7500 |",
        read_checkpoint(path)["weights_sha256"],
        '"num_modes": 3',
    ):
        assert needle in text


# ------------------------------------------------------------------ integrity covers what changes behaviour
def test_an_edited_model_config_is_refused(tmp_path):
    _, path = _saved(tmp_path)
    assert read_checkpoint(path)["model_config_sha256"] == model_config_sha256(TINY_CONFIG)
    _rewrite(path, lambda p: p["model_config"].update(velocity_prior=True), rehash_config=False)
    with pytest.raises(CheckpointError, match="model config does not match its recorded sha256"):
        load_checkpoint(path, tiny_factory)


def test_a_checkpoint_without_a_config_digest_is_checked_against_its_card(tmp_path):
    """Checkpoints written before the config digest existed (the default of 0.1.0-0.5.0 was one)
    still load; their model card's config is what an edited config is caught against."""
    _, path = _saved(tmp_path)
    write_model_card(path)
    _rewrite(path, lambda p: p.pop("model_config_sha256"))  # as written before the digest existed
    payload = read_checkpoint(path)
    assert "model_config_sha256" not in payload
    load_checkpoint(path, tiny_factory)
    _rewrite(path, lambda p: p["model_config"].update(velocity_prior=True))
    with pytest.raises(CheckpointError, match=r"differs from its model card .*'velocity_prior'"):
        load_checkpoint(path, tiny_factory)


def test_a_card_recording_other_weights_is_refused(tmp_path):
    _, path = _saved(tmp_path)
    card = write_model_card(path)
    load_checkpoint(path, tiny_factory)
    text = card.read_text()
    sha = read_checkpoint(path)["weights_sha256"]
    card.write_text(text.replace(sha, "0" * 64))
    with pytest.raises(CheckpointError, match="records weights sha256 0000000000000000"):
        load_checkpoint(path, tiny_factory)


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", r"is empty \(0 bytes\)"),
        (b"this is a text file\n" * 5, "is a text file, not a torch checkpoint"),
        (bytes(range(256)) * 16, "is not a torch checkpoint"),
    ],
)
def test_foreign_files_get_a_clear_message_that_never_advises_unsafe_loading(tmp_path, content, message):
    path = tmp_path / "bad.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=message) as raised:
        read_checkpoint(path)
    assert "weights_only" not in str(raised.value) and raised.value.__cause__ is None


class _Arbitrary:
    """An object the safe loader must refuse."""


def test_a_pickle_with_arbitrary_objects_is_refused_without_unsafe_advice(tmp_path):
    path = tmp_path / "objects.pt"
    torch.save({"format": "betop-checkpoint-v1", "x": _Arbitrary()}, path)
    with pytest.raises(CheckpointError, match="holds objects other than tensors") as raised:
        read_checkpoint(path)
    assert "weights_only" not in str(raised.value)
    path.write_bytes(path.read_bytes()[:200])  # truncated zip archive
    with pytest.raises(CheckpointError, match="damaged or truncated") as raised:
        read_checkpoint(path)
    assert "weights_only" not in str(raised.value)


def test_a_payload_without_weights_is_a_checkpoint_error(tmp_path):
    path = tmp_path / "no_weights.pt"
    torch.save({"format": "betop-checkpoint-v1"}, path)
    with pytest.raises(CheckpointError, match="no state_dict"):
        read_checkpoint(path)
