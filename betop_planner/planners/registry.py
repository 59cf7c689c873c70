"""Planner names -> factories taking keyword configuration (what configs and the CLI resolve).

Only the baselines are registered here; other planners add themselves with :func:`register_planner`.

Options are coerced by their config fields' declared types before a factory sees them
(:func:`~betop_planner.common.overrides.coerce_fields`), so a value of the wrong type fails with
one line naming its key (``planner.params.num_threads: expected an integer, got 'abc'``), not
inside the planner (``invalid literal for int()``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

from betop_planner.common.overrides import WiringError, coerce_fields
from betop_planner.planners.baselines import (
    ConstantVelocityConfig,
    ConstantVelocityPlanner,
    LogReplayConfig,
    LogReplayPlanner,
    PlannerConfigError,
)
from betop_planner.planners.constant_acceleration import ConstantAccelerationConfig, ConstantAccelerationPlanner
from betop_planner.planners.idm_planner import IDMPlanner, IDMPlannerConfig
from betop_planner.planners.interface import AbstractPlanner
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig, PDMClosedPlanner

PlannerFactory = Callable[..., AbstractPlanner]
#: () -> the config dataclasses whose fields a planner's options set (a callable: the BeTop ones import torch)
OptionTypes = Callable[[], Sequence[type]]
#: where ``betop simulate`` / ``pdm_score`` / ``render`` read a planner's options
PLANNER_PARAMS_KEY = "planner.params"


def _config_factory(planner_cls: Callable[[Any], AbstractPlanner], config_cls: type, name: str) -> PlannerFactory:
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
    from betop_planner.planners.betop.planner import build_betop_planner

    return build_betop_planner(**kwargs)


def _betop_network_factory(**kwargs: Any) -> AbstractPlanner:
    """BeTop over the network's own plans only (the ``betop_network`` preset); imported lazily (torch)."""
    from betop_planner.planners.betop.planner import build_betop_network_planner

    return build_betop_network_planner(**kwargs)


def _betop_pdm_factory(**kwargs: Any) -> AbstractPlanner:
    """PDM-Closed with the BeTopNet motion model; imported lazily (torch)."""
    from betop_planner.planners.betop_pdm import build_betop_pdm_planner

    return build_betop_pdm_planner(**kwargs)


def _betop_option_types() -> Sequence[type]:
    """:return: the BeTop planner's config class (torch-free)."""
    from betop_planner.planners.betop.config import BeTopPlannerConfig

    return (BeTopPlannerConfig,)


def _betop_preset(name: str) -> Callable[[], Mapping[str, Any]]:
    """:return: () -> the preset's nested field values, merged under the options before they are
    coerced (a nested mapping coerced first would fill the preset's fields with the defaults)."""

    def preset() -> Mapping[str, Any]:
        from betop_planner.planners.betop.config import PRESETS

        return PRESETS[name]

    return preset


def _betop_pdm_option_types() -> Sequence[type]:
    """:return: BeTop-PDM's config classes (its motion model's, then PDM-Closed's; torch-free)."""
    from betop_planner.planners.betop.config import BeTopMotionModelConfig

    return (BeTopMotionModelConfig, PDMClosedConfig)


_REGISTRY: Dict[str, PlannerFactory] = {
    "log_replay": _config_factory(LogReplayPlanner, LogReplayConfig, "log_replay"),
    "constant_velocity": _config_factory(ConstantVelocityPlanner, ConstantVelocityConfig, "constant_velocity"),
    "idm": _config_factory(IDMPlanner, IDMPlannerConfig, "idm"),
    "constant_acceleration": _config_factory(ConstantAccelerationPlanner, ConstantAccelerationConfig, "constant_acceleration"),
    "pdm_closed": _config_factory(PDMClosedPlanner, PDMClosedConfig, "pdm_closed"),
    "betop": _betop_factory,
    "betop_network": _betop_network_factory,
    "betop_pdm": _betop_pdm_factory,
}
_OPTION_TYPES: Dict[str, OptionTypes] = {
    "log_replay": lambda: (LogReplayConfig,),
    "constant_velocity": lambda: (ConstantVelocityConfig,),
    "idm": lambda: (IDMPlannerConfig,),
    "constant_acceleration": lambda: (ConstantAccelerationConfig,),
    "pdm_closed": lambda: (PDMClosedConfig,),
    "betop": _betop_option_types,
    "betop_network": _betop_option_types,
    "betop_pdm": _betop_pdm_option_types,
}
#: planner -> () -> nested option values merged under the caller's (the BeTop presets)
_PRESET_OPTIONS: Dict[str, Callable[[], Mapping[str, Any]]] = {name: _betop_preset(name) for name in ("betop", "betop_network")}


def register_planner(name: str, factory: PlannerFactory, overwrite: bool = False, option_types: Optional[OptionTypes] = None) -> None:
    """Add a planner factory under a name.

    :param name: planner name.
    :param factory: callable taking keyword options and returning a planner.
    :param overwrite: replace an existing entry instead of raising.
    :param option_types: () -> the config dataclasses whose field types coerce the options
        (None: options reach the factory as configured).
    """
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"planner '{name}' is already registered")
    _REGISTRY[name] = factory
    _OPTION_TYPES.pop(name, None)
    _PRESET_OPTIONS.pop(name, None)
    if option_types is not None:
        _OPTION_TYPES[name] = option_types


def available_planners() -> List[str]:
    """:return: registered planner names, sorted."""
    return sorted(_REGISTRY)


def build_planner(name: str, **options: Any) -> AbstractPlanner:
    """Build a registered planner from ``planner.params`` options.

    :param name: planner name, e.g. ``"idm"``.
    :param options: keyword configuration of that planner (fields of its config dataclass).
    :return: the planner.
    """
    return build_planner_from(name, options, PLANNER_PARAMS_KEY)


def build_planner_from(name: str, options: Mapping[str, Any], key: str) -> AbstractPlanner:
    """Build a registered planner, its options coerced by their fields' declared types.

    :param name: planner name.
    :param options: its configuration.
    :param key: the config node the options come from, named in a type error (``planner.params``).
    :return: the planner.
    :raises PlannerConfigError: ``<key>.<field>: expected ..., got ...`` for a value of the wrong type.
    """
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown planner '{name}'; available: {available_planners()}") from None
    types = _OPTION_TYPES.get(name)
    if name in _PRESET_OPTIONS:
        from betop_planner.planners.betop.config import merge_options

        options = merge_options(_PRESET_OPTIONS[name](), options)
    try:
        coerced = coerce_fields(types(), options, key) if types is not None else dict(options)
    except WiringError as error:  # a planner's bad option is a planner config error, whatever the cause
        raise PlannerConfigError(str(error)) from None
    return factory(**coerced)
