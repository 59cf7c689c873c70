"""Scene encoder: per-agent history encoder, PointNet polyline encoder and a Transformer over both.

Every padded element is dropped before the expensive work: the point MLPs run on valid points
only, and the Transformer runs on the valid tokens of each sample, packed to the batch's largest
valid count. Padded tokens come out as exact zeros, so adding padding changes no output.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Tuple, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from betop_planner.model.config import ModelConfig

# Positions are in metres in the ego frame; dividing by this keeps MLP inputs O(1).
POSITION_NORMALISER = 50.0
# Speeds [m/s] are divided by this before the history MLP.
SPEED_NORMALISER = 10.0
# Agent extent [m] is divided by this before the history MLP.
EXTENT_NORMALISER = 5.0


class InputError(ValueError):
    """A batch tensor has the wrong shape, dtype or content."""


def masked_max(values: Tensor, mask: Tensor, dim: int) -> Tensor:
    """Max-pool over ``dim`` ignoring masked entries; all-masked slices give zeros.

    :param values: [..., N, C] values (``dim`` indexes N).
    :param mask: [..., N] bool, True where valid.
    :param dim: axis of N in ``values``.
    :return: values with ``dim`` reduced.
    """
    neg = torch.finfo(values.dtype).min
    filled = values.masked_fill(~mask.unsqueeze(-1), neg)
    pooled = filled.amax(dim=dim)
    any_valid = mask.any(dim=dim).unsqueeze(-1)
    return torch.where(any_valid, pooled, torch.zeros_like(pooled))


class PoseEncoding(nn.Module):
    """Fourier encoding of a token's pose (x, y, cos h, sin h) projected to D.

    :param config: model sizes (``pos_frequencies``, ``pos_scale``, ``d_model``).
    """

    frequencies: Tensor  # a buffer, registered in __init__

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        # Geometric frequencies from one period of pos_scale metres down to ~1 m.
        exponents = torch.linspace(0.0, math.log(config.pos_scale), config.pos_frequencies)
        self.register_buffer("frequencies", 2.0 * math.pi * torch.exp(exponents) / config.pos_scale)
        in_dim = 4 * config.pos_frequencies + 2
        self.proj = nn.Sequential(nn.Linear(in_dim, config.d_model), nn.ReLU(inplace=True), nn.Linear(config.d_model, config.d_model))

    def forward(self, pose: Tensor) -> Tensor:
        """:param pose: [..., 4] x, y, cos h, sin h.
        :return: [..., D] encoding."""
        xy = pose[..., :2, None] * self.frequencies  # [..., 2, F]
        fourier = torch.cat([xy.sin(), xy.cos()], dim=-1).flatten(-2)  # [..., 4F]
        return self.proj(torch.cat([fourier, pose[..., 2:4]], dim=-1))


class PointNetEncoder(nn.Module):
    """Two-stage PointNet (per-point MLP, pool, concat, MLP, pool) that runs on valid points only.

    :param in_dim: per-point input features.
    :param hidden_dim: per-point hidden size.
    :param out_dim: output size per set.
    """

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.stage1 = nn.Sequential(
            nn.Linear(in_dim, hidden_dim),
            nn.LayerNorm(hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, hidden_dim),
        )
        self.stage2 = nn.Sequential(nn.Linear(2 * hidden_dim, out_dim), nn.LayerNorm(out_dim), nn.ReLU(inplace=True))
        # Applied after the second pooling: per set, not per point (the map encoder's cost driver).
        self.post = nn.Linear(out_dim, out_dim)
        self.hidden_dim = hidden_dim
        self.out_dim = out_dim

    def forward(self, points: Tensor, mask: Tensor) -> Tensor:
        """:param points: [S, N, C] point features of S sets.
        :param mask: [S, N] bool valid points.
        :return: [S, out_dim]; sets with no valid point give zeros."""
        num_sets, num_points = mask.shape
        flat_idx = mask.reshape(-1).nonzero(as_tuple=True)[0]  # [V]
        set_idx = torch.div(flat_idx, num_points, rounding_mode="floor")  # [V]
        valid_points = points.reshape(num_sets * num_points, points.shape[-1]).index_select(0, flat_idx)  # [V, C]
        h = self.stage1(valid_points)  # [V, Hd]
        neg = torch.finfo(h.dtype).min
        pooled = h.new_full((num_sets, self.hidden_dim), neg).scatter_reduce(
            0, set_idx.unsqueeze(-1).expand_as(h), h, reduce="amax", include_self=True
        )  # [S, Hd]
        # stage2's first Linear on cat([h, pooled[set]]) is W_h h + (W_p pooled + b)[set]: the pooled
        # half is applied per set, not per point, which halves the per-point product (same weights).
        linear, norm, act = self.stage2
        linear = cast(nn.Linear, linear)  # stage2 starts with a Linear (a Sequential yields plain Modules)
        w_point, w_set = linear.weight[:, : self.hidden_dim], linear.weight[:, self.hidden_dim :]
        per_set = F.linear(pooled, w_set, linear.bias)  # [S, D]
        h2 = act(norm(torch.addmm(per_set.index_select(0, set_idx), h, w_point.t())))  # [V, D]
        out = h2.new_full((num_sets, self.out_dim), neg).scatter_reduce(
            0, set_idx.unsqueeze(-1).expand_as(h2), h2, reduce="amax", include_self=True
        )  # [S, D]
        has_point = mask.any(dim=1, keepdim=True)
        return torch.where(has_point, self.post(out.clamp(min=0.0)), torch.zeros_like(out))


class AgentHistoryEncoder(nn.Module):
    """Encodes each agent's 2 s history (ego: present state only) and its type to D.

    :param config: model sizes.
    """

    # x, y, cos, sin, vx, vy, length, width, step displacement (2), time fraction, is-present flag
    NUM_INPUTS = 12

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.pointnet = PointNetEncoder(self.NUM_INPUTS, config.d_model, config.d_model)
        self.type_embedding = nn.Embedding(config.num_agent_types, config.d_model)

    def forward(self, history: Tensor, history_mask: Tensor, agent_type: Tensor) -> Tensor:
        """:param history: [B, A, H, 8] agent states.
        :param history_mask: [B, A, H] bool.
        :param agent_type: [B, A] int64 AgentCategory.
        :return: [B, A, D] agent features (zeros-based for agents with no valid step)."""
        b, a, h, _ = history.shape
        xy = history[..., 0:2]
        prev_xy = torch.cat([xy[:, :, :1], xy[:, :, :-1]], dim=2)
        prev_valid = torch.cat([history_mask[:, :, :1], history_mask[:, :, :-1]], dim=2)
        # Displacement is only meaningful where both steps are observed.
        step = (xy - prev_xy) * (history_mask & prev_valid).unsqueeze(-1)
        time_fraction = torch.linspace(-1.0, 0.0, h, dtype=history.dtype, device=history.device)
        present = torch.zeros(h, dtype=history.dtype, device=history.device)
        present[-1] = 1.0
        inputs = torch.cat(
            [
                xy / POSITION_NORMALISER,
                history[..., 2:4],
                history[..., 4:6] / SPEED_NORMALISER,
                history[..., 6:8] / EXTENT_NORMALISER,
                step,
                time_fraction.expand(b, a, h).unsqueeze(-1),
                present.expand(b, a, h).unsqueeze(-1),
            ],
            dim=-1,
        )  # [B, A, H, 12]
        feats = self.pointnet(inputs.reshape(b * a, h, self.NUM_INPUTS), history_mask.reshape(b * a, h))
        feats = feats.reshape(b, a, -1)
        return feats + self.type_embedding(agent_type.clamp(min=0))


class PolylineEncoder(nn.Module):
    """Encodes map polylines (points + type, route, traffic light, speed limit) to D.

    :param config: model sizes.
    """

    # x, y, cos, sin, displacement to previous point (2)
    NUM_INPUTS = 6

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.pointnet = PointNetEncoder(self.NUM_INPUTS, config.map_hidden_dim, config.d_model)
        self.type_embedding = nn.Embedding(config.num_polyline_types, config.d_model)
        self.route_embedding = nn.Embedding(2, config.d_model)
        self.light_embedding = nn.Embedding(config.num_traffic_light_states, config.d_model)
        self.speed_limit = nn.Linear(2, config.d_model)
        self.speed_limit_scale = config.speed_limit_scale
        self.d_model = config.d_model

    def forward(self, batch: Dict[str, Tensor]) -> Tensor:
        """:param batch: the feature batch (``map_*`` keys).
        :return: [B, P, D] polyline features."""
        points = batch["map_points"]  # [B, P, Q, 4]
        b, p, q, _ = points.shape
        xy = points[..., 0:2]
        prev_xy = torch.cat([xy[:, :, :1], xy[:, :, :-1]], dim=2)
        inputs = torch.cat([xy / POSITION_NORMALISER, points[..., 2:4], xy - prev_xy], dim=-1)
        mask = batch["map_points_mask"] & batch["map_mask"].unsqueeze(-1)
        feats = self.pointnet(inputs.reshape(b * p, q, self.NUM_INPUTS), mask.reshape(b * p, q))
        feats = feats.reshape(b, p, self.d_model)
        has_limit = batch["map_has_speed_limit"].to(points.dtype)
        limit = torch.stack([batch["map_speed_limit"] * has_limit / self.speed_limit_scale, has_limit], -1)
        return (
            feats
            + self.type_embedding(batch["map_type"].clamp(min=0))
            + self.route_embedding(batch["map_on_route"].long())
            + self.light_embedding(batch["map_traffic_light"].clamp(min=0))
            + self.speed_limit(limit)
        )


def agent_present_pose(history: Tensor) -> Tensor:
    """:param history: [B, A, H, 8] agent states.
    :return: [B, A, 4] present x, y, cos h, sin h (the last history step)."""
    return history[:, :, -1, 0:4]


def polyline_pose(points: Tensor, mask: Tensor) -> Tensor:
    """Representative pose of each polyline: centroid of valid points, mean valid heading.

    :param points: [B, P, Q, 4] points.
    :param mask: [B, P, Q] bool valid points.
    :return: [B, P, 4] x, y, cos h, sin h (zeros for empty polylines).
    """
    w = mask.to(points.dtype).unsqueeze(-1)
    count = w.sum(dim=2).clamp(min=1.0)
    mean = (points * w).sum(dim=2) / count  # [B, P, 4]
    norm = mean[..., 2:4].norm(dim=-1, keepdim=True).clamp(min=1e-6)
    return torch.cat([mean[..., :2], mean[..., 2:4] / norm], dim=-1)


def pack_valid_tokens(mask: Tensor) -> Tuple[Tensor, Tensor]:
    """Indices that move each sample's valid tokens to the front, trimmed to the largest count.

    :param mask: [B, N] bool valid tokens.
    :return: (index [B, K] into N, valid [B, K] bool) with K = max valid count (>= 1).
    """
    n = mask.shape[1]
    positions = torch.arange(n, device=mask.device).expand_as(mask)
    # Valid tokens sort first, in their original order.
    keys = torch.where(mask, positions, positions + n)
    order = keys.argsort(dim=1)
    k = max(int(mask.sum(dim=1).max().item()), 1)
    index = order[:, :k]
    return index, mask.gather(1, index)


class EncoderLayer(nn.Module):
    """Pre-norm Transformer encoder layer on ``scaled_dot_product_attention`` with a key mask.

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.d_model
        self.num_heads = config.num_heads
        self.norm1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(
            nn.Linear(d, config.ffn_dim),
            nn.ReLU(inplace=True),
            nn.Dropout(config.dropout),
            nn.Linear(config.ffn_dim, d),
        )
        self.dropout = nn.Dropout(config.dropout)
        self.attn_dropout = config.dropout

    def forward(self, x: Tensor, valid: Optional[Tensor]) -> Tensor:
        """:param x: [B, N, D] tokens.
        :param valid: [B, N] bool valid keys, or None when every token is valid.
        :return: [B, N, D]."""
        b, n, d = x.shape
        h = self.num_heads
        q, k, v = self.qkv(self.norm1(x)).reshape(b, n, 3, h, d // h).permute(2, 0, 3, 1, 4)
        mask = None if valid is None else valid[:, None, None, :]
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.attn_dropout if self.training else 0.0)
        x = x + self.dropout(self.proj(att.transpose(1, 2).reshape(b, n, d)))
        return x + self.dropout(self.ffn(self.norm2(x)))


class SceneEncoder(nn.Module):
    """Agent and map tokens, pose encoding and a Transformer encoder over both.

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.agent_encoder = AgentHistoryEncoder(config)
        self.map_encoder = PolylineEncoder(config)
        self.pose_encoding = PoseEncoding(config)
        self.layers = nn.ModuleList([EncoderLayer(config) for _ in range(config.num_encoder_layers)])
        self.norm = nn.LayerNorm(config.d_model)

    def forward(self, batch: Dict[str, Tensor]) -> Dict[str, Tensor]:
        """:param batch: the feature batch (see ``features/spec.py``).
        :return: dict with ``agent_tokens`` [B, A, D], ``map_tokens`` [B, P, D], ``agent_valid``
            [B, A], ``map_valid`` [B, P], ``route_valid`` [B, P] (valid and on ego's route),
            ``agent_pose`` [B, A, 4], ``agent_velocity`` [B, A, 2] (present vx, vy; zeros where
            unobserved; padded tokens are zeros)."""
        # Masked entries may hold anything (even NaN): zero them so no product with a mask leaks.
        history = batch["agent_history"].masked_fill(~batch["agent_history_mask"].unsqueeze(-1), 0.0)
        points = batch["map_points"].masked_fill(~batch["map_points_mask"].unsqueeze(-1), 0.0)
        batch = dict(batch, agent_history=history, map_points=points)
        agent_valid = batch["agent_mask"] & batch["agent_history_mask"].any(dim=-1)
        map_valid = batch["map_mask"] & batch["map_points_mask"].any(dim=-1)
        num_agents = history.shape[1]
        agent_pose = agent_present_pose(history)
        agent_feats = self.agent_encoder(history, batch["agent_history_mask"], batch["agent_type"])
        agent_feats = agent_feats + self.pose_encoding(agent_pose)
        map_feats = self.map_encoder(batch)
        map_feats = map_feats + self.pose_encoding(polyline_pose(batch["map_points"], batch["map_points_mask"]))

        tokens = torch.cat([agent_feats, map_feats], dim=1)  # [B, A+P, D]
        valid = torch.cat([agent_valid, map_valid], dim=1)
        index, packed_valid = pack_valid_tokens(valid)  # [B, K]
        d = tokens.shape[-1]
        x = tokens.gather(1, index.unsqueeze(-1).expand(-1, -1, d))  # [B, K, D]
        # Packing leaves no padding at batch 1; skipping the mask then keeps the fastest kernel.
        key_valid = None if bool(packed_valid.all()) else packed_valid
        for layer in self.layers:
            x = layer(x, key_valid)
        x = self.norm(x) * packed_valid.unsqueeze(-1)
        out = tokens.new_zeros(tokens.shape).scatter(1, index.unsqueeze(-1).expand(-1, -1, d), x)
        return {
            "agent_tokens": out[:, :num_agents],
            "map_tokens": out[:, num_agents:],
            "agent_valid": agent_valid,
            "map_valid": map_valid,
            "route_valid": map_valid & batch["map_on_route"],
            "agent_pose": agent_pose,
            "agent_velocity": history[:, :, -1, 4:6],
        }
