"""BeTop-PDM: PDM-Closed with BeTopNet's agent predictions as its motion model (``planner=betop_pdm``).

The planner is PDM-Closed's (``pdm/pdm_closed.py``) stage for stage; only the forecast stage is
BeTopNet's (:class:`~betop_planner.planners.betop.motion_model.BeTopMotionModel`).
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Dict, Optional

from betop_planner.common.overrides import WiringError, dataclass_from
from betop_planner.planners.baselines import PlannerConfigError
from betop_planner.planners.betop.config import RENAMED_MOTION_MODEL, BeTopMotionModelConfig, refuse_renamed
from betop_planner.planners.betop.inference import BeTopInference
from betop_planner.planners.betop.motion_model import BeTopMotionModel
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig, PDMClosedPlanner


class BeTopPDMPlanner(PDMClosedPlanner):
    """PDM-Closed with :class:`BeTopMotionModel` (named ``betop_pdm``; its report adds the network's timings).

    :param config: PDM-Closed configuration.
    :param motion_model: the BeTop motion model.
    """

    def __init__(self, config: Optional[PDMClosedConfig], motion_model: BeTopMotionModel) -> None:
        super().__init__(config, motion_model=motion_model)
        self._betop_model = motion_model

    def name(self) -> str:
        """:return: planner name."""
        return "betop_pdm"

    def generate_planner_report(self) -> Dict[str, object]:
        """:return: PDM-Closed's report plus feature / inference times of BeTopNet."""
        report = super().generate_planner_report()
        report.update(self._betop_model.inference.timing_report())
        return report


def build_betop_pdm_planner(**options: Any) -> BeTopPDMPlanner:
    """Registry factory of ``betop_pdm``: BeTopMotionModelConfig fields go to the motion model, the rest to PDM-Closed.

    :param options: fields of :class:`BeTopMotionModelConfig` and of :class:`PDMClosedConfig` (nested ones as mappings or instances).
    :return: the planner (model loaded once here).
    """
    refuse_renamed(options, RENAMED_MOTION_MODEL, "planner 'betop_pdm'")
    mm_fields = {f.name for f in fields(BeTopMotionModelConfig)}
    pdm_fields = {f.name for f in fields(PDMClosedConfig)}
    unknown = sorted(set(options) - mm_fields - pdm_fields)
    if unknown:
        raise PlannerConfigError(f"planner 'betop_pdm' has no option(s) {unknown}; known: {sorted(mm_fields | pdm_fields)}")
    try:
        mm_cfg = dataclass_from(BeTopMotionModelConfig, {k: v for k, v in options.items() if k in mm_fields}, "planner 'betop_pdm'")
        pdm_cfg = dataclass_from(PDMClosedConfig, {k: v for k, v in options.items() if k in pdm_fields}, "planner 'betop_pdm'")
    except WiringError as error:
        raise PlannerConfigError(str(error)) from None
    inference = BeTopInference.from_checkpoint(
        mm_cfg.checkpoint,
        device=mm_cfg.device,
        num_threads=mm_cfg.num_threads,
        num_decoded_agents=mm_cfg.num_decoded_agents,
    )
    return BeTopPDMPlanner(pdm_cfg, BeTopMotionModel(inference, mm_cfg))
