"""BeTopNet as PDM-Closed's motion model (BeTop-PDM, the paper's "swap BeTopNet into PDM").

:class:`BeTopMotionModel` answers :meth:`~betop_planner.planners.pdm.motion_models.MotionModel.predict`
from BeTopNet's marginal agent predictions. It shares one :class:`~betop_planner.planners.betop.inference.BeTopInference`
(features + forward, cached per scene) with the BeTop planner, so a step that needs both runs the
network once.

Conversion (``forecast.py``): the model predicts box-centre (x, y, heading) of the agents in
feature slots 1.. (``features.builder.select_agents`` order, nearest first) in the present ego
frame at 0.1 s steps 1..F. The forecast prepends each agent's present pose from the scene as index
0 (so index 0 is exact by construction; the network's first step is then 0.1 s later), moves
everything to the world frame, and resamples to the asked step by linear interpolation of (x, y,
unwrapped heading). Steps past the model's horizon hold its last pose. With ``no_reversing`` (the
default) vehicles and cyclists never go back along their heading: where the network sends a
waiting or stopping vehicle backwards (it does, by metres, towards the follower), its pose holds
at the farthest point reached (:func:`~betop_planner.planners.betop.forecast.hold_reversals`).
With ``mean_off_route`` (the default) a vehicle outside ego's route lane (merging, crossing, in the
next lane) is forecast by the probability-weighted mean of its modes rather than its top-1 mode,
which commits to one order of passage; leaders and followers in ego's lane keep their top-1, whose
braking PDM's TTC check needs, and so do pedestrians and cyclists. With ``cap_off_route`` (the
default, "all") those same vehicles never go faster than their present speed: their forecast path
is kept and retimed (:func:`~betop_planner.planners.betop.forecast.cap_speed`), because where every
mode of a vehicle that ego is about to merge or turn in front of speeds up, PDM's proposals yield
to it, and in the log it yields to ego.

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

from typing import Optional

from betop_planner.planners.betop.config import BeTopMotionModelConfig
from betop_planner.planners.betop.forecast import forecast_from_outputs
from betop_planner.planners.betop.inference import BeTopInference
from betop_planner.planners.pdm.motion_models import AgentForecast, ForecastError
from betop_planner.scene import Scene


class BeTopMotionModel:
    """PDM motion model from BeTopNet's agent predictions.

    :param inference: the shared model runner.
    :param config: the forecast (the network fields are used only by the planner's factory).
    """

    def __init__(self, inference: BeTopInference, config: Optional[BeTopMotionModelConfig] = None) -> None:
        self.inference = inference
        self.config = config or BeTopMotionModelConfig()

    def predict(self, scene: Scene, horizon_steps: int, dt: float) -> AgentForecast:
        """:param scene: present scene. :param horizon_steps: T. :param dt: [s].
        :return: forecast of the agents the feature builder selected (index 0 = present pose)."""
        outputs = self.inference.run(scene)
        if not outputs.is_finite():
            raise ForecastError(f"BeTopNet output holds non-finite values at iteration {scene.iteration}")
        f = self.config.forecast
        return forecast_from_outputs(
            outputs, scene, horizon_steps, dt, f.mode, f.num_interactive, f.num_joint, f.radius, f.no_reversing, f.mean_off_route, f.cap_off_route
        )
