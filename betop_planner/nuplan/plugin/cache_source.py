"""nuPlan scenarios as a source for the core's training cache.

The cache keys scenarios by ``(scenario_type, key)`` and rebuilds each one in a worker with a
picklable log factory. Here the key is the nuPlan scenario token: :func:`list_scenarios` runs the
devkit's scenario builder + scenario filter (Hydra configs, composed from the devkit's config
tree) once to list ``(scenario_type, token)`` refs, and :class:`NuPlanLogFactory` rebuilds one
scenario by token (the filter narrowed to it) and converts it with :func:`scenario_to_log`.

Command line (anything not ``scenario_builder*`` / ``scenario_filter*`` configures the cache)::

    python -m betop_planner.nuplan.plugin.cache_source scenario_builder=betop_synthetic \
        scenario_filter=betop_synthetic_all "scenario_builder.scenarios='cut_in:10000-10002'" \
        cache_dir=cache/nuplan_train sample_every=10 workers=2
"""

from __future__ import annotations

import dataclasses
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario
from nuplan.planning.scenario_builder.abstract_scenario_builder import AbstractScenarioBuilder
from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
from omegaconf import OmegaConf

from betop_planner.features.factory import BUILDER_ID, feature_spec, sample_builder
from betop_planner.features.spec import FeatureSpec
from betop_planner.nuplan.plugin.scenario_log import ScenarioLogConfig, scenario_to_log
from betop_planner.scene import ScenarioLog
from betop_planner.training.cache import CacheConfig, ScenarioRef, build_cache

logger = logging.getLogger(__name__)

#: the devkit's config module whose primary config holds the scenario_builder / scenario_filter groups
#: (default_common composes in well under a second; default_simulation takes several seconds)
NUPLAN_CONFIG_MODULE = "nuplan.planning.script.config.common"
NUPLAN_PRIMARY_CONFIG = "default_common"
#: betop's nuPlan configs (betop_synthetic etc.), set explicitly so composing works whether or not
#: the Hydra search-path plugin is importable
NUPLAN_SEARCH_PATH = ("pkg://betop_planner.config.nuplan",)
#: config groups a command line may set here (splitter: for filters that read ``${splitter...}``)
DEVKIT_GROUPS = ("scenario_builder", "scenario_filter", "splitter")
#: cache options of the command line and their defaults
CACHE_DEFAULTS: Dict[str, Any] = {
    "cache_dir": None,
    "sample_every": 10,
    "first_iteration": 0,
    "last_iteration": None,
    "scenarios_per_shard": 16,
    "codec": "deflate",
    "workers": 1,
    "overwrite": False,
    "spec": {},
    "log": {},
}


class NuPlanSourceError(ValueError):
    """The nuPlan scenario source is misconfigured or a token cannot be found (the message names it)."""


def _is_devkit_override(override: str) -> bool:
    """:param override: a Hydra override. :return: True when it targets the devkit's builder or filter."""
    key = override.lstrip("+~").split("=", 1)[0]
    return key.split(".", 1)[0] in DEVKIT_GROUPS


def compose_nuplan_configs(overrides: Sequence[str]) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """Compose the devkit's ``scenario_builder`` and ``scenario_filter`` nodes (resolved, plain dicts).

    :param overrides: Hydra overrides such as ``scenario_builder=betop_synthetic``.
    :return: (scenario_builder config, scenario_filter config).
    """
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    bad = [o for o in overrides if not _is_devkit_override(o)]
    if bad:
        raise NuPlanSourceError(f"only {' / '.join(DEVKIT_GROUPS)} overrides are composed here, got {bad}")
    search = "hydra.searchpath=[" + ",".join(NUPLAN_SEARCH_PATH) + "]"
    GlobalHydra.instance().clear()
    initialize_config_module(NUPLAN_CONFIG_MODULE, version_base=None)
    try:
        cfg = compose(NUPLAN_PRIMARY_CONFIG, overrides=[search, *overrides])
    finally:
        GlobalHydra.instance().clear()
    return (
        OmegaConf.to_container(cfg.scenario_builder, resolve=True),  # type: ignore[return-value]
        OmegaConf.to_container(cfg.scenario_filter, resolve=True),
    )


def _instantiate(config: Mapping[str, Any], what: str) -> Any:
    from hydra.utils import instantiate

    if "_target_" not in config:
        raise NuPlanSourceError(f"{what} config has no _target_: {dict(config)}")
    return instantiate(OmegaConf.create(dict(config)))


def _sequential_worker():  # type: ignore[no-untyped-def]
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    return Sequential()


@dataclass(frozen=True)
class NuPlanLogFactory:
    """Picklable ``(scenario_type, token) -> ScenarioLog`` over a devkit scenario builder + filter.

    :param scenario_builder: resolved Hydra config of the scenario builder.
    :param scenario_filter: resolved Hydra config of the scenario filter (the listing's filter).
    :param log_config: conversion settings.
    :param log_names: (token, log name) pairs known from the listing; narrow each lookup to one log.
    """

    scenario_builder: Dict[str, Any]
    scenario_filter: Dict[str, Any]
    log_config: ScenarioLogConfig = ScenarioLogConfig()
    log_names: Tuple[Tuple[str, str], ...] = ()
    _builder: Optional[AbstractScenarioBuilder] = field(default=None, init=False, repr=False, compare=False)
    _worker: Any = field(default=None, init=False, repr=False, compare=False)

    def __getstate__(self) -> Dict[str, Any]:
        """Ship configs, not the instantiated builder (a worker makes its own)."""
        state = dict(self.__dict__)
        state["_builder"] = None
        state["_worker"] = None
        return state

    def __setstate__(self, state: Dict[str, Any]) -> None:
        """:param state: from :meth:`__getstate__`."""
        self.__dict__.update(state)

    def builder(self) -> AbstractScenarioBuilder:
        """:return: the scenario builder (instantiated once per process)."""
        if self._builder is None:
            object.__setattr__(self, "_builder", _instantiate(self.scenario_builder, "scenario_builder"))
        return self._builder  # type: ignore[return-value]

    def worker(self) -> Any:
        """:return: the in-process worker pool handed to ``get_scenarios`` (made once per process)."""
        if self._worker is None:
            object.__setattr__(self, "_worker", _sequential_worker())
        return self._worker

    def base_filter(self) -> ScenarioFilter:
        """:return: the listing's scenario filter."""
        scenario_filter = _instantiate(self.scenario_filter, "scenario_filter")
        if not isinstance(scenario_filter, ScenarioFilter):
            raise NuPlanSourceError(f"scenario_filter config builds a {type(scenario_filter).__name__}, not a ScenarioFilter")
        return scenario_filter

    def scenario(self, scenario_type: str, token: str) -> AbstractScenario:
        """Rebuild one listed scenario.

        :param scenario_type: its type (checked).
        :param token: its token.
        :return: the nuPlan scenario.
        """
        log_name = dict(self.log_names).get(token)
        base = self.base_filter()
        narrowed = dataclasses.replace(
            base,
            scenario_tokens=[token],
            log_names=[log_name] if log_name is not None else base.log_names,
            num_scenarios_per_type=None,
            limit_total_scenarios=None,
            shuffle=False,
        )
        found = [s for s in self.builder().get_scenarios(narrowed, self.worker()) if s.token == token]
        if not found:
            raise NuPlanSourceError(f"scenario token '{token}' (type '{scenario_type}') is not produced by the scenario builder")
        if found[0].scenario_type != scenario_type:
            raise NuPlanSourceError(f"scenario token '{token}' has type '{found[0].scenario_type}', the cache ref says '{scenario_type}'")
        return found[0]

    def __call__(self, scenario_type: str, token: object) -> ScenarioLog:
        """:param scenario_type: type. :param token: scenario token. :return: the converted log."""
        return scenario_to_log(self.scenario(str(scenario_type), str(token)), self.log_config)


def list_scenarios(
    scenario_builder: Mapping[str, Any], scenario_filter: Mapping[str, Any], log_config: ScenarioLogConfig = ScenarioLogConfig()
) -> Tuple[List[ScenarioRef], NuPlanLogFactory]:
    """Run the builder + filter once: the cache's scenario refs and the factory that rebuilds them.

    :param scenario_builder: resolved scenario builder config.
    :param scenario_filter: resolved scenario filter config.
    :param log_config: conversion settings.
    :return: ([(scenario_type, token)] in the builder's order, log factory).
    """
    probe = NuPlanLogFactory(dict(scenario_builder), dict(scenario_filter), log_config)
    scenarios = probe.builder().get_scenarios(probe.base_filter(), probe.worker())
    refs: List[ScenarioRef] = []
    names: List[Tuple[str, str]] = []
    seen = set()
    for s in scenarios:
        token = str(s.token)
        if token in seen:  # a token names one scenario; the cache must not hold it twice
            continue
        seen.add(token)
        refs.append((str(s.scenario_type), token))
        names.append((token, str(s.log_name)))
    factory = NuPlanLogFactory(dict(scenario_builder), dict(scenario_filter), log_config, tuple(names))
    return refs, factory


def cache_builder_id(log_config: ScenarioLogConfig) -> str:
    """:param log_config: conversion settings. :return: the builder id recorded in (and hashed into) the cache."""
    fields_text = ",".join(f"{f.name}={getattr(log_config, f.name)}" for f in dataclasses.fields(log_config))
    return f"{BUILDER_ID}+nuplan:{fields_text}"


def build_nuplan_cache(
    cache_dir: Path,
    devkit_overrides: Sequence[str],
    options: Optional[Mapping[str, Any]] = None,
) -> Dict[str, object]:
    """Build (or resume) a training cache from nuPlan scenarios.

    :param cache_dir: cache directory.
    :param devkit_overrides: ``scenario_builder=...`` / ``scenario_filter=...`` Hydra overrides.
    :param options: cache options (keys of :data:`CACHE_DEFAULTS` except ``cache_dir``).
    :return: the cache manifest.
    """
    opts = {**CACHE_DEFAULTS, **dict(options or {})}
    unknown = sorted(set(opts) - set(CACHE_DEFAULTS))
    if unknown:
        raise NuPlanSourceError(f"unknown cache option(s) {unknown}; valid: {sorted(CACHE_DEFAULTS)}")
    log_fields = {f.name for f in dataclasses.fields(ScenarioLogConfig)}
    bad_log = sorted(set(opts["log"]) - log_fields)
    if bad_log:
        raise NuPlanSourceError(f"unknown log option(s) {bad_log}; valid: {sorted(log_fields)}")
    log_config = ScenarioLogConfig(**dict(opts["log"]))
    spec: FeatureSpec = feature_spec(opts["spec"])
    builder_cfg, filter_cfg = compose_nuplan_configs(devkit_overrides)
    refs, factory = list_scenarios(builder_cfg, filter_cfg, log_config)
    if not refs:
        raise NuPlanSourceError(f"the scenario builder + filter {list(devkit_overrides)} select no scenarios")
    logger.info("nuPlan cache source: %d scenarios", len(refs))
    config = CacheConfig(
        sample_every=int(opts["sample_every"]),
        first_iteration=int(opts["first_iteration"]),
        last_iteration=None if opts["last_iteration"] is None else int(opts["last_iteration"]),
        scenarios_per_shard=int(opts["scenarios_per_shard"]),
        codec=str(opts["codec"]),
        builder_id=cache_builder_id(log_config),
    )
    return build_cache(
        Path(cache_dir),
        refs,
        factory,
        sample_builder(spec),
        config,
        spec,
        workers=int(opts["workers"]),
        overwrite=bool(opts["overwrite"]),
    )


def build_cache_from_nuplan_config(cfg: Mapping[str, Any]) -> Dict[str, object]:
    """The training config's hook: ``data.build.nuplan.overrides`` (a list of devkit overrides) set.

    Reads ``data.cache_dir`` and ``data.build`` (sample_every, scenarios_per_shard, codec, workers)
    as :func:`betop_planner.app.wiring.build_cache_from_config` does, plus optional
    ``data.build.nuplan.log`` (:class:`ScenarioLogConfig` fields) and ``spec`` overrides.

    :param cfg: training config.
    :return: the cache manifest.
    """
    data = cfg["data"]
    build = data["build"]
    nuplan = build.get("nuplan") or {}
    overrides = list(nuplan.get("overrides") or [])
    if not overrides:
        raise NuPlanSourceError("data.build.nuplan.overrides is empty: name scenario_builder=... and scenario_filter=...")
    options = {
        "sample_every": int(build.get("sample_every", 10)),
        "scenarios_per_shard": int(build.get("scenarios_per_shard", 16)),
        "codec": str(build.get("codec", "deflate")),
        "workers": int(build.get("workers", 1)),
        "spec": dict(cfg.get("spec") or {}),
        "log": dict(nuplan.get("log") or {}),
    }
    return build_nuplan_cache(Path(data["cache_dir"]), overrides, options)


def parse_arguments(argv: Sequence[str]) -> Tuple[List[str], Dict[str, Any]]:
    """Split a command line into devkit overrides and cache options.

    :param argv: ``key=value`` arguments.
    :return: (devkit overrides, cache options).
    """
    devkit = [a for a in argv if _is_devkit_override(a)]
    rest = [a for a in argv if not _is_devkit_override(a)]
    malformed = [a for a in rest if "=" not in a]
    if malformed:
        raise NuPlanSourceError(f"arguments must be key=value, got {malformed}")
    options = OmegaConf.to_container(OmegaConf.from_dotlist([a.lstrip("+") for a in rest]), resolve=True)
    unknown = sorted(set(options) - set(CACHE_DEFAULTS))  # type: ignore[arg-type]
    if unknown:
        raise NuPlanSourceError(f"unknown option(s) {unknown}; valid: {sorted(CACHE_DEFAULTS)} plus the groups {list(DEVKIT_GROUPS)}")
    return devkit, dict(options)  # type: ignore[arg-type]


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m betop_planner.nuplan.plugin.cache_source scenario_builder=... scenario_filter=... cache_dir=...``.

    :param argv: arguments (``sys.argv[1:]`` when None).
    :return: exit status.
    """
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        devkit, options = parse_arguments(list(sys.argv[1:] if argv is None else argv))
        cache_dir = options.pop("cache_dir", None)
        if not cache_dir:
            raise NuPlanSourceError("cache_dir=... is required")
        if not any(o.lstrip("+~").startswith("scenario_builder=") for o in devkit):
            raise NuPlanSourceError("scenario_builder=... is required (e.g. scenario_builder=betop_synthetic or nuplan_mini)")
    except NuPlanSourceError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    manifest = build_nuplan_cache(Path(cache_dir), devkit, options)
    print(
        f"cache {cache_dir}: {manifest.get('num_samples')} samples in {manifest.get('num_shards')} shards "
        f"from {manifest.get('num_scenarios')} nuPlan scenarios ({manifest.get('num_failed')} failed)"
    )
    return 0 if manifest.get("complete") else 1


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "CACHE_DEFAULTS",
    "NuPlanLogFactory",
    "NuPlanSourceError",
    "build_cache_from_nuplan_config",
    "build_nuplan_cache",
    "cache_builder_id",
    "compose_nuplan_configs",
    "list_scenarios",
    "main",
    "parse_arguments",
]
