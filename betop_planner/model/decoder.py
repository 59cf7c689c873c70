"""Synergistic decoder: per layer a TopoDecoder / TopoHead stream and a TransDecoder stream.

For every agent n (ego included) and each of its M mode queries, layer l computes
  Q_R^l   = TopoDecoder(Q_A^{l-1}, Q_R^{l-1}, S_A)          relation features [B, A, M, A, D]
  e^l     = TopoHead(Q_R^l, Q_A^{l-1})                      topology logits   [B, A, M, A]
  Q_A^l   = TransDecoder(Q_A^{l-1}, S_A, S_M, Y^{l-1}, e^l) mode queries      [B, A, M, D]
Each mode query has its own relation to every agent (the paper's e^l_n is M x N_a: each mode has
its own interactive agents); ``ModelConfig.relation_per_mode=False`` pools the modes first
([B, A, A, D], checkpoints before 0.5.0). TransDecoder's agent context comes from
topology-guided local attention: each mode query attends only to the top-K other agents ranked
by its own row of e^l.

Keys and values are encoder tokens (S_A, S_M), never other agents' queries, so agent n's row of
every decoder tensor depends on n's own queries and relations only. Decoding a subset of agents
(the first Aq slots: queries [B, Aq, M, D], relations [B, Aq, A, D], logits [B, Aq, M, A]) thus
gives those agents the outputs of the full decode; every agent stays a key and a logit column.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from betop_planner.model.config import ModelConfig
from betop_planner.model.encoder import POSITION_NORMALISER

# Points of the previous layer's trajectory fed back into the next layer's queries.
FEEDBACK_POINTS = 8


def feedback_steps(num_future: int) -> Tensor:
    """:param num_future: future steps.
    :return: [F] int64 steps of the previous layer's trajectory fed back into the next layer
        (every 10th step = every 1 s for an 8 s horizon)."""
    stride = max(1, num_future // FEEDBACK_POINTS)
    return torch.arange(stride - 1, num_future, stride)


def relative_attributes(pose: Tensor, num_rows: Optional[int] = None) -> Tensor:
    """Relative attributes S_R of agent j seen from agent i (GoRela-style, frame invariant).

    :param pose: [B, A, 4] present x, y, cos h, sin h.
    :param num_rows: Aq, compute the rows i < Aq only (the decoded agents); None: all A rows.
    :return: [B, Aq, A, 7] (dx, dy in i's frame / scale, log(1 + distance), cos / sin relative
        heading, cos / sin bearing of j from i).
    """
    rows = pose if num_rows is None else pose[:, :num_rows]
    xy, c, s = pose[..., :2], pose[..., 2], pose[..., 3]
    xy_i, c_i, s_i = rows[..., :2], rows[..., 2], rows[..., 3]
    d = xy.unsqueeze(1) - xy_i.unsqueeze(2)  # [B, i, j, 2] = x_j - x_i
    ci, si = c_i.unsqueeze(2), s_i.unsqueeze(2)
    dx = ci * d[..., 0] + si * d[..., 1]
    dy = -si * d[..., 0] + ci * d[..., 1]
    dist = torch.sqrt(dx * dx + dy * dy + 1e-12)
    cj, sj = c.unsqueeze(1), s.unsqueeze(1)
    cos_rel = ci * cj + si * sj  # cos(h_j - h_i)
    sin_rel = ci * sj - si * cj
    near = dist < 1e-3
    cos_bear = torch.where(near, torch.ones_like(dx), dx / dist)
    sin_bear = torch.where(near, torch.zeros_like(dy), dy / dist)
    return torch.stack(
        [dx / POSITION_NORMALISER, dy / POSITION_NORMALISER, torch.log1p(dist), cos_rel, sin_rel, cos_bear, sin_bear],
        dim=-1,
    )


class RelationInit(nn.Module):
    """MLP lifting relative attributes S_R to the initial relation features Q_R^0.

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(config.relation_features, config.d_model),
            nn.ReLU(inplace=True),
            nn.Linear(config.d_model, config.d_model),
            nn.LayerNorm(config.d_model),
        )

    def forward(self, pose: Tensor, num_rows: Optional[int] = None) -> Tensor:
        """:param pose: [B, A, 4] present poses.
        :param num_rows: Aq, relations of the first Aq agents (the decoded ones) only; None: all.
        :return: [B, Aq, A, D] Q_R^0."""
        return self.mlp(relative_attributes(pose, num_rows))


class TopoDecoder(nn.Module):
    """Updates relation features from the mode queries of i and agent semantics of j, with a residual.

    The paper's concat-then-MLP is written as a sum of per-agent projections of the two query
    parts plus the relation itself, so the per-pair cost is a single D x D product.

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.d_model
        self.src = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.tgt = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        # One dropout only: on [B, A, A, D] pair tensors each mask draw is a visible cost.
        self.out = nn.Sequential(nn.ReLU(inplace=True), nn.Linear(d, d), nn.Dropout(config.dropout))
        self.norm = nn.LayerNorm(d)
        self.per_mode = config.relation_per_mode

    def forward(self, queries: Tensor, relation: Tensor, agent_tokens: Tensor) -> Tensor:
        """:param queries: [B, Aq, M, D] Q_A^{l-1} of the decoded agents (Aq <= A).
        :param relation: Q_R^{l-1}: [B, Aq, M, A, D] per mode, or [B, Aq, A, D] (Q_R^0, which is
            broadcast to the modes; or every layer's when the modes are pooled).
        :param agent_tokens: [B, A, D] S_A.
        :return: Q_R^l, [B, Aq, M, A, D] per mode ([B, Aq, A, D] pooled)."""
        tgt = self.tgt(agent_tokens)  # [B, A, D]
        if not self.per_mode:
            src = self.src(queries.amax(dim=2))  # [B, Aq, D]
            # The relation enters unprojected: one D x D product per pair (the output) is enough.
            hidden = src.unsqueeze(2) + tgt.unsqueeze(1) + relation  # [B, i < Aq, j < A, D]
            return self.norm(relation + self.out(hidden))
        if relation.dim() == 4:
            relation = relation.unsqueeze(2)  # Q_R^0 [B, Aq, 1, A, D], the same for every mode
        src = self.src(queries)  # [B, Aq, M, D]
        # the sums written into the buffers the first add and the output layer allocate: on the
        # [B, Aq, M, A, D] pair tensors a fresh buffer per add costs more than the add (the same
        # sums: (src + tgt) + relation, and out + relation == relation + out)
        hidden = src.unsqueeze(3) + tgt[:, None, None]  # [B, i, m, j, D]
        hidden += relation
        out = self.out(hidden)
        out += relation
        return self.norm(out)


class TopoHead(nn.Module):
    """Per-mode agent topology logits e^l [B, A, M, A] by broadcasting mode queries over relations.

    Relations and mode queries are lifted by small MLPs to a shared space and scored by a scaled
    dot product plus a per-relation bias: a (B*A) batch of [M, h] x [h, A] products, instead of an
    MLP over the broadcast [B, A, M, A, h] tensor (which costs ~20 % of a batch-32 forward).

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d, h = config.d_model, config.topo_hidden_dim
        self.rel = nn.Sequential(nn.Linear(d, h), nn.ReLU(inplace=True), nn.Linear(h, h))
        self.query = nn.Sequential(nn.Linear(d, h), nn.ReLU(inplace=True), nn.Linear(h, h))
        self.bias = nn.Linear(h, 1)
        self.scale = h**-0.5

    def forward(self, relation: Tensor, queries: Tensor) -> Tensor:
        """:param relation: Q_R^l, [B, Aq, M, A, D] per mode or [B, Aq, A, D] pooled.
        :param queries: [B, Aq, M, D] mode queries.
        :return: [B, Aq, M, A] logits (row: agent n, mode m; column: other agent j)."""
        r = self.rel(relation)  # [B, Aq, M, A, h] ([B, Aq, A, h] pooled)
        q = self.query(queries)  # [B, Aq, M, h]
        if r.dim() == 4:
            return torch.einsum("bnmh,bnjh->bnmj", q, r) * self.scale + self.bias(r).squeeze(-1).unsqueeze(2)
        return torch.einsum("bnmh,bnmjh->bnmj", q, r) * self.scale + self.bias(r).squeeze(-1)


class MapTopoHead(nn.Module):
    """Agent-map topology logits [B, A, M, P] as scaled dot products of queries and map tokens.

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        h = config.topo_hidden_dim
        self.query = nn.Linear(config.d_model, h)
        self.key = nn.Linear(config.d_model, h)
        self.scale = h**-0.5

    def forward(self, queries: Tensor, map_tokens: Tensor) -> Tensor:
        """:param queries: [B, Aq, M, D].
        :param map_tokens: [B, P, D].
        :return: [B, Aq, M, P] logits."""
        return torch.einsum("bamh,bph->bamp", self.query(queries), self.key(map_tokens)) * self.scale


class MaskedAttention(nn.Module):
    """Multi-head attention on ``scaled_dot_product_attention`` with an optional key-validity mask.

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.d_model
        self.num_heads = config.num_heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)
        self.dropout = config.dropout

    def forward(self, query: Tensor, key: Tensor, key_valid: Optional[Tensor] = None) -> Tensor:
        """:param query: [N, Lq, D].
        :param key: [N, Lk, D] (also the values).
        :param key_valid: [N, Lk] bool or None; every row needs one valid key.
        :return: [N, Lq, D]."""
        n, lq, d = query.shape
        lk = key.shape[1]
        h, dh = self.num_heads, d // self.num_heads
        q = self.q(query).reshape(n, lq, h, dh).transpose(1, 2)
        k, v = self.kv(key).reshape(n, lk, 2, h, dh).permute(2, 0, 3, 1, 4)
        mask = None if key_valid is None else key_valid[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return self.out(out.transpose(1, 2).reshape(n, lq, d))


class TopoAttention(nn.Module):
    """Topology-guided local attention: each mode query attends to its top-K other agents by e^l.

    Keys / values are the selected agents' encoder tokens S_A (the paper's TopoAttn); a per-head
    bias projected from the relation feature Q_R^l[n, (m,) j] tells the attention where j is
    relative to n. The top-K set (K clipped to the number of agent slots; invalid agents and, by
    default, the agent itself never selected) becomes a mask over the A agents: this dense-masked
    form computes exactly the gathered local attention without materialising [B, A, M, K, D]
    gathers. K >= the number of other valid agents is dense attention. An agent with no other
    valid agent attends to its own token (a softmax needs one key).

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.d_model
        self.top_k = config.topo_top_k
        self.attend_self = config.topo_attend_self
        self.num_heads = config.num_heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.rel_bias = nn.Linear(d, config.num_heads)
        self.out = nn.Linear(d, d)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, queries: Tensor, agent_tokens: Tensor, relation: Tensor, topo_logits: Tensor, agent_valid: Tensor) -> Tuple[Tensor, Tensor]:
        """:param queries: [B, Aq, M, D] mode queries of the decoded agents (Aq <= A).
        :param agent_tokens: [B, A, D] S_A (every agent is a key).
        :param relation: Q_R^l, [B, Aq, M, A, D] per mode or [B, Aq, A, D] pooled.
        :param topo_logits: [B, Aq, M, A] e^l.
        :param agent_valid: [B, A] bool.
        :return: (context [B, Aq, M, D], attended agent indices [B, Aq, M, K], in no particular
            order; with fewer than K other valid agents some indices name masked slots)."""
        b, aq, m, d = queries.shape
        a = agent_tokens.shape[1]
        h, dh = self.num_heads, d // self.num_heads
        k = min(self.top_k, a)
        neg = torch.finfo(topo_logits.dtype).min
        allowed = agent_valid[:, None, None, :]  # [B, 1, 1, A]
        if not self.attend_self:
            own = torch.eye(aq, a, dtype=torch.bool, device=queries.device)[None, :, None, :]  # [1, Aq, 1, A]
            allowed = allowed & ~own
        ranked = topo_logits.detach().masked_fill(~allowed, neg)
        # unsorted: only the set matters, and sorting 32 of 33 costs as much as the attention
        index = ranked.topk(k, dim=-1, sorted=False).indices  # [B, Aq, M, K]
        selected = torch.zeros_like(ranked, dtype=torch.bool).scatter_(-1, index, True)
        selected = selected & allowed  # [B, Aq(n), M, A(j)]
        if not self.attend_self:
            selected = selected | (own & ~selected.any(-1, keepdim=True))  # no other agent: itself

        q = self.q(queries).reshape(b, aq * m, h, dh).transpose(1, 2)  # [B, H, Aq*M, dh]
        keys, values = self.kv(agent_tokens).reshape(b, a, 2, h, dh).permute(2, 0, 3, 1, 4)  # [B, H, A, dh]
        bias = self.rel_bias(relation)  # [B, Aq(n), (M,) A(j), H]
        if bias.dim() == 4:
            bias = bias.permute(0, 3, 1, 2).unsqueeze(3).expand(-1, -1, -1, m, -1).reshape(b, h, aq * m, a)
        else:
            bias = bias.permute(0, 4, 1, 2, 3).reshape(b, h, aq * m, a)
        bias = bias.masked_fill(~selected.reshape(b, 1, aq * m, a), float("-inf"))
        context = F.scaled_dot_product_attention(
            q, keys, values, attn_mask=bias, dropout_p=self.dropout.p if self.training else 0.0
        )  # [B, H, Aq*M, dh]
        return self.out(context.transpose(1, 2).reshape(b, aq, m, d)), index


class MapAttention(nn.Module):
    """Vanilla cross-attention from all mode queries to the map tokens, with a learned null token.

    The null token keeps the softmax defined when a sample has no valid polyline (or P = 0).

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.null = nn.Parameter(torch.zeros(1, 1, config.d_model))
        self.attn = MaskedAttention(config)

    def forward(self, queries: Tensor, map_tokens: Tensor, map_valid: Tensor) -> Tensor:
        """:param queries: [B, Aq, M, D].
        :param map_tokens: [B, P, D].
        :param map_valid: [B, P] bool.
        :return: [B, Aq, M, D] map context."""
        b, a, m, d = queries.shape
        keys = torch.cat([self.null.expand(b, -1, -1), map_tokens], dim=1)  # [B, 1+P, D]
        valid = torch.cat([map_valid.new_ones(b, 1), map_valid], dim=1)
        return self.attn(queries.reshape(b, a * m, d), keys, valid).reshape(b, a, m, d)


class RouteAttention(nn.Module):
    """Ego's mode queries attend to the on-route polylines only, added through a zero-started projection.

    The map attention spreads ego's queries over every polyline, and ego's plans drifted off the
    lane in closed loop: this gives them a context that is the route alone. A learned null token
    keeps the softmax defined when no polyline is on the route. The output projection starts at
    zero, so a model warm-started from one without it gives that model's outputs until trained.

    :param config: model sizes.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.null = nn.Parameter(torch.zeros(1, 1, config.d_model))
        self.attn = MaskedAttention(config)
        self.out = nn.Linear(config.d_model, config.d_model)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, queries: Tensor, map_tokens: Tensor, route_valid: Tensor) -> Tensor:
        """:param queries: [B, Aq, M, D] mode queries; row 0 is ego's.
        :param map_tokens: [B, P, D] S_M.
        :param route_valid: [B, P] bool, valid polylines on ego's route.
        :return: [B, Aq, M, D], ego's row updated and the other rows unchanged."""
        b = queries.shape[0]
        keys = torch.cat([self.null.expand(b, -1, -1), map_tokens], dim=1)  # [B, 1+P, D]
        valid = torch.cat([route_valid.new_ones(b, 1), route_valid], dim=1)  # [B, 1+P]
        ego = queries[:, 0]  # [B, M, D]
        ego = ego + self.out(self.attn(ego, keys, valid))
        return torch.cat([ego.unsqueeze(1), queries[:, 1:]], dim=1)


class TransDecoder(nn.Module):
    """Mode-query update: feedback of the last trajectory, mode self-attention, topology-guided
    agent attention, map attention, fusion with the agent's own encoding, feed-forward.

    :param config: model sizes.
    :param use_feedback: whether the layer embeds the previous layer's trajectories.
    """

    def __init__(self, config: ModelConfig, use_feedback: bool = True) -> None:
        super().__init__()
        d = config.d_model
        num_feedback = len(feedback_steps(config.num_future))
        # Layer 0 has no previous trajectory; giving it no feedback MLP leaves no unused parameter.
        self.feedback: Optional[nn.Module] = None
        if use_feedback:
            self.feedback = nn.Sequential(nn.Linear(2 * num_feedback, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.self_attn = MaskedAttention(config)
        self.norm_self = nn.LayerNorm(d)
        self.topo_attn = TopoAttention(config)
        self.map_attn = MapAttention(config)
        self.fuse = nn.Sequential(
            nn.Linear(3 * d, d),
            nn.ReLU(inplace=True),
            nn.Dropout(config.dropout),
            nn.Linear(d, d),
            nn.Dropout(config.dropout),
        )
        self.norm_fuse = nn.LayerNorm(d)
        self.ffn = nn.Sequential(
            nn.Linear(d, config.ffn_dim),
            nn.ReLU(inplace=True),
            nn.Dropout(config.dropout),
            nn.Linear(config.ffn_dim, d),
            nn.Dropout(config.dropout),
        )
        self.norm_ffn = nn.LayerNorm(d)
        self.dropout = nn.Dropout(config.dropout)

    def forward(
        self,
        queries: Tensor,
        agent_tokens: Tensor,
        map_tokens: Tensor,
        relation: Tensor,
        topo_logits: Tensor,
        agent_valid: Tensor,
        map_valid: Tensor,
        feedback_xy: Optional[Tensor],
    ) -> Tuple[Tensor, Tensor]:
        """:param queries: [B, Aq, M, D] Q_A^{l-1} of the decoded agents (slots 0..Aq-1, Aq <= A).
        :param agent_tokens: [B, A, D] S_A.
        :param map_tokens: [B, P, D] S_M.
        :param relation: Q_R^l, [B, Aq, M, A, D] (or [B, Aq, A, D] pooled).
        :param topo_logits: [B, Aq, M, A] e^l.
        :param agent_valid: [B, A] bool.
        :param map_valid: [B, P] bool.
        :param feedback_xy: [B, Aq, M, F, 2] previous layer's mean positions at the
            :func:`feedback_steps`, as displacements from each agent's present position (None in
            layer 0).
        :return: (Q_A^l [B, Aq, M, D], top-K indices [B, Aq, M, K])."""
        b, a, m, d = queries.shape
        if feedback_xy is not None and self.feedback is not None:
            queries = queries + self.feedback((feedback_xy.detach() / POSITION_NORMALISER).flatten(-2))
        flat = queries.reshape(b * a, m, d)
        attended = self.self_attn(flat, flat)
        queries = self.norm_self(flat + self.dropout(attended)).reshape(b, a, m, d)

        agent_context, index = self.topo_attn(queries, agent_tokens, relation, topo_logits, agent_valid)
        map_context = self.map_attn(queries, map_tokens, map_valid)
        own = agent_tokens[:, :a].unsqueeze(2).expand(-1, -1, m, -1)  # [B, Aq, M, D]
        queries = self.norm_fuse(queries + self.fuse(torch.cat([agent_context, map_context, own], dim=-1)))
        queries = self.norm_ffn(queries + self.ffn(queries))
        return queries, index


class SynergisticDecoderLayer(nn.Module):
    """One decoder level: TopoDecoder + TopoHead, then TransDecoder.

    :param config: model sizes.
    :param first: whether this is layer 0 (no trajectory feedback).
    """

    def __init__(self, config: ModelConfig, first: bool = False) -> None:
        super().__init__()
        self.topo_decoder = TopoDecoder(config)
        self.topo_head = TopoHead(config)
        self.trans_decoder = TransDecoder(config, use_feedback=not first)

    def forward(
        self,
        queries: Tensor,
        relation: Tensor,
        agent_tokens: Tensor,
        map_tokens: Tensor,
        agent_valid: Tensor,
        map_valid: Tensor,
        feedback_xy: Optional[Tensor],
    ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """:param queries: [B, Aq, M, D] Q_A^{l-1} of the decoded agents (Aq <= A).
        :param relation: Q_R^{l-1}, [B, Aq, M, A, D] ([B, Aq, A, D] for Q_R^0 or pooled modes).
        :param agent_tokens: [B, A, D].
        :param map_tokens: [B, P, D].
        :param agent_valid: [B, A] bool.
        :param map_valid: [B, P] bool.
        :param feedback_xy: [B, Aq, M, F, 2] fed-back displacements or None.
        :return: (Q_A^l, Q_R^l, e^l [B, Aq, M, A], top-K indices [B, Aq, M, K])."""
        relation = self.topo_decoder(queries, relation, agent_tokens)
        topo_logits = self.topo_head(relation, queries)
        queries, index = self.trans_decoder(queries, agent_tokens, map_tokens, relation, topo_logits, agent_valid, map_valid, feedback_xy)
        return queries, relation, topo_logits, index
