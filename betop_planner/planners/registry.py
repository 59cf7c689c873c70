"""Planner names -> factories taking keyword configuration (what configs and the CLI resolve).

Only the baselines are registered here; other planners add themselves with :func:`register_planner`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, List, Type

from betop_planner.planners.baselines import (
    ConstantVelocityConfig,
    ConstantVelocityPlanner,
    LogReplayConfig,
    LogReplayPlanner,
    PlannerConfigError,
)
from betop_planner.planners.constant_acceleration import ConstantAccelerationConfig, ConstantAccelerationPlanner
from betop_planner.planners.idm_planner import IDMPlanner, IDMPlannerConfig
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig, PDMClosedPlanner
from betop_planner.planners.interface import AbstractPlanner

PlannerFactory = Callable[..., AbstractPlanner]


def _config_factory(planner_cls: Type[AbstractPlanner], config_cls: type, name: str) -> PlannerFactory:
    """A factory that builds ``config_cls(**kwargs)`` and passes it to ``planner_cls``, naming unknown keys."""
    fields = {f.name for f in dataclasses.fields(config_cls)}

    def factory(**kwargs: Any) -> AbstractPlanner:
        unknown = sorted(set(kwargs) - fields)
        if unknown:
            raise PlannerConfigError(f"planner '{name}' has no option(s) {unknown}; known: {sorted(fields)}")
        return planner_cls(config_cls(**kwargs))

    return factory


def _betop_factory(**kwargs: Any) -> AbstractPlanner:
    """BeTop planner; imported here so that importing the registry does not import torch."""
    from betop_planner.planners.betop import build_betop_planner

    return build_betop_planner(**kwargs)


def _betop_pdm_factory(**kwargs: Any) -> AbstractPlanner:
    """PDM-Closed with the BeTopNet motion model; imported lazily (torch)."""
    from betop_planner.planners.pdm.betop_motion_model import build_betop_pdm_planner

    return build_betop_pdm_planner(**kwargs)


_REGISTRY: Dict[str, PlannerFactory] = {
    "log_replay": _config_factory(LogReplayPlanner, LogReplayConfig, "log_replay"),
    "constant_velocity": _config_factory(ConstantVelocityPlanner, ConstantVelocityConfig, "constant_velocity"),
    "idm": _config_factory(IDMPlanner, IDMPlannerConfig, "idm"),
    "constant_acceleration": _config_factory(ConstantAccelerationPlanner, ConstantAccelerationConfig, "constant_acceleration"),
    "pdm_closed": _config_factory(PDMClosedPlanner, PDMClosedConfig, "pdm_closed"),
    "betop": _betop_factory,
    "betop_pdm": _betop_pdm_factory,
}


def register_planner(name: str, factory: PlannerFactory, overwrite: bool = False) -> None:
    """Add a planner factory under a name.

    :param name: planner name.
    :param factory: callable taking keyword options and returning a planner.
    :param overwrite: replace an existing entry instead of raising.
    """
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"planner '{name}' is already registered")
    _REGISTRY[name] = factory


def available_planners() -> List[str]:
    """:return: registered planner names, sorted."""
    return sorted(_REGISTRY)


def build_planner(name: str, **options: Any) -> AbstractPlanner:
    """Build a registered planner.

    :param name: planner name, e.g. ``"idm"``.
    :param options: keyword configuration of that planner (fields of its config dataclass).
    :return: the planner.
    """
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown planner '{name}'; available: {available_planners()}") from None
    return factory(**options)
