"""BeTopNet inference on scenes: features -> batch of one -> forward -> outputs.

The BeTop planner and BeTop-PDM's motion model share one :class:`BeTopInference` (and its
per-scene cache), so a step that needs both runs the network once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional

import numpy as np
import torch
from torch import Tensor, nn

from betop_planner.common.allocator import retain_freed_memory
from betop_planner.common.checked_fields import Rule
from betop_planner.common.geometry import to_local_poses
from betop_planner.common.state import DT, NUM_FUTURE_STEPS
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.features.builder import build_features, select_agents
from betop_planner.features.collate import collate_samples
from betop_planner.features.spec import FeatureSpec
from betop_planner.model import ModelConfig
from betop_planner.model.build import betop_model_factory
from betop_planner.model.checkpoint import load_checkpoint
from betop_planner.planners.baselines import MS_PER_S, PlannerConfigError
from betop_planner.planners.betop.shipped import resolve_checkpoint
from betop_planner.planners.pdm.motion_models import ConstantVelocityMotionModel
from betop_planner.scene import Scene

#: the rule of a ``num_decoded_agents`` option (the configs' own field rule)
_DECODED_RULE = Rule("int", 1, optional=True)


def check_num_decoded_agents(value: Optional[int], what: str) -> None:
    """:param value: a ``num_decoded_agents`` option (None: every agent).
    :param what: how to name the option's owner in the message.
    :raises PlannerConfigError: when it is not None or a positive integer."""
    problem = _DECODED_RULE.problem(value)
    if problem is not None:
        raise PlannerConfigError(f"{what} 'num_decoded_agents' {problem}, got {value!r}")


ModelFactory = Callable[[Dict[str, object]], nn.Module]


class BeTopPlannerError(ValueError):
    """The BeTop planner cannot be built as asked (the message names the file / field and the difference)."""


@dataclass(frozen=True)
class BeTopOutputs:
    """One BeTopNet step on one scene.

    :param raw: the model's top-level outputs for a batch of one, on CPU (``layers`` dropped), with
        ``agent_traj`` / ``agent_logits`` completed to every agent slot and ``agent_decoded`` [1, A]
        (see :func:`complete_undecoded_agents`).
    :param ego_pose: [3] world pose of the feature frame (ego rear axle).
    :param agent_index: [N] indices into ``scene.agents`` of feature slots 1..N.
    :param features_s: [s] feature building + collation time.
    :param inference_s: [s] forward time.
    """

    raw: Dict[str, Tensor]
    ego_pose: np.ndarray
    agent_index: np.ndarray
    features_s: float
    inference_s: float

    def is_finite(self) -> bool:
        """:return: plans, plan scores and the valid agents' predictions and scores are all finite."""
        raw = self.raw
        valid = raw["agent_valid"][0]  # [A]
        checks = (
            raw["plan"],
            raw["plan_log_probs"],
            raw["trunk"],
            raw["branch"],
            raw["agent_traj"][0, valid],
            raw["agent_logits"][0, valid],
            raw["topo_agent_logits"][0, 0],
        )
        return all(bool(torch.isfinite(t).all()) for t in checks)


def check_model_compatible(config: ModelConfig, spec: FeatureSpec, what: str = "model") -> None:
    """Raise :class:`BeTopPlannerError` naming every size where the model and the feature spec disagree.

    :param config: the model's config.
    :param spec: the feature spec the planner builds.
    :param what: how to name the model in the message (e.g. the checkpoint path).
    """
    diffs = []
    if config.num_history != spec.num_history:
        diffs.append(f"num_history: model {config.num_history} vs features {spec.num_history}")
    if config.num_future != spec.num_future:
        diffs.append(f"num_future: model {config.num_future} vs features {spec.num_future}")
    if config.num_future < NUM_FUTURE_STEPS:
        diffs.append(f"num_future: model predicts {config.num_future} steps, a plan needs {NUM_FUTURE_STEPS} at {DT} s")
    if diffs:
        raise BeTopPlannerError(f"{what} is incompatible with the planner's features: {diffs}")


def complete_undecoded_agents(raw: Dict[str, Tensor], scene: Scene, agent_index: np.ndarray, ego_pose: np.ndarray) -> Dict[str, Tensor]:
    """Give the agent slots the network did not decode PDM-Closed's constant-velocity forecast.

    With ``num_decoded_agents`` the network predicts slots 0..Aq-1 only (ego and the nearest
    agents). Every consumer (scorer, safety check, motion model) reads every slot, so the other
    agents get :class:`~betop_planner.planners.pdm.motion_models.ConstantVelocityMotionModel`'s
    forecast in the ego frame, the same in each mode, with uniform mode logits and zero
    log-sigma / rho; ``agent_decoded`` says which rows are the network's.

    :param raw: batch-of-one outputs: ``agent_traj`` [1, Aq, M, T, 6], ``agent_logits`` [1, Aq, M],
        ``agent_valid`` [1, A].
    :param scene: the scene the outputs were computed on.
    :param agent_index: [N] indices into ``scene.agents`` of feature slots 1..N.
    :param ego_pose: [3] world pose of the feature frame.
    :return: a copy of ``raw`` with ``agent_traj`` [1, A, M, T, 6], ``agent_logits`` [1, A, M] and
        ``agent_decoded`` [1, A] bool.
    """
    traj, logits = raw["agent_traj"], raw["agent_logits"]
    b, aq, m, t, c = traj.shape
    a = raw["agent_valid"].shape[1]
    out = dict(raw)
    out["agent_decoded"] = (torch.arange(a) < aq).unsqueeze(0).expand(b, a).clone()
    if aq >= a:
        return out
    fill = traj.new_zeros(b, a - aq, m, t, c)  # padded slots stay zero (agent_valid is False there)
    slots = np.arange(aq, min(a, len(agent_index) + 1))  # undecoded slots that hold an agent
    if len(slots):
        forecast = ConstantVelocityMotionModel(radius=np.inf).predict(scene, t, DT)
        row_of = {track: i for i, track in enumerate(forecast.ids.tolist())}
        tracks = scene.agents.ids[agent_index[slots - 1]]
        missing = [str(track) for track in tracks if track not in row_of]
        if missing:
            raise BeTopPlannerError(f"agents {missing[:5]} fill feature slots but have no present state to extrapolate")
        poses = forecast.poses[[row_of[track] for track in tracks], 0, 1:]  # [S, T, 3] world, steps 1..T
        local = to_local_poses(poses, ego_pose)  # [S, T, 3]
        cv = np.zeros((len(slots), t, c))
        cv[..., 0:2], cv[..., 5] = local[..., 0:2], local[..., 2]
        fill[0, slots - aq] = torch.as_tensor(cv, dtype=traj.dtype).unsqueeze(1)  # same in every mode
    out["agent_traj"] = torch.cat([traj, fill], dim=1)
    out["agent_logits"] = torch.cat([logits, logits.new_zeros(b, a - aq, m)], dim=1)
    return out


class BeTopInference:
    """Runs BeTopNet on scenes: features, collation, forward; the last result is cached per scene object.

    :param model: a BeTopNet (anything with ``.config`` and the same forward outputs).
    :param spec: feature sizes.
    :param device: torch device ("cpu" or "cuda").
    :param num_threads: torch CPU threads (None: leave torch's setting).
    :param vehicle: ego geometry for the features.
    :param num_decoded_agents: decode only ego and the nearest ``num_decoded_agents - 1`` agents
        (the others get a constant-velocity forecast, :func:`complete_undecoded_agents`); None
        decodes every agent.
    """

    def __init__(
        self,
        model: nn.Module,
        spec: FeatureSpec = FeatureSpec(),
        device: str = "cpu",
        num_threads: Optional[int] = None,
        vehicle: VehicleParameters = PACIFICA,
        num_decoded_agents: Optional[int] = None,
    ) -> None:
        config = getattr(model, "config", None)
        if not isinstance(config, ModelConfig):
            raise BeTopPlannerError(f"model {type(model).__name__} has no ModelConfig 'config' attribute")
        check_model_compatible(config, spec)
        check_num_decoded_agents(num_decoded_agents, "BeTop inference")
        self.num_decoded_agents = num_decoded_agents
        if num_threads is not None:
            if int(num_threads) != num_threads or num_threads < 1:
                raise BeTopPlannerError(f"num_threads must be a positive integer, got {num_threads!r}")
            torch.set_num_threads(int(num_threads))
        self.device = torch.device(device)
        # the forward's large temporaries then reuse the heap instead of faulting in fresh pages
        # at every call (common/allocator.py); the outputs are the same
        if self.device.type == "cpu":
            retain_freed_memory()
        self.model = model.to(self.device).eval()
        self.spec = spec
        self.vehicle = vehicle
        self._last_scene: Optional[Scene] = None
        self._last: Optional[BeTopOutputs] = None
        self._stage_s: Dict[str, List[float]] = {"features": [], "inference": []}

    @staticmethod
    def from_checkpoint(
        checkpoint: Optional[str],
        spec: FeatureSpec = FeatureSpec(),
        device: str = "cpu",
        num_threads: Optional[int] = None,
        model_factory: ModelFactory = betop_model_factory,
        vehicle: VehicleParameters = PACIFICA,
        num_decoded_agents: Optional[int] = None,
    ) -> "BeTopInference":
        """Load a checkpoint strictly (spec version, weights hash, keys and shapes) and wrap it.

        :param checkpoint: checkpoint file, or ``"shipped"``.
        :param spec: feature sizes (its version must be the checkpoint's).
        :param device: torch device.
        :param num_threads: torch CPU threads.
        :param model_factory: config dict -> fresh model.
        :param vehicle: ego geometry.
        :param num_decoded_agents: agents the decoder predicts (None: all).
        :return: the runner.
        """
        path = resolve_checkpoint(checkpoint)
        loaded = load_checkpoint(path, model_factory, expected_spec_version=spec.version)
        model = loaded.model
        config = getattr(model, "config", None)
        if isinstance(config, ModelConfig):
            check_model_compatible(config, spec, f"checkpoint {path}")
        return BeTopInference(model, spec, device, num_threads, vehicle, num_decoded_agents)

    def run(self, scene: Scene) -> BeTopOutputs:
        """:param scene: the present scene. :return: the model outputs (cached: the same scene object runs once)."""
        if self._last is not None and scene is self._last_scene:
            return self._last
        t0 = time.perf_counter()
        features = build_features(scene, self.spec, self.vehicle)
        agent_index = select_agents(scene, self.spec, features["ego_pose"])
        batch = collate_samples([features])
        batch = {k: v.to(self.device) for k, v in batch.items()}
        t1 = time.perf_counter()
        # Only a subset request passes the argument: any model with BeTopNet's outputs still works.
        subset = {} if self.num_decoded_agents is None else {"num_decoded_agents": self.num_decoded_agents}
        with torch.inference_mode():
            out = self.model(batch, all_layers=False, **subset)
        raw = {k: v.detach().to("cpu") for k, v in out.items() if isinstance(v, Tensor)}
        raw["agent_size"] = batch["agent_history"][:, :, -1, 6:8].detach().to("cpu")  # [1, A, 2] length, width
        raw = complete_undecoded_agents(raw, scene, agent_index, np.asarray(features["ego_pose"], dtype=np.float64))
        t2 = time.perf_counter()
        self._stage_s["features"].append(t1 - t0)
        self._stage_s["inference"].append(t2 - t1)
        result = BeTopOutputs(raw, np.asarray(features["ego_pose"], dtype=np.float64), agent_index, t1 - t0, t2 - t1)
        self._last_scene, self._last = scene, result
        return result

    def reset_timing(self) -> None:
        """Forget the recorded stage times (called per scenario)."""
        self._stage_s = {k: [] for k in self._stage_s}

    def timing_report(self) -> Dict[str, float]:
        """:return: mean / p95 feature and inference times [ms]."""
        return stage_report(self._stage_s)


def stage_report(stages: Dict[str, List[float]]) -> Dict[str, float]:
    report: Dict[str, float] = {}
    for stage, values in stages.items():
        v = np.asarray(values) * MS_PER_S
        report[f"{stage}_mean_ms"] = float(v.mean()) if len(v) else float("nan")
        report[f"{stage}_p95_ms"] = float(np.percentile(v, 95)) if len(v) else float("nan")
    return report
