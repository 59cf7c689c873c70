"""Wires a training config's data source into the cache: scenario generator (or, lazily, the
nuPlan cache source) -> feature builder -> cache. BeTopNet's model and loss pieces for the
trainer are in :mod:`betop_planner.training.components`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Mapping, Tuple, Union

from betop_planner.common.overrides import WiringError
from betop_planner.features.factory import BUILDER_ID, feature_spec, sample_builder
from betop_planner.training.cache import CacheConfig, build_cache


def log_factory(scenario_type: str, seed: Union[int, str]):
    """:param scenario_type: type name. :param seed: seed. :return: the generated ScenarioLog (picklable top-level function)."""
    from betop_planner.scenarios.generator import generate

    return generate(scenario_type, int(seed))


def scenario_list(build: Mapping[str, Any]) -> List[Tuple[str, int]]:
    """Scenarios of a cache build: (type, seed) pairs, a ``type:seeds,...`` string (or a list of its
    entries), or a named suite.

    :param build: the ``data.build`` node (``scenarios`` or ``suite``).
    :return: [(scenario type, seed)].
    """
    explicit = build.get("scenarios")
    if explicit:
        # Hydra reads an unquoted `a,b` as a sweep, so a list of entries ([train,train_large]) is
        # accepted as well as the quoted string 'train,train_large'.
        if isinstance(explicit, str) or all(isinstance(e, str) for e in explicit):
            from betop_planner.scenarios.suites import parse_scenarios

            text = explicit if isinstance(explicit, str) else ",".join(explicit)
            return [(str(t), int(s)) for t, s in parse_scenarios(text)]
        return [(str(t), int(s)) for t, s in explicit]
    if build.get("suite"):
        from betop_planner.scenarios import suites

        return [(str(t), int(s)) for t, s in suites.suite(str(build["suite"]))]
    raise WiringError("data.build: set `suite` (a named suite) or `scenarios` to build a cache")


def has_nuplan_source(build: Mapping[str, Any]) -> bool:
    """:param build: the ``data.build`` node. :return: whether it names nuPlan scenarios (devkit overrides)."""
    return bool((build.get("nuplan") or {}).get("overrides"))


def cache_build_requested(build: Mapping[str, Any]) -> bool:
    """:param build: the ``data.build`` node. :return: whether it names scenarios to cache (any source)."""
    return bool(build.get("suite") or build.get("scenarios") or has_nuplan_source(build))


def build_cache_from_config(cfg: Mapping[str, Any]) -> Dict[str, object]:
    """Build (or resume) ``data.cache_dir`` from ``data.build`` with the real generator and builder,
    or, when ``data.build.nuplan.overrides`` names a devkit scenario builder + filter, from nuPlan
    scenarios (:mod:`betop_planner.nuplan.plugin.cache_source`; needs the devkit).

    :param cfg: training config (``data.cache_dir``, ``data.build``; optional ``spec`` overrides).
    :return: the cache manifest.
    """
    data = cfg["data"]
    build = data["build"]
    if has_nuplan_source(build):
        from betop_planner.nuplan.plugin.cache_source import build_cache_from_nuplan_config  # needs the devkit

        return build_cache_from_nuplan_config(cfg)
    spec = feature_spec(cfg.get("spec"))
    builder, builder_id = sample_builder(spec), BUILDER_ID
    if build.get("recovery"):
        # the expert's recoveries from a planner's closed-loop states instead of the logs' scenes
        from betop_planner.training.recovery_samples import RecoveryConfig, RecoverySampleBuilder

        recovery = RecoveryConfig.from_node(dict(build["recovery"]))
        builder, builder_id = RecoverySampleBuilder(builder, recovery), BUILDER_ID + recovery.builder_suffix
    config = CacheConfig(
        sample_every=int(build.get("sample_every", 10)),
        scenarios_per_shard=int(build.get("scenarios_per_shard", 16)),
        codec=str(build.get("codec", "deflate")),
        builder_id=builder_id,
    )
    return build_cache(
        Path(data["cache_dir"]),
        scenario_list(build),
        log_factory,
        builder,
        config,
        spec,
        workers=int(build.get("workers", 1)),
    )
