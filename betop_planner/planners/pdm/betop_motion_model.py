"""BeTopNet as PDM-Closed's motion model (BeTop-PDM, the paper's "swap BeTopNet into PDM").

:class:`BeTopMotionModel` answers :meth:`~betop_planner.planners.pdm.motion_models.MotionModel.predict`
from BeTopNet's marginal agent predictions. It shares one :class:`~betop_planner.planners.betop_inference.BeTopInference`
(features + forward, cached per scene) with the BeTop planner, so a step that needs both runs the
network once.

Conversion: the model predicts box-centre (x, y, heading) of the agents in feature slots 1..
(``features.builder.select_agents`` order, nearest first) in the present ego frame at 0.1 s steps
1..F. The forecast prepends each agent's present pose from the scene as index 0 (so index 0 is
exact by construction; the network's first step is then 0.1 s later), moves everything to the
world frame, and resamples to the asked step by linear interpolation of (x, y, unwrapped heading).
Steps past the model's horizon hold its last pose. With ``no_reversing`` (the default) vehicles
and cyclists never go back along their heading: where the network sends a waiting or stopping
vehicle backwards (it does, by metres, towards the follower), its pose holds at the farthest point
reached (:func:`~betop_planner.planners.betop_inference.hold_reversals`). With ``mean_off_route`` (the
default) a vehicle outside ego's route lane (merging, crossing, in the next lane) is forecast by the
probability-weighted mean of its modes rather than its top-1 mode, which commits to one order of
passage; leaders and followers in ego's lane keep their top-1, whose braking PDM's TTC check needs,
and so do pedestrians and cyclists. With ``cap_off_route`` (the default, "all") those same
vehicles never go faster than their present speed: their forecast path is kept and retimed
(:func:`~betop_planner.planners.betop_inference.cap_speed`), because where every mode of a vehicle
that ego is about to merge or turn in front of speeds up, PDM's proposals yield to it, and in the
log it yields to ego.

Modes:

- ``"top1"``: each agent's most probable mode, one future.
- ``"joint"``: the ``num_joint`` most probable joint outcomes of the K_M interactive agents (ego's
  topology row, ``topology/joint.py``) as K alternative futures with their joint probabilities
  (renormalised over the kept outcomes; outcomes that do not exist get probability 0); every other
  agent repeats its one future (top-1, or a vehicle's mean off ego's lane) in each of them. The most
  probable joint outcome is every interactive agent's top-1 mode, so without ``mean_off_route``
  "most_likely" occupancy equals "top1".
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Optional

import numpy as np

from betop_planner.planners.baselines import PlannerConfigError
from betop_planner.planners.betop_inference import (
    CAP_ALL,
    CAP_MODES,
    MODE_TOP1,
    MOTION_MODES,
    BeTopInference,
    check_flag,
    check_num_decoded_agents,
    forecast_from_outputs,
    resample_poses,
)
from betop_planner.planners.pdm.motion_models import AgentForecast, ForecastError
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig, PDMClosedPlanner
from betop_planner.planners.shipped import SHIPPED
from betop_planner.scene import Scene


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
    :param no_reversing: hold vehicles and cyclists where their forecast goes back along their
        heading (False: the network's poses as they are).
    :param mean_off_route: vehicles outside ego's route lane get the probability-weighted mean of their
        modes as their one future (False: every agent's top-1 mode).
    :param cap_off_route: which of those vehicles never go faster than their present speed (their
        forecast retimed along its own path): "all" (default), "ahead" (box centre ahead of ego's
        rear axle) or "none".
    """

    checkpoint: Optional[str] = SHIPPED
    device: str = "cpu"
    num_threads: Optional[int] = None
    mode: str = MODE_TOP1
    num_interactive: int = 4
    num_joint: int = 6
    radius: Optional[float] = None
    num_decoded_agents: Optional[int] = None
    no_reversing: bool = True
    mean_off_route: bool = True
    cap_off_route: str = CAP_ALL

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
        check_flag(self.no_reversing, "no_reversing", "BeTop motion model")
        check_flag(self.mean_off_route, "mean_off_route", "BeTop motion model")
        if self.cap_off_route not in CAP_MODES:
            raise PlannerConfigError(f"BeTop motion model 'cap_off_route' must be one of {CAP_MODES}, got {self.cap_off_route!r}")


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
            outputs,
            scene,
            horizon_steps,
            dt,
            cfg.mode,
            cfg.num_interactive,
            cfg.num_joint,
            cfg.radius,
            cfg.no_reversing,
            cfg.mean_off_route,
            cfg.cap_off_route,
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
    mm_fields = {f.name for f in fields(BeTopMotionModelConfig)}
    pdm_fields = {f.name for f in fields(PDMClosedConfig)}
    unknown = sorted(set(options) - mm_fields - pdm_fields)
    if unknown:
        raise PlannerConfigError(f"planner 'betop_pdm' has no option(s) {unknown}; known: {sorted(mm_fields | pdm_fields)}")
    mm_cfg = BeTopMotionModelConfig(**{k: v for k, v in options.items() if k in mm_fields})
    pdm_cfg = PDMClosedConfig(**{k: v for k, v in options.items() if k in pdm_fields})
    inference = BeTopInference.from_checkpoint(
        mm_cfg.checkpoint,
        device=mm_cfg.device,
        num_threads=mm_cfg.num_threads,
        num_decoded_agents=mm_cfg.num_decoded_agents,
    )
    return BeTopPDMPlanner(pdm_cfg, BeTopMotionModel(inference, mm_cfg))


# The forecast names are re-exported: they are this motion model's modes and conversion.
__all__ = [
    "MOTION_MODES",
    "BeTopMotionModel",
    "BeTopMotionModelConfig",
    "BeTopPDMPlanner",
    "build_betop_pdm_planner",
    "check_num_decoded_agents",
    "forecast_from_outputs",
    "resample_poses",
]
