"""BeTopNet, planning variant: scene encoder, synergistic decoder and IPP heads per layer."""

from __future__ import annotations

from typing import Any, Dict, List, Optional, cast

import torch
from torch import Tensor, nn

from betop_planner.common.state import DT
from betop_planner.model.config import ModelConfig
from betop_planner.model.decoder import MapTopoHead, RelationInit, RouteAttention, SynergisticDecoderLayer, feedback_steps
from betop_planner.model.encoder import InputError, SceneEncoder
from betop_planner.model.heads import IPPHeads

# key -> (number of dims including the leading B, dtype kind) the model reads.
INPUT_KEYS = {
    "agent_history": (4, "float"),
    "agent_history_mask": (3, "bool"),
    "agent_type": (2, "int"),
    "agent_mask": (2, "bool"),
    "map_points": (4, "float"),
    "map_points_mask": (3, "bool"),
    "map_mask": (2, "bool"),
    "map_type": (2, "int"),
    "map_on_route": (2, "bool"),
    "map_traffic_light": (2, "int"),
    "map_speed_limit": (2, "float"),
    "map_has_speed_limit": (2, "bool"),
}


def validate_batch(batch: Dict[str, Tensor], config: ModelConfig) -> None:
    """Check the keys, ranks, dtypes and the shared B / A / P / H sizes of a feature batch.

    :param batch: the feature batch.
    :param config: model sizes (agent / point feature counts).
    :raises InputError: naming the offending key.
    """
    for key, (ndim, kind) in INPUT_KEYS.items():
        if key not in batch:
            raise InputError(f"batch is missing '{key}'")
        value = batch[key]
        if not isinstance(value, Tensor) or value.dim() != ndim:
            raise InputError(f"batch['{key}'] must be a {ndim}-d tensor, got {getattr(value, 'shape', type(value))}")
        ok = {
            "float": value.is_floating_point(),
            "bool": value.dtype == torch.bool,
            "int": value.dtype in (torch.int64, torch.int32),
        }[kind]
        if not ok:
            raise InputError(f"batch['{key}'] has dtype {value.dtype}, expected {kind}")
    b, a, h, f = batch["agent_history"].shape
    if a < 1:
        raise InputError("batch['agent_history'] needs at least the ego slot (A >= 1)")
    if f != config.agent_features:
        raise InputError(f"batch['agent_history'] has {f} features, expected {config.agent_features}")
    _, p, q, g = batch["map_points"].shape
    if g != config.map_point_features:
        raise InputError(f"batch['map_points'] has {g} features, expected {config.map_point_features}")
    expect = {
        "agent_history_mask": (b, a, h),
        "agent_type": (b, a),
        "agent_mask": (b, a),
        "map_points": (b, p, q, g),
        "map_points_mask": (b, p, q),
        "map_mask": (b, p),
        "map_type": (b, p),
        "map_on_route": (b, p),
        "map_traffic_light": (b, p),
        "map_speed_limit": (b, p),
        "map_has_speed_limit": (b, p),
    }
    for key, shape in expect.items():
        if tuple(batch[key].shape) != shape:
            raise InputError(f"batch['{key}'] has shape {tuple(batch[key].shape)}, expected {shape}")
    ego_ok = batch["agent_mask"][:, 0] & batch["agent_history_mask"][:, 0, -1]
    if not bool(ego_ok.all()):
        bad = (~ego_ok).nonzero(as_tuple=True)[0].tolist()
        raise InputError(f"batch samples {bad}: agent slot 0 (ego) must be valid at the present step")


def decoded_agent_count(num_agents: int, num_decoded_agents: Optional[int]) -> int:
    """:param num_agents: A, agent slots of the batch.
    :param num_decoded_agents: requested Aq (None: all).
    :return: Aq = min(requested, A).
    :raises InputError: when the request is not a positive integer."""
    if num_decoded_agents is None:
        return num_agents
    if isinstance(num_decoded_agents, bool) or int(num_decoded_agents) != num_decoded_agents or num_decoded_agents < 1:
        raise InputError(f"num_decoded_agents must be a positive integer or None, got {num_decoded_agents!r}")
    return min(int(num_decoded_agents), num_agents)


class BeTopNet(nn.Module):
    """BeTopNet for integrated prediction and planning.

    forward(batch) returns the final layer's outputs at the top level plus ``layers``, a list of
    the same dict for every decoder layer (deep supervision). Per layer:
    ``agent_traj`` [B, A, M, T, 6], ``agent_logits`` [B, A, M], ``topo_agent_logits``
    [B, A, M, A], ``topo_map_logits`` [B, A, M, P], ``topo_index`` [B, A, M, K], ``trunk``
    [B, M, t_b, 6], ``branch`` [B, M, M_J, T - t_b, 6], ``plan`` [B, M*M_J, T, 6],
    ``trunk_logits`` [B, M], ``branch_logits`` [B, M, M_J], ``plan_log_probs`` [B, M*M_J].
    Also ``agent_valid`` [B, A], ``map_valid`` [B, P] and ``decoded_agents`` (int Aq).

    With ``num_decoded_agents=Aq`` only slots 0..Aq-1 (ego and the Aq-1 nearest agents: the
    feature builder fills slots nearest first) get mode queries; every agent is still a key of
    the topology-guided attention and a column of the topology logits. The per-agent outputs
    then have Aq rows: ``agent_traj`` [B, Aq, M, T, 6], ``agent_logits`` [B, Aq, M],
    ``topo_agent_logits`` [B, Aq, M, A], ``topo_map_logits`` [B, Aq, M, P], ``topo_index``
    [B, Aq, M, K]; slots Aq.. have no prediction. The decoder rows are independent (see
    ``decoder.py``), so the decoded agents' outputs, and the ego plans, equal the full decode's.

    Trajectory channels are mu_x, mu_y, log sigma_x, log sigma_y, rho, heading in the ego frame;
    plan k = m * M_J + j is trunk m followed by its branch j. ``agent_traj`` slot 0 is the ego's
    own marginal (auxiliary): the planning outputs are ``trunk`` / ``branch`` / ``plan``, the
    predictions are slots 1..A-1.

    :param config: model sizes; paper defaults when omitted.
    """

    def __init__(self, config: Optional[ModelConfig] = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        cfg = self.config
        d = cfg.d_model
        self.encoder = SceneEncoder(cfg)
        # Row 0: ego mode queries, row 1: other agents' mode queries. Unit scale by default (an
        # embedding's), larger than the projected agent token: started at 0.02 the M queries of an
        # agent began almost equal, winner-take-all kept training one of them, and the trained
        # trunks and agent modes collapsed to one behaviour.
        self.mode_queries = nn.Parameter(torch.randn(2, cfg.num_modes, d) * cfg.mode_query_init_std)
        self.query_proj = nn.Linear(d, d)
        self.relation_init = RelationInit(cfg)
        self.layers = nn.ModuleList([SynergisticDecoderLayer(cfg, first=(i == 0)) for i in range(cfg.num_decoder_layers)])
        self.heads = nn.ModuleList([IPPHeads(cfg) for _ in range(cfg.num_decoder_layers)])
        self.map_topo_heads = nn.ModuleList([MapTopoHead(cfg) for _ in range(cfg.num_decoder_layers)])
        self.route_layers: Optional[nn.ModuleList] = None
        if cfg.route_attention:
            self.route_layers = nn.ModuleList([RouteAttention(cfg) for _ in range(cfg.num_decoder_layers)])

    def warm_start_additions(self) -> List[str]:
        """:return: prefixes of the parameters a warm start may find absent from its parent: modules
        whose outputs start at zero (the parent's outputs are then this model's first outputs)."""
        return ["route_layers."] if self.route_layers is not None else []

    def forward(self, batch: Dict[str, Tensor], all_layers: bool = True, num_decoded_agents: Optional[int] = None) -> Dict[str, Any]:
        """:param batch: feature batch with a leading B (see ``features/spec.py``); A >= 1, P >= 0.
        :param all_layers: give every layer the full set of outputs (deep supervision; training and
            validation losses need it). A planner passes False: the intermediate layers then carry
            only the topology outputs, and the next layer's feedback comes from
            :meth:`PredictionHead.mean_displacements`, which decodes only the fed-back points.
        :param num_decoded_agents: Aq, decode only slots 0..Aq-1 (inference speed; clipped to A);
            None decodes every slot (training: the losses read every agent).
        :return: outputs (see class docstring)."""
        validate_batch(batch, self.config)
        return self.decode(self.encoder(batch), all_layers, num_decoded_agents)

    def initial_queries(self, agent_tokens: Tensor, num_decoded: int) -> Tensor:
        """Q_A^0: the learned mode embeddings (ego's for slot 0, the agents' for the others) plus each
        decoded agent's projected encoder token.

        :param agent_tokens: [B, A, D] S_A.
        :param num_decoded: Aq, slots 0..Aq-1 get queries.
        :return: [B, Aq, M, D]."""
        b = agent_tokens.shape[0]
        is_other = torch.ones(b, num_decoded, dtype=torch.long, device=agent_tokens.device)
        is_other[:, 0] = 0
        return self.mode_queries[is_other] + self.query_proj(agent_tokens[:, :num_decoded]).unsqueeze(2)

    def decode(self, scene: Dict[str, Tensor], all_layers: bool = True, num_decoded_agents: Optional[int] = None) -> Dict[str, Any]:
        """The synergistic decoder and the heads on the encoder's outputs.

        :param scene: :class:`SceneEncoder` outputs.
        :param all_layers: see :meth:`forward`.
        :param num_decoded_agents: see :meth:`forward`.
        :return: outputs (see class docstring)."""
        agent_tokens, map_tokens = scene["agent_tokens"], scene["map_tokens"]
        agent_valid, map_valid = scene["agent_valid"], scene["map_valid"]
        b, a, _ = agent_tokens.shape
        aq = decoded_agent_count(a, num_decoded_agents)
        pose = scene["agent_pose"][:, :aq]  # [B, Aq, 4] the decoded agents' present poses
        # Constant-velocity rollout the heads regress residuals on (ModelConfig.velocity_prior).
        step_prior = scene["agent_velocity"][:, :aq] * DT if self.config.velocity_prior else None  # [B, Aq, 2]

        queries = self.initial_queries(agent_tokens, aq)  # [B, Aq, M, D]
        relation = self.relation_init(scene["agent_pose"], aq)  # [B, Aq, A, D]

        steps = feedback_steps(self.config.num_future).to(agent_tokens.device)  # [F]
        layers: List[Dict[str, Tensor]] = []
        feedback_xy: Optional[Tensor] = None
        last = len(self.layers) - 1
        for i, (layer, heads, map_head) in enumerate(zip(self.layers, self.heads, self.map_topo_heads)):
            queries, relation, topo_logits, index = layer(queries, relation, agent_tokens, map_tokens, agent_valid, map_valid, feedback_xy)
            if self.route_layers is not None:
                queries = self.route_layers[i](queries, map_tokens, scene["route_valid"])
            out: Dict[str, Tensor] = {"topo_agent_logits": topo_logits, "topo_index": index}
            if all_layers or i == last:
                out.update(heads(queries, pose, step_prior))
                out["topo_map_logits"] = map_head(queries, map_tokens)
                # Fed back as displacements from each agent's present position (frame-shift invariant).
                feedback_xy = out["agent_traj"][..., steps, 0:2] - pose[:, :, None, None, 0:2]  # [B, Aq, M, F, 2]
            else:
                # cast: self.heads holds IPPHeads (a ModuleList yields plain Modules)
                feedback_xy = cast(IPPHeads, heads).prediction.mean_displacements(queries, steps, step_prior)
            layers.append(out)
        final: Dict[str, Any] = dict(layers[-1])
        final["layers"] = layers
        final["agent_valid"] = agent_valid
        final["map_valid"] = map_valid
        final["decoded_agents"] = aq
        return final


__all__ = ["BeTopNet", "decoded_agent_count", "validate_batch"]
