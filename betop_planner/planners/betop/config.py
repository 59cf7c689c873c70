"""The BeTop planners' one typed configuration: a nested frozen dataclass per stage.

Torch-free, so configs, the registry and the nuPlan plugin read the options without loading the
network. Every default and every check lives in a field here (``common/checked_fields.py``); the
YAMLs, core and nuPlan alike, only select a planner and override fields (:func:`config_node`
registers the defaults in Hydra's ConfigStore, so ``planner.params.cost.lambda_m=0.3`` needs no ``+``).

Stages and their configs (``planner.py`` runs them in order):

- :class:`ForecastConfig`: how BeTopNet's agent predictions become the forecast that PDM's scorer
  meets (BeTop's PDM term; BeTop-PDM's motion model extends it, :class:`BeTopPDMForecastConfig`);
- :class:`CandidatesConfig`: the candidate sources beside the network's 36 plans;
- :class:`CostConfig`: C_k, the short-term cost of each candidate, and score = confidence - lambda_m C_k;
- :class:`SelectionConfig`: which ranking picks the plan (the paper's or the authors' released PDM one);
- :class:`SafetyConfig`: the safety net and its brake.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Dict, Mapping, Optional, Type

from betop_planner.common.checked_fields import CheckedConfig, choice, flag, integer, number, positive
from betop_planner.common.overrides import WiringError, dataclass_from
from betop_planner.planners.baselines import PlannerConfigError
from betop_planner.planners.betop.shipped import SHIPPED

SCORING_CONTINGENCY = "contingency"
SCORING_PDM = "pdm"
SCORING_MODES = (SCORING_CONTINGENCY, SCORING_PDM)
MODE_TOP1 = "top1"
MODE_JOINT = "joint"
MOTION_MODES = (MODE_TOP1, MODE_JOINT)
# how a multi-modal forecast becomes occupancy (the names of planners/pdm/observation.py, which imports shapely)
MODES_MOST_LIKELY = "most_likely"
MODES_ALL = "all"
OBSERVATION_MODES = (MODES_MOST_LIKELY, MODES_ALL)
# which vehicles off ego's route lane never go faster than now: none, those ahead of ego's rear axle, or all
CAP_NONE = "none"
CAP_AHEAD = "ahead"
CAP_ALL = "all"
CAP_MODES = (CAP_NONE, CAP_AHEAD, CAP_ALL)


class _Checked(CheckedConfig):
    config_error: ClassVar[Type[Exception]] = PlannerConfigError


@dataclass(frozen=True)
class ForecastConfig(_Checked):
    """The agent forecast read from BeTopNet's outputs (shared by BeTop's PDM term and BeTop-PDM).

    :param mode: "top1" (each agent's most probable mode) or "joint" (the interactive agents'
        joint outcomes as alternative futures, ``topology/joint.py``).
    :param num_interactive: K_M, the interactive agents of the "joint" forecast (chosen among the
        decoded agents by ego's topology row).
    """

    config_owner: ClassVar[str] = "BeTop forecast"
    mode: str = choice(MODE_TOP1, MOTION_MODES)
    num_interactive: int = integer(4)


@dataclass(frozen=True)
class BeTopPDMForecastConfig(ForecastConfig):
    """BeTop-PDM's forecast: :class:`ForecastConfig` and the adjustments its motion model makes.

    :param num_joint: joint outcomes kept as alternative futures in "joint" mode.
    :param radius: [m] drop agents whose present box centre is farther than this from ego's rear
        axle (PDM's constant-velocity model uses 50 m); None keeps every agent the features hold.
    :param no_reversing: hold vehicles and cyclists where their forecast goes back along their
        heading (False: the network's poses as they are).
    :param mean_off_route: vehicles outside ego's route lane get the probability-weighted mean of
        their modes as their one future (False: every agent's top-1 mode).
    :param cap_off_route: which of those vehicles never go faster than their present speed (their
        forecast retimed along its own path): "all", "ahead" (box centre ahead of ego's rear axle) or "none".
    """

    config_owner: ClassVar[str] = "BeTop motion model"
    num_joint: int = integer(6)
    radius: Optional[float] = positive(None, optional=True)
    no_reversing: bool = flag(True)
    mean_off_route: bool = flag(True)
    cap_off_route: str = choice(CAP_ALL, CAP_MODES)


@dataclass(frozen=True)
class CandidatesConfig(_Checked):
    """Candidate sources beside the network's 36 plans (each has its own eligibility rule, ``candidates.py``).

    :param braked: the paths of this many most confident plans, driven at ``brake_decel`` to a
        stop; each only where its source plan collides in the PDM term's rollout (0: none).
    :param brake_decel: [m/s^2] their deceleration.
    :param centreline: the speed profiles of this many most confident plans, driven along the
        route's centreline; each only where that path holds its whole 8 s travel (0: none).
    """

    config_owner: ClassVar[str] = "BeTop candidates"
    braked: int = integer(6, minimum=0)
    brake_decel: float = positive(1.5)
    centreline: int = integer(6, minimum=0)


@dataclass(frozen=True)
class CostConfig(_Checked):
    """C_k, each candidate's short-term cost, and the contingency score confidence - lambda_m C_k.

    :param lambda_m: weight of the cost (paper: 0.5).
    :param repulsive_radius: [m] cut-off of phi = 1 / (1 + d) on the ego-box vs agent-box clearance
        of the trunk, the training loss's (authors' 3 m; None: phi everywhere).
    :param drivable_weight: weight of the share of the tracked rollout that ego's footprint spends
        off the drivable area (0 disables it).
    :param pdm_weight: weight of (1 - PDM score) of the tracked rollout against the network's own
        forecast (0 disables it; it is also off in a scenario without a route).
    :param rollout_steps: steps of each candidate's tracked rollout (LQR + bicycle) that the
        drivable and PDM terms check.
    :param observation_modes: how the forecast becomes occupancy: "most_likely" or "all".
    """

    config_owner: ClassVar[str] = "BeTop cost"
    lambda_m: float = number(0.5)
    repulsive_radius: Optional[float] = positive(3.0, optional=True)
    drivable_weight: float = number(2.0)
    pdm_weight: float = number(1.0)
    rollout_steps: int = integer(40)
    observation_modes: str = choice(MODES_MOST_LIKELY, OBSERVATION_MODES)


@dataclass(frozen=True)
class SelectionConfig(_Checked):
    """Which ranking picks the plan.

    :param scoring: "contingency" (the paper: the highest confidence - lambda_m C_k over every
        candidate) or "pdm" (the authors' released planner: the ``pdm_top_k`` most confident plans
        simulated for ``pdm_steps`` and ranked by PDM score + ``pdm_confidence_weight`` x softmax(confidence)).
    :param pdm_top_k: plans simulated and scored in "pdm" mode.
    :param pdm_confidence_weight: weight of softmax(confidence) added to the PDM score.
    :param pdm_steps: simulated / scored steps in "pdm" mode (4 s).
    """

    config_owner: ClassVar[str] = "BeTop selection"
    scoring: str = choice(SCORING_CONTINGENCY, SCORING_MODES)
    pdm_top_k: int = integer(10)
    pdm_confidence_weight: float = number(0.3)
    pdm_steps: int = integer(40)


@dataclass(frozen=True)
class SafetyConfig(_Checked):
    """The safety net: a non-finite network output, or every trunk within ``imminent_distance`` of a
    predicted agent within ``imminent_steps``, outputs a straight brake at ``emergency_decel``.

    :param imminent_steps: steps of the imminent-collision check (1 s).
    :param imminent_distance: [m] footprint clearance counted as colliding (0 disables the check;
        0.2 since 0.7.0: at 0.5 m it braked beside cyclists and pedestrians 10-25 times a scenario).
    :param emergency_decel: [m/s^2] deceleration of the brake.
    """

    config_owner: ClassVar[str] = "BeTop safety"
    imminent_steps: int = integer(10)
    imminent_distance: float = number(0.2)
    emergency_decel: float = positive(4.05)


@dataclass(frozen=True)
class NetworkFields(_Checked):
    """The network the planner runs (fields shared by the BeTop planner and BeTop-PDM).

    :param checkpoint: BeTopNet checkpoint file; "shipped" is the model inside the package
        (``betop_planner/checkpoints/``, model card beside it). Unused when a model is passed in code.
    :param device: torch device ("cpu" or "cuda").
    :param num_threads: torch CPU threads (None: leave torch's setting).
    :param num_decoded_agents: agents the network decodes, ego and the nearest ones (inference
        speed; the others get a constant-velocity forecast); None decodes every feature slot.
    """

    checkpoint: Optional[str] = SHIPPED
    device: str = "cpu"
    num_threads: Optional[int] = integer(None, optional=True)
    num_decoded_agents: Optional[int] = integer(None, optional=True)


@dataclass(frozen=True)
class BeTopPlannerConfig(NetworkFields):
    """Configuration of the BeTop planner (defaults: the paper's inference with the default candidates).

    :param strict: re-raise step failures instead of braking (debugging / tests).
    :param forecast: the agent forecast of the PDM term (and of "pdm" selection).
    :param candidates: candidate sources beside the network's plans.
    :param cost: C_k and lambda_m.
    :param selection: the ranking.
    :param safety: the safety net.
    """

    config_owner: ClassVar[str] = "BeTop planner"
    strict: bool = flag(False)
    forecast: ForecastConfig = field(default_factory=ForecastConfig)
    candidates: CandidatesConfig = field(default_factory=CandidatesConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)


@dataclass(frozen=True)
class BeTopMotionModelConfig(NetworkFields):
    """BeTop-PDM's motion model: the network it runs and the forecast it reads.

    :param forecast: the forecast and its adjustments.
    """

    config_owner: ClassVar[str] = "BeTop motion model"
    forecast: BeTopPDMForecastConfig = field(default_factory=BeTopPDMForecastConfig)


#: named presets of the BeTop planner: the fields that differ from :class:`BeTopPlannerConfig`'s
#: defaults. ``betop_network`` is the paper's inference over the network's own plans: the 36 plans
#: only (no braked paths, no centreline candidates), ranked by confidence - lambda_m C_k with C_k =
#: the trunk's repulsive cost C_M + (1 - PDM's short-term score of the plan's tracked rollout), the
#: short-term evaluation the paper cites; no separate drivable term (PDM's score holds drivable-area
#: compliance as a multiplier already)
PRESETS: Dict[str, Dict[str, Any]] = {
    "betop": {},
    "betop_network": {"candidates": {"braked": 0, "centreline": 0}, "cost": {"drivable_weight": 0.0}},
}


def merge_options(base: Mapping[str, Any], options: Mapping[str, Any]) -> Dict[str, Any]:
    """:param base: nested field values (a preset). :param options: the caller's (mappings merge
    field by field; any other value, a dataclass instance included, replaces).
    :return: the merged values."""
    out = dict(base)
    for key, value in options.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge_options(out[key], value)
        else:
            out[key] = value
    return out


def preset_config(name: str, what: str = "", **options: Any) -> BeTopPlannerConfig:
    """The configuration of a named preset with the caller's options on top.

    :param name: a key of :data:`PRESETS` (``betop``, ``betop_network``).
    :param what: the config node the options come from, named in an error (``planner.params``).
    :param options: config fields; a nested config as a mapping of its fields (merged over the
        preset's) or as an instance (used as it is).
    :return: the configuration.
    :raises PlannerConfigError: an unknown preset, an unknown field or a value of the wrong type.
    """
    if name not in PRESETS:
        raise PlannerConfigError(f"unknown BeTop preset {name!r}; choose one of {sorted(PRESETS)}")
    refuse_renamed(options, RENAMED, what or f"planner '{name}'")
    try:
        return dataclass_from(BeTopPlannerConfig, merge_options(PRESETS[name], options), what or f"planner '{name}'")
    except WiringError as error:
        raise PlannerConfigError(str(error)) from None


def config_node(config: Any) -> Dict[str, Any]:
    """:param config: a config dataclass instance. :return: its fields as a plain nested dict (what
    Hydra's ConfigStore holds: OmegaConf makes frozen dataclasses read-only, so overrides could not set them)."""
    return dataclasses.asdict(config)


#: the flat option names before 0.12.0 -> their field in the nested configuration (named in the error
#: a flat name gets, so an old override says where it went)
RENAMED: Dict[str, str] = {
    "lambda_m": "cost.lambda_m",
    "repulsive_radius": "cost.repulsive_radius",
    "drivable_weight": "cost.drivable_weight",
    "pdm_cost_weight": "cost.pdm_weight",
    "drivable_steps": "cost.rollout_steps",
    "pdm_observation_modes": "cost.observation_modes",
    "brake_candidates": "candidates.braked",
    "brake_decel": "candidates.brake_decel",
    "centreline_candidates": "candidates.centreline",
    "pdm_motion_mode": "forecast.mode",
    "num_interactive": "forecast.num_interactive",
    "scoring": "selection.scoring",
    "pdm_top_k": "selection.pdm_top_k",
    "pdm_confidence_weight": "selection.pdm_confidence_weight",
    "pdm_steps": "selection.pdm_steps",
    "imminent_steps": "safety.imminent_steps",
    "imminent_distance": "safety.imminent_distance",
    "emergency_decel": "safety.emergency_decel",
}
#: BeTop-PDM's flat forecast options before 0.12.0 -> their field
RENAMED_MOTION_MODEL: Dict[str, str] = {
    name: f"forecast.{name}" for name in ("mode", "num_interactive", "num_joint", "radius", "no_reversing", "mean_off_route", "cap_off_route")
}


def refuse_renamed(options: Mapping[str, Any], renamed: Mapping[str, str], what: str) -> None:
    """:param options: flat option names -> values. :param renamed: old name -> new dotted field.
    :param what: the config node, for the message.
    :raises PlannerConfigError: naming the new field of the first old name."""
    for name in options:
        if name in renamed:
            where = f"{what}.{renamed[name]}" if " " not in what else renamed[name]  # a config key, or a planner's name
            raise PlannerConfigError(f"{what}: '{name}' is '{renamed[name]}' since 0.12.0 (set {where}=...)")


def updated(config: Any, **options: Any) -> Any:
    """A config with some fields changed, nested ones field by field.

    :param config: a config dataclass instance.
    :param options: fields; a mapping for a nested config changes only the fields it names
        (``updated(cfg, safety={"imminent_distance": 0.0})``).
    :return: the new config (checked again).
    :raises PlannerConfigError: an unknown field.
    """
    names = {f.name for f in dataclasses.fields(config)}
    changes: Dict[str, Any] = {}
    for key, value in options.items():
        if key not in names:
            raise PlannerConfigError(f"{type(config).__name__} has no field '{key}'; fields: {sorted(names)}")
        current = getattr(config, key)
        changes[key] = updated(current, **value) if isinstance(value, Mapping) and dataclasses.is_dataclass(current) else value
    return dataclasses.replace(config, **changes)
