"""Stack samples into a torch batch, trimming the agent and polyline axes to what the batch uses.

The map encoder dominates the model's cost, so a batch is padded to its own largest polyline
count, not to the spec's cap; the agent axis is trimmed the same way. A slot is kept when any
sample of the batch holds something there (the builder packs valid slots first, but the trim uses
the last occupied slot, so it is correct for any packing). At least one slot survives on each
axis so no tensor has a zero-length token axis.
"""

from __future__ import annotations

from typing import Dict, Mapping, Sequence

import numpy as np
import torch

# keys whose leading axis (after the sample) is the agent axis A, or the polyline axis P
AGENT_AXIS_KEYS = ("agent_history", "agent_history_mask", "agent_type", "agent_mask", "agent_future", "agent_future_mask")
POLYLINE_AXIS_KEYS = (
    "map_points",
    "map_points_mask",
    "map_mask",
    "map_type",
    "map_on_route",
    "map_traffic_light",
    "map_speed_limit",
    "map_has_speed_limit",
)
# world coordinates reach 1e5..1e6 m in nuPlan, where float32 resolves only centimetres
FLOAT64_KEYS = ("ego_pose",)


class CollateError(ValueError):
    """Samples of a batch disagree in keys or shapes."""


def _last_used(mask: np.ndarray) -> int:
    """:param mask: [B, N] bool. :return: one past the last slot any sample uses (>= 1)."""
    used = np.nonzero(mask.any(0))[0]
    return max(1, int(used[-1]) + 1 if len(used) else 1)


def _to_tensor(name: str, value: np.ndarray) -> torch.Tensor:
    if value.dtype == np.bool_:
        return torch.from_numpy(np.ascontiguousarray(value))
    if np.issubdtype(value.dtype, np.integer):
        return torch.from_numpy(np.ascontiguousarray(value, dtype=np.int64))
    if np.issubdtype(value.dtype, np.floating):
        dtype = np.float64 if name in FLOAT64_KEYS else np.float32
        return torch.from_numpy(np.ascontiguousarray(value, dtype=dtype))
    raise CollateError(f"key '{name}' has unsupported dtype {value.dtype}")


def collate_samples(samples: Sequence[Mapping[str, np.ndarray]]) -> Dict[str, torch.Tensor]:
    """Stack samples (dicts of numpy arrays from the feature builder) into a batch.

    :param samples: one or more samples with identical keys and shapes.
    :return: key -> tensor with a leading batch axis; the agent axis (A, both axes of
        ``topo_agent``) is cut to the batch's last occupied agent slot and the polyline axis P
        (also ``topo_map``'s second axis) to its last occupied polyline slot. Floats become
        float32 (``ego_pose`` stays float64), bools bool, integers int64.
    """
    if not samples:
        raise CollateError("cannot collate an empty list of samples")
    keys = list(samples[0].keys())
    for i, s in enumerate(samples[1:], 1):
        if set(s.keys()) != set(keys):
            raise CollateError(f"sample {i} has keys {sorted(s.keys())}, sample 0 has {sorted(keys)}")
    stacked: Dict[str, np.ndarray] = {}
    for key in keys:
        arrays = [np.asarray(s[key]) for s in samples]
        shapes = {a.shape for a in arrays}
        if len(shapes) != 1:
            raise CollateError(f"key '{key}' has differing shapes across samples: {sorted(shapes)}")
        stacked[key] = np.stack(arrays)

    a_keep = _last_used(stacked["agent_mask"]) if "agent_mask" in stacked else None
    p_keep = _last_used(stacked["map_mask"]) if "map_mask" in stacked else None
    out: Dict[str, torch.Tensor] = {}
    for key, value in stacked.items():
        if a_keep is not None and key in AGENT_AXIS_KEYS:
            value = value[:, :a_keep]
        if p_keep is not None and key in POLYLINE_AXIS_KEYS:
            value = value[:, :p_keep]
        if key == "topo_agent" and a_keep is not None:
            value = value[:, :a_keep, :a_keep]
        if key == "topo_map":
            value = value[:, : (a_keep if a_keep is not None else value.shape[1])]
            value = value[:, :, : (p_keep if p_keep is not None else value.shape[2])]
        out[key] = _to_tensor(key, value)
    return out
