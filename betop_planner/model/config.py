"""Sizes of the BeTopNet planning variant (paper defaults: appendix "Implementation Details")."""

from __future__ import annotations

from dataclasses import dataclass

from betop_planner.common.state import TrafficLightStatus
from betop_planner.features.spec import (
    AGENT_FEATURES,
    MAP_POINT_FEATURES,
    AgentCategory,
    PolylineType,
)


class ModelConfigError(ValueError):
    """A :class:`ModelConfig` field holds an impossible value."""


# Values of fields that checkpoints written before the field existed were trained with: the model
# factory fills them in for a stored config that lacks the key, so old models keep their behaviour.
LEGACY_FIELD_VALUES = {"relation_per_mode": False, "topo_attend_self": True}


@dataclass(frozen=True)
class ModelConfig:
    """Every size of BeTopNet; defaults are the paper's planning variant.

    :param d_model: D, hidden size shared by encoder, decoder and heads.
    :param num_heads: attention heads in every multi-head attention.
    :param ffn_dim: hidden size of the Transformer feed-forward blocks.
    :param num_encoder_layers: Transformer encoder layers over agent + polyline tokens.
    :param num_decoder_layers: L, synergistic decoder layers (each has its own heads).
    :param num_modes: M, mode queries per agent; also the ego's number of trunks.
    :param num_branches: M_J, branches per ego trunk; also the number of joint modes recombined.
    :param branch_steps: t_b in steps (3 s at 10 Hz); the ego trunk covers steps [0, t_b).
    :param num_future: future steps predicted (8 s at 10 Hz).
    :param num_history: H, history steps the features carry.
    :param topo_top_k: K, agents each mode query gathers by topology-guided local attention (ego's
        own token excluded: it enters through the fusion). The paper's K = 32 was chosen on WOMD
        scenes with far more agents; with 33 agent slots it attends everyone, and K >= the number
        of agents is dense attention (the topology then guides nothing). The planning default is
        the value the val sweep chose (docs/ARCHITECTURE.md).
    :param relation_per_mode: the TopoDecoder's relation stream keeps one relation per mode query
        ([B, A, M, A, D], the paper's e^l_n of M x N_a per agent: each mode has its own interactive
        agents); False pools the mode queries first ([B, A, A, D], checkpoints before 0.5.0).
    :param topo_attend_self: the agent's own token may be one of its top-K (checkpoints before 0.5.0;
        its topology logit is never trained, so it took a slot at random).
    :param num_interactive: K_M, interactive agents recombined into joint modes.
    :param map_hidden_dim: per-point hidden size of the PointNet polyline encoder (cost driver).
    :param topo_hidden_dim: hidden size of the (mode x agent) topology logit head.
    :param relation_features: size of the hand-made relative attributes S_R.
    :param pos_frequencies: Fourier frequencies per coordinate of the pose encoding.
    :param pos_scale: [m] length scale of the lowest Fourier frequency.
    :param dropout: dropout probability (attention, feed-forward, fusion).
    :param mode_query_init_std: std of the learned mode queries at initialisation (unit scale, an
        embedding's default; 0.02 let the modes collapse: see ``BeTopNet``); training only.
    :param velocity_prior: trajectory heads regress residuals on each agent's constant-velocity
        rollout (present velocity x DT added to every step) instead of raw steps; not in the
        paper, off by default (and for checkpoints that predate it).
    :param route_attention: ego's plan queries also attend, in every decoder layer, to the
        polylines of its route only (as PlanTF and Pluto condition their plans on the route); the
        other queries see the route only through the map tokens' on-route embedding. Not in the
        paper; off by default (and for checkpoints that predate it). Its output projection starts
        at zero, so a warm start from a model without it begins with that model's outputs.
    :param agent_features: per-step agent input features (feature spec).
    :param map_point_features: per-point map input features (feature spec).
    :param num_agent_types: agent categories (embedding rows).
    :param num_polyline_types: polyline types (embedding rows).
    :param num_traffic_light_states: traffic-light states (embedding rows).
    :param speed_limit_scale: [m/s] divisor normalising speed limits.
    """

    d_model: int = 128
    num_heads: int = 8
    ffn_dim: int = 512
    num_encoder_layers: int = 4
    num_decoder_layers: int = 4
    num_modes: int = 6
    num_branches: int = 6
    branch_steps: int = 30
    num_future: int = 80
    num_history: int = 21
    topo_top_k: int = 4
    num_interactive: int = 4
    map_hidden_dim: int = 64
    topo_hidden_dim: int = 64
    relation_features: int = 7
    pos_frequencies: int = 16
    pos_scale: float = 200.0
    dropout: float = 0.1
    mode_query_init_std: float = 1.0
    velocity_prior: bool = False
    route_attention: bool = False
    relation_per_mode: bool = True
    topo_attend_self: bool = False
    agent_features: int = AGENT_FEATURES
    map_point_features: int = MAP_POINT_FEATURES
    num_agent_types: int = len(AgentCategory)
    num_polyline_types: int = len(PolylineType)
    num_traffic_light_states: int = len(TrafficLightStatus)
    speed_limit_scale: float = 30.0

    def __post_init__(self) -> None:
        positive = (
            "d_model",
            "num_heads",
            "ffn_dim",
            "num_encoder_layers",
            "num_decoder_layers",
            "num_modes",
            "num_branches",
            "branch_steps",
            "num_future",
            "num_history",
            "topo_top_k",
            "num_interactive",
            "map_hidden_dim",
            "topo_hidden_dim",
            "pos_frequencies",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ModelConfigError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.num_heads != 0:
            raise ModelConfigError(f"ModelConfig.d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})")
        if not 0 < self.branch_steps < self.num_future:
            raise ModelConfigError(f"ModelConfig.branch_steps must lie in (0, num_future={self.num_future}), got {self.branch_steps}")
        if not self.mode_query_init_std > 0:
            raise ModelConfigError(f"ModelConfig.mode_query_init_std must be positive, got {self.mode_query_init_std}")
        if not 0.0 <= self.dropout < 1.0:
            raise ModelConfigError(f"ModelConfig.dropout must lie in [0, 1), got {self.dropout}")

    @property
    def num_plans(self) -> int:
        """:return: number of full ego plans, M x M_J."""
        return self.num_modes * self.num_branches

    @property
    def head_dim(self) -> int:
        """:return: size of one attention head."""
        return self.d_model // self.num_heads
