"""Random feature batches that follow ``betop_planner/features/spec.py`` exactly (model / loss tests)."""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np
import torch

from betop_planner.common.state import TrafficLightStatus
from betop_planner.features.spec import AgentCategory, PolylineType

#: the small BeTopNet the planner tests drive (ModelConfig fields): one layer each, 16 wide, top-4 attention
TINY_PLANNER_MODEL = dict(
    d_model=16,
    num_heads=2,
    ffn_dim=32,
    num_encoder_layers=1,
    num_decoder_layers=1,
    map_hidden_dim=16,
    topo_hidden_dim=16,
    topo_top_k=4,
    pos_frequencies=4,
    dropout=0.0,
)
#: the smallest BeTopNet the tests build (ModelConfig fields)
TINY_MODEL = dict(d_model=16, num_heads=2, ffn_dim=32, num_encoder_layers=1, num_decoder_layers=1, map_hidden_dim=8, topo_hidden_dim=8, dropout=0.0)


def random_batch(
    batch_size: int,
    num_agents: int = 9,
    num_polylines: int = 12,
    seed: int = 0,
    num_history: int = 21,
    num_future: int = 80,
    points_per_polyline: int = 20,
    valid_agents: Optional[int] = None,
    valid_polylines: Optional[int] = None,
) -> Dict[str, torch.Tensor]:
    """A batch with the spec's keys; sample b has its first ``valid_*`` slots filled (varied per sample).

    :param batch_size: B.
    :param num_agents: A slots (ego included).
    :param num_polylines: P slots (may be 0).
    :param seed: RNG seed.
    :param num_history: H.
    :param num_future: F.
    :param points_per_polyline: Q.
    :param valid_agents: valid agent slots per sample (default: random in [1, A], sample 0 full).
    :param valid_polylines: valid polyline slots per sample (default: random in [0, P], sample 0 full).
    :return: dict of torch tensors with a leading B.
    """
    rng = np.random.default_rng(seed)
    b, a, p, h, f, q = batch_size, num_agents, num_polylines, num_history, num_future, points_per_polyline

    def counts(total: int, fixed: Optional[int], low: int) -> np.ndarray:
        if fixed is not None:
            return np.full(b, fixed)
        c = rng.integers(low, total + 1, size=b) if total >= low else np.full(b, total)
        c[0] = total
        return c

    n_agents = counts(a, valid_agents, 1)
    n_polys = counts(p, valid_polylines, 0)
    agent_mask = np.arange(a)[None] < n_agents[:, None]  # [B, A]

    # Constant-velocity-ish agents so that history, future and headings are consistent.
    start = rng.uniform(-40, 40, size=(b, a, 2))
    start[:, 0] = 0.0
    heading = rng.uniform(-np.pi, np.pi, size=(b, a))
    heading[:, 0] = 0.0
    speed = rng.uniform(0.0, 12.0, size=(b, a))
    t_hist = (np.arange(h) - (h - 1)) * 0.1
    t_fut = (np.arange(f) + 1) * 0.1
    vel = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]  # [B, A, 2]
    hist_xy = start[:, :, None] + vel[:, :, None] * t_hist[None, None, :, None]
    fut_xy = start[:, :, None] + vel[:, :, None] * t_fut[None, None, :, None]
    size = np.stack([rng.uniform(3.5, 5.5, size=(b, a)), rng.uniform(1.6, 2.2, size=(b, a))], -1)
    history = np.concatenate(
        [
            hist_xy,
            np.broadcast_to(np.cos(heading)[..., None, None], (b, a, h, 1)),
            np.broadcast_to(np.sin(heading)[..., None, None], (b, a, h, 1)),
            np.broadcast_to(vel[:, :, None], (b, a, h, 2)),
            np.broadcast_to(size[:, :, None], (b, a, h, 2)),
        ],
        -1,
    )
    hist_mask = agent_mask[..., None] & (rng.uniform(size=(b, a, h)) > 0.1)
    hist_mask[:, :, -1] = agent_mask
    hist_mask[:, 0, :-1] = False  # ego: present state only
    history = history * hist_mask[..., None]

    fut_mask = agent_mask[..., None] & np.ones((b, a, f), dtype=bool)
    fut_mask[:, :, f - rng.integers(0, 20) :] &= rng.uniform(size=(b, a, 1)) > 0.5  # some truncated futures
    future = np.concatenate([fut_xy, np.broadcast_to(heading[..., None, None], (b, a, f, 1))], -1) * fut_mask[..., None]

    agent_type = rng.integers(0, AgentCategory.STATIC + 1, size=(b, a))
    agent_type[:, 0] = AgentCategory.EGO
    agent_type = agent_type * agent_mask

    map_mask = np.arange(p)[None] < n_polys[:, None]  # [B, P]
    origin = rng.uniform(-60, 60, size=(b, p, 2))
    direction = rng.uniform(-np.pi, np.pi, size=(b, p))
    steps = np.arange(q) * 1.0
    unit = np.stack([np.cos(direction), np.sin(direction)], -1)  # [B, P, 2]
    pts_xy = origin[:, :, None] + unit[:, :, None] * steps[None, None, :, None]
    points = np.concatenate(
        [
            pts_xy,
            np.broadcast_to(np.cos(direction)[..., None, None], (b, p, q, 1)),
            np.broadcast_to(np.sin(direction)[..., None, None], (b, p, q, 1)),
        ],
        -1,
    )
    n_points = rng.integers(2, q + 1, size=(b, p))
    points_mask = (np.arange(q)[None, None] < n_points[..., None]) & map_mask[..., None]
    points = points * points_mask[..., None]

    topo_agent = (rng.uniform(size=(b, a, a)) > 0.7) & agent_mask[:, :, None] & agent_mask[:, None, :]
    topo_map = (rng.uniform(size=(b, a, p)) > 0.8) & agent_mask[:, :, None] & map_mask[:, None, :]
    has_limit = (rng.uniform(size=(b, p)) > 0.5) & map_mask

    batch = {
        "agent_history": torch.tensor(history, dtype=torch.float32),
        "agent_history_mask": torch.tensor(hist_mask),
        "agent_type": torch.tensor(agent_type, dtype=torch.int64),
        "agent_mask": torch.tensor(agent_mask),
        "map_points": torch.tensor(points, dtype=torch.float32),
        "map_points_mask": torch.tensor(points_mask),
        "map_mask": torch.tensor(map_mask),
        "map_type": torch.tensor(rng.integers(0, len(PolylineType), size=(b, p)) * map_mask, dtype=torch.int64),
        "map_on_route": torch.tensor((rng.uniform(size=(b, p)) > 0.5) & map_mask),
        "map_traffic_light": torch.tensor(
            np.where(map_mask, rng.integers(0, len(TrafficLightStatus), size=(b, p)), int(TrafficLightStatus.UNKNOWN)),
            dtype=torch.int64,
        ),
        "map_speed_limit": torch.tensor(np.where(has_limit, rng.uniform(5, 25, size=(b, p)), 0.0), dtype=torch.float32),
        "map_has_speed_limit": torch.tensor(has_limit),
        "agent_future": torch.tensor(future, dtype=torch.float32),
        "agent_future_mask": torch.tensor(fut_mask),
        "topo_agent": torch.tensor(topo_agent, dtype=torch.float32),
        "topo_map": torch.tensor(topo_map, dtype=torch.float32),
        "ego_pose": torch.tensor(rng.uniform(-100, 100, size=(b, 3)), dtype=torch.float32),
    }
    return batch


def pad_batch(batch: Dict[str, torch.Tensor], extra_agents: int, extra_polylines: int) -> Dict[str, torch.Tensor]:
    """Append fully padded agent / polyline slots filled with garbage values (masks False).

    :param batch: a feature batch.
    :param extra_agents: agent slots to append.
    :param extra_polylines: polyline slots to append.
    :return: new batch; valid content unchanged.
    """
    gen = torch.Generator().manual_seed(123)
    out = {}
    for key, value in batch.items():
        v = value
        agent_axes = {
            "agent_history": [1],
            "agent_history_mask": [1],
            "agent_type": [1],
            "agent_mask": [1],
            "agent_future": [1],
            "agent_future_mask": [1],
            "topo_agent": [1, 2],
            "topo_map": [1],
        }
        map_axes = {
            "map_points": [1],
            "map_points_mask": [1],
            "map_mask": [1],
            "map_type": [1],
            "map_on_route": [1],
            "map_traffic_light": [1],
            "map_speed_limit": [1],
            "map_has_speed_limit": [1],
            "topo_map": [2],
        }
        for axes, extra in ((agent_axes.get(key, []), extra_agents), (map_axes.get(key, []), extra_polylines)):
            for axis in axes:
                shape = list(v.shape)
                shape[axis] = extra
                if v.dtype == torch.bool:
                    # Point / step masks of padded slots may even be True: the slot mask must win.
                    fill = torch.zeros(shape, dtype=torch.bool)
                elif v.is_floating_point():
                    fill = torch.randn(shape, generator=gen) * 30.0
                else:
                    fill = torch.randint(0, 3, shape, generator=gen)
                v = torch.cat([v, fill], dim=axis)
        out[key] = v
    return out


class HeadingPathNet(torch.nn.Module):
    """Wraps a model: mode m of every agent drives along its present heading at ``factors[m]`` x its speed.

    The speed is clamped to at least 1 m/s (a parked agent moves too); a negative factor drives
    backwards. Ego-frame poses, as the network's own.

    :param model: the wrapped BeTopNet.
    :param factors: [M] speed factor of each mode.
    :param logits: [M] mode logits for every agent (None: the model's own).
    """

    def __init__(self, model: torch.nn.Module, factors, logits=None) -> None:
        super().__init__()
        self.model = model
        self.config = model.config
        self.factors = torch.as_tensor(factors, dtype=torch.float64)
        self.logits = None if logits is None else torch.as_tensor(logits)

    def forward(self, batch, all_layers=False, num_decoded_agents=None):
        out = dict(self.model(batch, all_layers=all_layers))
        present = batch["agent_history"][:, :, -1].double()  # [B, A, 8]
        xy, cs, vel = present[..., 0:2], present[..., 2:4], present[..., 4:6]
        speed = vel.norm(dim=-1, keepdim=True).clamp(min=1.0)  # [B, A, 1]
        t = 0.1 * torch.arange(1, self.config.num_future + 1, dtype=torch.float64)  # [F]
        travel = self.factors[:, None] * t[None, :]  # [M, F]
        traj = out["agent_traj"].double().clone()  # [B, A, M, F, 6]
        traj[..., 0:2] = xy[:, :, None, None] + (cs * speed)[:, :, None, None] * travel[None, None, :, :, None]
        traj[..., 5] = torch.atan2(cs[..., 1], cs[..., 0])[:, :, None, None]
        out["agent_traj"] = traj
        if self.logits is not None:
            out["agent_logits"] = self.logits.to(out["agent_logits"].dtype).expand_as(out["agent_logits"]).clone()
        return out
