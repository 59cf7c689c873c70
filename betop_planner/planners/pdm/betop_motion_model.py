"""BeTopNet as PDM-Closed's motion model (BeTop-PDM, the paper's "swap BeTopNet into PDM").

:class:`BeTopMotionModel` answers :meth:`~betop_planner.planners.pdm.motion_models.MotionModel.predict`
from BeTopNet's marginal agent predictions. It shares one :class:`~betop_planner.planners.betop.BeTopInference`
(features + forward, cached per scene) with the BeTop planner, so a step that needs both runs the
network once.

Conversion: the model predicts box-centre (x, y, heading) of the agents in feature slots 1..
(``features.builder.select_agents`` order, nearest first) in the present ego frame at 0.1 s steps
1..F. The forecast prepends each agent's present pose from the scene as index 0 (so index 0 is
exact by construction; the network's first step is then 0.1 s later), moves everything to the
world frame, and resamples to the asked step by linear interpolation of (x, y, unwrapped heading).
Steps past the model's horizon hold its last pose.

Modes:

- ``"top1"``: each agent's most probable mode, one future.
- ``"joint"``: the ``num_joint`` most probable joint outcomes of the K_M interactive agents (ego's
  topology row, ``topology/joint.py``) as K alternative futures with their joint probabilities
  (renormalised over the kept outcomes; outcomes that do not exist get probability 0); every other
  agent repeats its top-1 future in each of them. The most probable joint outcome is every
  interactive agent's top-1 mode, so "most_likely" occupancy equals "top1".
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from betop_planner.common.geometry import to_global_poses, unwrap_heading, wrap_angle
from betop_planner.common.state import DT, AgentIndex
from betop_planner.planners.baselines import PlannerConfigError
from betop_planner.planners.pdm.motion_models import AgentForecast, ForecastError, _check_horizon
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig, PDMClosedPlanner
from betop_planner.planners.shipped import SHIPPED
from betop_planner.scene import Scene
from betop_planner.topology.joint import recombine_joint, select_interactive_agents

if TYPE_CHECKING:  # pragma: no cover
    from betop_planner.planners.betop import BeTopInference, BeTopOutputs

MODE_TOP1 = "top1"
MODE_JOINT = "joint"
MOTION_MODES = (MODE_TOP1, MODE_JOINT)


def check_num_decoded_agents(value: Optional[int], what: str) -> None:
    """:param value: a ``num_decoded_agents`` option (None: every agent).
    :param what: how to name the option's owner in the message.
    :raises PlannerConfigError: when it is not None or a positive integer."""
    if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
        raise PlannerConfigError(f"{what} 'num_decoded_agents' must be a positive integer or None, got {value!r}")


def resample_poses(poses: np.ndarray, source_dt: float, num_steps: int, dt: float) -> np.ndarray:
    """Linear resampling of timed poses (index 0 = time 0) onto another step; past the end the last pose holds.

    :param poses: [..., S+1, 3] (x, y, heading) at ``source_dt``.
    :param source_dt: [s] their step.
    :param num_steps: T, output steps after time 0.
    :param dt: [s] output step.
    :return: [..., T+1, 3].
    """
    last = poses.shape[-2] - 1
    u = np.clip(dt * np.arange(num_steps + 1) / source_dt, 0.0, last)  # [T+1] fractional source index
    lo = np.minimum(np.floor(u + 1e-9).astype(np.int64), max(last - 1, 0))
    hi = np.minimum(lo + 1, last)
    w = (u - lo)[:, None]
    src = poses.copy()
    src[..., 2] = unwrap_heading(poses[..., 2], axis=-1)
    out = src[..., lo, :] * (1.0 - w) + src[..., hi, :] * w
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def forecast_from_outputs(
    outputs: "BeTopOutputs", scene: Scene, horizon_steps: int, dt: float, mode: str = MODE_TOP1,
    num_interactive: int = 4, num_joint: int = 6, radius: Optional[float] = None,
) -> AgentForecast:
    """World-frame forecast of the scene's selected agents from one BeTopNet step.

    :param outputs: the inference result for ``scene``.
    :param scene: the scene the outputs were computed on.
    :param horizon_steps: T.
    :param dt: [s] step.
    :param mode: "top1" or "joint".
    :param num_interactive: K_M for "joint".
    :param num_joint: alternative futures K for "joint".
    :param radius: [m] keep only agents within this distance of ego now (None: all).
    :return: the forecast (agents in feature-slot order).
    """
    _check_horizon(horizon_steps, dt)
    if mode not in MOTION_MODES:
        raise ForecastError(f"BeTop motion model mode must be one of {MOTION_MODES}, got {mode!r}")
    sel = outputs.agent_index  # [N] indices into scene.agents, slots 1..N
    n = len(sel)
    if n == 0:
        return AgentForecast.empty(int(horizon_steps), dt)
    raw = outputs.raw
    traj = raw["agent_traj"][0, 1 : 1 + n].double().numpy()  # [N, M, F, 6] ego frame
    logits = raw["agent_logits"][0, 1 : 1 + n]  # [N, M]
    local = traj[..., [0, 1, 5]]  # [N, M, F, 3] x, y, heading
    world = to_global_poses(local, outputs.ego_pose)  # [N, M, F, 3]
    present = scene.agents.states[sel, -1, : AgentIndex.HEADING + 1]  # [N, 3] box centres
    m = world.shape[1]
    world = np.concatenate([np.broadcast_to(present[:, None, None], (n, m, 1, 3)), world], axis=2)  # [N, M, F+1, 3]
    world = resample_poses(world, DT, int(horizon_steps), dt)  # [N, M, T+1, 3]
    rows = np.arange(n)
    top = logits.argmax(dim=-1).numpy()  # [N]
    top_poses = world[rows, top]  # [N, T+1, 3]
    probabilities = None
    if mode == MODE_TOP1:
        poses = top_poses
    else:
        # Interactive agents come from the decoded slots: the others' modes are one constant-velocity future.
        agent_valid = raw["agent_valid"] & raw.get("agent_decoded", raw["agent_valid"])  # [1, A]
        index, valid = select_interactive_agents(raw["topo_agent_logits"][:, 0], agent_valid, num_interactive)  # [1, K_M]
        inter_logits = raw["agent_logits"].gather(1, index[..., None].expand(-1, -1, m))  # [1, K_M, M]
        joint = recombine_joint(inter_logits, valid, num_joint)
        k = num_joint
        outcome_ok = joint.valid[0].numpy()  # [K]
        prob = np.where(outcome_ok, joint.prob[0].double().numpy(), 0.0)
        prob = prob / max(prob.sum(), 1e-12)  # [K]
        poses = np.repeat(top_poses[:, None], k, axis=1)  # [N, K, T+1, 3]
        inter = valid[0].numpy()  # [K_M]
        rows_i = index[0].numpy()[inter] - 1  # [K_v] interactive agents' rows (slot 1 = row 0)
        modes = joint.modes[0].numpy()[:, inter].T  # [K_v, K] mode of each agent in each outcome
        chosen = world[rows_i[:, None], modes]  # [K_v, K, T+1, 3]
        poses[rows_i] = np.where(outcome_ok[None, :, None, None], chosen, top_poses[rows_i][:, None])
        probabilities = np.broadcast_to(prob[None], (n, k)).copy()
    keep = np.ones(n, dtype=bool)
    if radius is not None:
        keep = np.linalg.norm(present[:, :2] - scene.ego_state[:2], axis=-1) <= radius
    if not keep.any():
        return AgentForecast.empty(int(horizon_steps), dt)
    agents = scene.agents
    return AgentForecast(
        agents.ids[sel[keep]], agents.types[sel[keep]], agents.sizes[sel[keep]], poses[keep],
        np.ones((int(keep.sum()), int(horizon_steps) + 1), dtype=bool), dt,
        probabilities=None if probabilities is None else probabilities[keep],
    )


@dataclass(frozen=True)
class BeTopMotionModelConfig:
    """Options of :class:`BeTopMotionModel` (and the model it loads).

    :param checkpoint: BeTopNet checkpoint file; "shipped" (default) is the model inside the package.
    :param device: torch device.
    :param num_threads: torch CPU threads (None: leave torch's setting).
    :param mode: "top1" or "joint".
    :param num_interactive: K_M, interactive agents recombined in "joint" mode.
    :param num_joint: joint outcomes kept as alternative futures in "joint" mode.
    :param radius: [m] drop agents whose present box centre is farther than this from ego's rear
        axle (PDM's constant-velocity model uses 50 m); None keeps every agent the features hold.
    :param num_decoded_agents: agents BeTopNet decodes (ego and the nearest); the others get a
        constant-velocity forecast. None decodes every feature slot.
    """

    checkpoint: Optional[str] = SHIPPED
    device: str = "cpu"
    num_threads: Optional[int] = None
    mode: str = MODE_TOP1
    num_interactive: int = 4
    num_joint: int = 6
    radius: Optional[float] = None
    num_decoded_agents: Optional[int] = None

    def __post_init__(self) -> None:
        if self.radius is not None and not (np.isfinite(self.radius) and self.radius > 0):
            raise PlannerConfigError(f"BeTop motion model 'radius' must be positive or None, got {self.radius!r}")
        if self.mode not in MOTION_MODES:
            raise PlannerConfigError(f"BeTop motion model 'mode' must be one of {MOTION_MODES}, got {self.mode!r}")
        for name in ("num_interactive", "num_joint"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise PlannerConfigError(f"BeTop motion model '{name}' must be a positive integer, got {value!r}")
        check_num_decoded_agents(self.num_decoded_agents, "BeTop motion model")


class BeTopMotionModel:
    """PDM motion model from BeTopNet's agent predictions.

    :param inference: the shared model runner.
    :param config: mode and joint sizes (checkpoint / device fields are used only by :func:`build_betop_pdm_planner`).
    """

    def __init__(self, inference: "BeTopInference", config: Optional[BeTopMotionModelConfig] = None) -> None:
        self.inference = inference
        self.config = config or BeTopMotionModelConfig()

    def predict(self, scene: Scene, horizon_steps: int, dt: float) -> AgentForecast:
        """:param scene: present scene. :param horizon_steps: T. :param dt: [s].
        :return: forecast of the agents the feature builder selected (index 0 = present pose)."""
        outputs = self.inference.run(scene)
        if not outputs.is_finite():
            raise ForecastError(f"BeTopNet output holds non-finite values at iteration {scene.iteration}")
        cfg = self.config
        return forecast_from_outputs(
            outputs, scene, horizon_steps, dt, cfg.mode, cfg.num_interactive, cfg.num_joint, cfg.radius
        )


class BeTopPDMPlanner(PDMClosedPlanner):
    """PDM-Closed with :class:`BeTopMotionModel` (named ``betop_pdm``; its report adds the network's timings).

    :param config: PDM-Closed configuration.
    :param motion_model: the BeTop motion model.
    """

    def __init__(self, config: Optional[PDMClosedConfig], motion_model: BeTopMotionModel) -> None:
        super().__init__(config, motion_model=motion_model)

    def name(self) -> str:
        """:return: planner name."""
        return "betop_pdm"

    def generate_planner_report(self) -> dict:
        """:return: PDM-Closed's report plus feature / inference times of BeTopNet."""
        report = super().generate_planner_report()
        report.update(self.motion_model.inference.timing_report())
        return report


def build_betop_pdm_planner(**options: Any) -> BeTopPDMPlanner:
    """Registry factory of ``betop_pdm``: BeTopMotionModelConfig fields go to the motion model, the rest to PDM-Closed.

    :param options: fields of :class:`BeTopMotionModelConfig` and of :class:`PDMClosedConfig`.
    :return: the planner (model loaded once here).
    """
    from betop_planner.planners.betop import BeTopInference

    mm_fields = {f.name for f in fields(BeTopMotionModelConfig)}
    pdm_fields = {f.name for f in fields(PDMClosedConfig)}
    unknown = sorted(set(options) - mm_fields - pdm_fields)
    if unknown:
        raise PlannerConfigError(f"planner 'betop_pdm' has no option(s) {unknown}; known: {sorted(mm_fields | pdm_fields)}")
    mm_cfg = BeTopMotionModelConfig(**{k: v for k, v in options.items() if k in mm_fields})
    pdm_cfg = PDMClosedConfig(**{k: v for k, v in options.items() if k in pdm_fields})
    inference = BeTopInference.from_checkpoint(
        mm_cfg.checkpoint, device=mm_cfg.device, num_threads=mm_cfg.num_threads,
        num_decoded_agents=mm_cfg.num_decoded_agents,
    )
    return BeTopPDMPlanner(pdm_cfg, BeTopMotionModel(inference, mm_cfg))


__all__ = [
    "MOTION_MODES", "BeTopMotionModel", "BeTopMotionModelConfig", "BeTopPDMPlanner", "build_betop_pdm_planner",
    "check_num_decoded_agents",
    "forecast_from_outputs", "resample_poses",
]
