"""The shipped checkpoint format and its model card.

A checkpoint is one ``torch.save`` file holding only plain data (loadable with
``weights_only=True``)::

    format               "betop-checkpoint-v1"
    state_dict           parameter / buffer name -> tensor (CPU)
    weights_sha256       sha256 over (name, dtype, shape, bytes) of every tensor, sorted by name
    model_config         the model's config as a dict (e.g. ``dataclasses.asdict(ModelConfig)``)
    model_config_sha256  sha256 of that dict's canonical JSON, as stored (checkpoints written
                         before it existed have none; their model card stands in, see below)
    feature_spec_version the feature spec the model was trained on
    data_summary         what it was trained on (cache hash, sample counts, ...)
    metrics              validation metrics of this checkpoint
    training             free-form facts (epoch, step, command, duration, hardware)

Loading is strict: the spec version must match, the weights hash must match, the config digest
must match the stored config (the dict as stored, not one with later defaults filled in), and the
model built from ``model_config`` must have exactly the checkpoint's keys and shapes; any
difference is a :class:`CheckpointError` that lists it, never a partial load. When a model card
lies next to the checkpoint, :func:`load_checkpoint` also checks that it describes these weights
(its recorded weights sha256) and, for a checkpoint without a config digest, this config (the
card's JSON block): everything that changes behaviour is covered. A file that is empty, text,
random bytes or holds objects other than plain data gets a message saying which, never advice to
load it less safely. Writes go through a temporary file
and ``os.replace``. The model card is a markdown file next to the checkpoint (``<name>.md``).
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional

import torch
from torch import nn

from betop_planner.common.io import atomic_write_bytes
from betop_planner.features.spec import FEATURE_SPEC_VERSION

CHECKPOINT_FORMAT = "betop-checkpoint-v1"
_ZIP_MAGIC = b"PK\x03\x04"  # torch.save's (zip) format; anything else is not one of our checkpoints
_MAX_LISTED = 8  # differences named in one error message

ModelFactory = Callable[[Dict[str, object]], nn.Module]


class CheckpointError(ValueError):
    """A checkpoint cannot be loaded as asked; the message names the file and the difference."""


@dataclass(frozen=True)
class LoadedCheckpoint:
    """A strictly loaded checkpoint.

    :param model: the model, weights loaded, in eval mode.
    :param model_config: the config dict it was built from.
    :param feature_spec_version: spec version it was trained on.
    :param data_summary: training-data summary.
    :param metrics: validation metrics.
    :param training: free-form training facts.
    :param weights_sha256: verified hash of the weights.
    """

    model: nn.Module
    model_config: Dict[str, object]
    feature_spec_version: str
    data_summary: Dict[str, object]
    metrics: Dict[str, float]
    training: Dict[str, object]
    weights_sha256: str


def weights_sha256(state_dict: Mapping[str, torch.Tensor]) -> str:
    """Hash of a state dict that does not depend on pickling details.

    :param state_dict: name -> tensor.
    :return: hex sha256 over (name, dtype, shape, raw bytes) in sorted name order.
    """
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().to("cpu").contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _plain(value: object) -> Any:
    """JSON round trip: keeps the payload loadable with ``weights_only=True``."""
    return json.loads(json.dumps(value, default=str))


def model_config_sha256(model_config: Mapping[str, object]) -> str:
    """:param model_config: a config dict as stored in a checkpoint. :return: hex sha256 of its canonical JSON."""
    text = json.dumps(_plain(dict(model_config)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def save_checkpoint(
    path: Path,
    model: nn.Module,
    model_config: Mapping[str, object],
    data_summary: Mapping[str, object],
    metrics: Optional[Mapping[str, float]] = None,
    training: Optional[Mapping[str, object]] = None,
    feature_spec_version: str = FEATURE_SPEC_VERSION,
) -> Path:
    """Write a checkpoint atomically.

    :param path: destination file (parent created).
    :param model: the model whose ``state_dict`` is saved.
    :param model_config: its config as a dict.
    :param data_summary: training-data summary.
    :param metrics: validation metrics.
    :param training: free-form facts (epoch, command, duration, hardware).
    :param feature_spec_version: spec version of the training features.
    :return: the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "state_dict": state,
        "weights_sha256": weights_sha256(state),
        "model_config": _plain(dict(model_config)),
        "model_config_sha256": model_config_sha256(model_config),
        "feature_spec_version": str(feature_spec_version),
        "data_summary": _plain(dict(data_summary)),
        "metrics": {str(k): float(v) for k, v in (metrics or {}).items()},
        "training": _plain(dict(training or {})),
    }
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def describe_mismatch(expected: Mapping[str, torch.Tensor], found: Mapping[str, torch.Tensor]) -> List[str]:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    shapes = [
        f"{k}: checkpoint {tuple(found[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in sorted(set(expected) & set(found))
        if tuple(expected[k].shape) != tuple(found[k].shape)
    ]
    problems: List[str] = []
    if missing:
        problems.append(f"missing keys ({len(missing)}): {missing[:_MAX_LISTED]}")
    if unexpected:
        problems.append(f"unexpected keys ({len(unexpected)}): {unexpected[:_MAX_LISTED]}")
    if shapes:
        problems.append(f"shape mismatches ({len(shapes)}): {shapes[:_MAX_LISTED]}")
    return problems


def read_checkpoint(path: Path) -> Dict[str, Any]:
    """Read a checkpoint's payload without building a model (verifies format and weights hash).

    :param path: checkpoint file.
    :return: the payload dict (values as loaded: only the format and the weights are checked).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    _check_container(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # torch's own message suggests turning the safe loader off: never pass that on
        raise CheckpointError(
            f"checkpoint {path} holds objects other than tensors and plain data; it is not a betop checkpoint "
            f"and is not loaded (only files written by save_checkpoint are)"
        ) from None
    except Exception as exc:  # torch raises several types for damaged / foreign files
        raise CheckpointError(f"checkpoint {path} cannot be read as a torch checkpoint (damaged or truncated: {type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"checkpoint {path}: format '{found}' is not '{CHECKPOINT_FORMAT}'")
    if not isinstance(payload.get("state_dict"), dict):
        raise CheckpointError(f"checkpoint {path} has no state_dict (weights) mapping")
    digest = weights_sha256(payload["state_dict"])
    if digest != payload.get("weights_sha256"):
        raise CheckpointError(
            f"checkpoint {path}: weights sha256 {digest[:16]}... does not match the recorded "
            f"{str(payload.get('weights_sha256'))[:16]}... (file damaged or edited)"
        )
    recorded = payload.get("model_config_sha256")
    if recorded is not None and recorded != model_config_sha256(payload.get("model_config", {})):
        raise CheckpointError(f"checkpoint {path}: model config does not match its recorded sha256 {str(recorded)[:16]}... (config edited)")
    return payload


def _check_container(path: Path) -> None:
    """Name what a file is when it is not a torch zip archive (empty, text, other bytes)."""
    with open(path, "rb") as f:
        head = f.read(512)
    if not head:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes)")
    if head.startswith(_ZIP_MAGIC):
        return
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is not None and all(c.isprintable() or c.isspace() for c in text):
        raise CheckpointError(f"checkpoint {path} is a text file, not a torch checkpoint (starts {text[:40]!r})")
    raise CheckpointError(f"checkpoint {path} is not a torch checkpoint (no zip archive header: damaged or another format)")


def verify_model_card(path: Path, payload: Mapping[str, Any]) -> None:
    """Check that the model card next to a checkpoint describes it (no card: nothing to check).

    The card records the weights' sha256 and the model config; a card whose sha256 differs
    describes other weights, and for a checkpoint written before configs carried a digest the card's
    config is what an edited config is caught against.

    :param path: checkpoint file.
    :param payload: its verified payload.
    """
    card = model_card_path(path)
    if not card.is_file():
        return
    text = card.read_text(encoding="utf-8", errors="replace")
    found = re.search(r"weights sha256 `([0-9a-f]{64})`", text)
    if found is None:
        raise CheckpointError(f"model card {card} records no weights sha256; rewrite it with write_model_card")
    if found.group(1) != payload["weights_sha256"]:
        raise CheckpointError(
            f"model card {card} records weights sha256 {found.group(1)[:16]}..., the checkpoint holds "
            f"{str(payload['weights_sha256'])[:16]}... (card or checkpoint replaced)"
        )
    if payload.get("model_config_sha256") is None:
        block = re.search(r"## Model config\s+```json\n(.*?)\n```", text, re.S)
        if block is None:
            raise CheckpointError(f"checkpoint {path} has no config digest and its model card {card} no config to check it against")
        card_config = json.loads(block.group(1))
        stored = _plain(dict(payload.get("model_config", {})))
        diffs = sorted(k for k in set(card_config) | set(stored) if card_config.get(k, "<absent>") != stored.get(k, "<absent>"))
        if diffs:
            raise CheckpointError(f"checkpoint {path}: model config differs from its model card {card.name} in {diffs[:_MAX_LISTED]} (config edited)")


def load_checkpoint(
    path: Path,
    model_factory: ModelFactory,
    expected_spec_version: str = FEATURE_SPEC_VERSION,
    expected_model_config: Optional[Mapping[str, object]] = None,
) -> LoadedCheckpoint:
    """Load a checkpoint strictly.

    :param path: checkpoint file.
    :param model_factory: model config dict -> freshly built model.
    :param expected_spec_version: the feature spec the caller will feed the model.
    :param expected_model_config: if given, the config the caller expects; every differing field is named.
    :return: the loaded model and its metadata.
    """
    path = Path(path)
    payload = read_checkpoint(path)
    verify_model_card(path, payload)
    version = payload.get("feature_spec_version")
    if version != expected_spec_version:
        raise CheckpointError(f"checkpoint {path}: trained on feature spec '{version}', this code builds '{expected_spec_version}'")
    config = dict(payload["model_config"])
    if expected_model_config is not None:
        expected = dict(expected_model_config)
        diffs = [
            f"{k}: checkpoint {config.get(k, '<absent>')!r} vs expected {expected.get(k, '<absent>')!r}"
            for k in sorted(set(config) | set(expected))
            if config.get(k, "<absent>") != expected.get(k, "<absent>")
        ]
        if diffs:
            raise CheckpointError(f"checkpoint {path}: model config differs: {diffs[:_MAX_LISTED]}")
    try:
        model = model_factory(config)
    except Exception as exc:
        raise CheckpointError(f"checkpoint {path}: cannot build the model from its config {config}: {exc}") from exc
    state = payload["state_dict"]
    problems = describe_mismatch(model.state_dict(), state)
    if problems:
        raise CheckpointError(f"checkpoint {path} does not fit the model built from its config: " + "; ".join(problems))
    model.load_state_dict(state, strict=True)
    model.eval()
    return LoadedCheckpoint(
        model=model,
        model_config=config,
        feature_spec_version=str(version),
        data_summary=dict(payload.get("data_summary", {})),
        metrics=dict(payload.get("metrics", {})),
        training=dict(payload.get("training", {})),
        weights_sha256=str(payload["weights_sha256"]),
    )


DEFAULT_CARD_TITLE = "BeTopNet planning checkpoint"


def model_card_path(checkpoint: Path) -> Path:
    """:param checkpoint: checkpoint file. :return: its model card's path (same stem, ``.md``)."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.stem + ".md")


def _table(rows: Mapping[str, object]) -> str:
    lines = ["| key | value |", "| --- | --- |"]
    for k, v in rows.items():
        text = f"{v:.4f}" if isinstance(v, float) else str(v)
        lines.append(f"| {k} | {text} |")
    return "\n".join(lines)


def write_model_card(
    checkpoint: Path,
    title: Optional[str] = None,
    extra_sections: Optional[Mapping[str, Mapping[str, object]]] = None,
) -> Path:
    """Write the markdown model card next to a checkpoint, from the checkpoint's own payload.

    :param checkpoint: checkpoint file (read and verified).
    :param title: heading; None keeps an existing card's (default "BeTopNet planning checkpoint").
    :param extra_sections: heading -> key/value table added after the validation metrics (e.g. test
        metrics); sections of an existing card of the same weights are kept unless given again.
    :return: the card's path.
    """
    checkpoint = Path(checkpoint)
    payload = read_checkpoint(checkpoint)
    training = dict(payload.get("training", {}))
    if title is None:
        card = model_card_path(checkpoint)
        first = card.read_text().splitlines()[0] if card.exists() else ""
        title = first[2:].strip() if first.startswith("# ") else DEFAULT_CARD_TITLE
    n_params = sum(int(t.numel()) for t in payload["state_dict"].values())
    sections = [
        f"# {title}",
        "",
        f"Checkpoint: `{checkpoint.name}` (format `{payload['format']}`), weights sha256 `{payload['weights_sha256']}`, "
        f"{n_params:,} parameters, feature spec `{payload['feature_spec_version']}`.",
        "",
        "## Training command",
        "",
        f"```\n{training.get('command', '(not recorded)')}\n```",
        "",
        "## Training data",
        "",
        _table(payload.get("data_summary", {})),
        "",
        "## Training run",
        "",
        _table({k: v for k, v in training.items() if k != "command"}),
        "",
        "## Validation metrics",
        "",
        _table(payload.get("metrics", {})) if payload.get("metrics") else "(none recorded)",
        "",
    ]
    for heading, body in _extra_sections(model_card_path(checkpoint), extra_sections, payload["weights_sha256"]).items():
        sections += [f"## {heading}", "", body, ""]
    sections += [
        "## Model config",
        "",
        f"```json\n{json.dumps(payload['model_config'], indent=1, sort_keys=True)}\n```",
        "",
    ]
    path = model_card_path(checkpoint)
    atomic_write_bytes(path, "\n".join(sections).encode())
    return path


_EXTRA_MARK = "<!-- extra section -->"


def _extra_sections(card: Path, new: Optional[Mapping[str, Mapping[str, object]]], weights_sha256: str) -> Dict[str, str]:
    """Sections a card keeps across rewrites (marked), updated with ``new``: heading -> markdown body.

    An existing card written for other weights (another sha256, e.g. a retrained model copied over
    the old file) keeps nothing: its test metrics describe a different model."""
    kept: Dict[str, str] = {}
    text = card.read_text() if card.exists() else ""
    if f"weights sha256 `{weights_sha256}`" in text:
        for block in text.split("\n## ")[1:]:
            heading, _, body = block.partition("\n")
            if body.lstrip().startswith(_EXTRA_MARK):
                kept[heading.strip()] = body.strip()
    for heading, rows in (new or {}).items():
        kept[str(heading)] = f"{_EXTRA_MARK}\n\n{_table(rows)}"
    return kept
