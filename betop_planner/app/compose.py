"""Hydra composition of the package's own configs (``config/``), so overrides behave as in
nuPlan's scripts and a bad one is a one-line :class:`ConfigError` naming the choices."""

from __future__ import annotations

import difflib
import hashlib
import re
from pathlib import Path
from typing import List, Sequence

from omegaconf import DictConfig, OmegaConf

CONFIG_MODULE = "betop_planner.config"
CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"


#: the resolver that names a run's scenarios in default output folders: ``${betop_scenario_set:${suite},${scenarios}}``
SCENARIO_SET_RESOLVER = "betop_scenario_set"
#: hex digits of an explicit list's hash in its folder name
_LIST_HASH_CHARS = 8


class ConfigError(ValueError):
    """A command cannot start as asked; the one-line message names the override or file and the choices."""


def scenario_set_name(suite: object, scenarios: object) -> str:
    """Name a run's scenarios for its default output folder.

    An explicit list gets a folder of its own, ``custom_<hash of the list>``: the rows' config hash
    holds the list, so a shared folder (the suite's) would refuse the second of two lists, and a
    list run must not land among the suite's rows.

    :param suite: the ``suite`` key.
    :param scenarios: the ``scenarios`` key (None or empty: the suite runs).
    :return: the suite's name, or ``custom_<8 hex digits>``.
    """
    if scenarios is None or not str(scenarios).strip():
        return str(suite)
    digest = hashlib.sha256(str(scenarios).strip().encode("utf-8")).hexdigest()
    return f"custom_{digest[:_LIST_HASH_CHARS]}"


def _register_resolvers() -> None:
    if not OmegaConf.has_resolver(SCENARIO_SET_RESOLVER):
        OmegaConf.register_new_resolver(SCENARIO_SET_RESOLVER, scenario_set_name)


def _hydra_compose(config_name: str, overrides: Sequence[str]) -> DictConfig:
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from betop_planner.planners.option_nodes import register_planner_options

    register_planner_options()  # the planner YAMLs select these nodes
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module=CONFIG_MODULE, version_base=None):
        return hydra_compose(config_name=config_name, overrides=list(overrides))


def _group_choices(group: str) -> List[str]:
    """:param group: a config group, e.g. ``planner``. :return: its option names (YAML files)."""
    return sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))


def _suggest(name: str, known: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(known), n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _keys_at(config_name: str, dotted: str, overrides: Sequence[str] = ()) -> List[str]:
    """:return: the keys of the node above ``dotted`` (for the message), in the config composed with
    the overrides that pick group options (``planner=idm``), so the keys are those of the chosen option."""
    picks = [o for o in overrides if "=" in o and o[0] not in "+~" and "." not in o.split("=", 1)[0]]
    try:
        node: object = _hydra_compose(config_name, picks)
    except Exception:  # noqa: BLE001 - one of the picks is itself bad: name the defaults' keys
        node = _hydra_compose(config_name, [])
    for part in dotted.split(".")[:-1]:
        node = node.get(part) if isinstance(node, DictConfig) else None
    return sorted(str(k) for k in node.keys()) if isinstance(node, DictConfig) else []


def _composition_error(config_name: str, error: Exception, overrides: Sequence[str] = ()) -> ConfigError:
    """Hydra's multi-line composition errors -> one line with the known choices."""
    text = str(error)
    missing = re.search(r"Could not find '([^']+)/([^'/]+)'", text)
    if missing:
        group, name = missing.groups()
        choices = _group_choices(group)
        return ConfigError(f"unknown {group} '{name}'{_suggest(name, choices)}; choose one of {choices}")
    override = re.search(r"Could not override '([^']+)'", text)
    if override:
        key = override.group(1)
        known = _keys_at(config_name, key, overrides)
        leaf = key.split(".")[-1]
        where = f" under '{key.rsplit('.', 1)[0]}'" if "." in key else ""
        hint = f"; a new key is added as '+{key}=...'" if not _suggest(leaf, known) else ""
        return ConfigError(f"unknown key '{key}'{_suggest(leaf, known)}; known keys{where}: {known}{hint}")
    return ConfigError(" ".join(line.strip() for line in text.splitlines() if line.strip())[:500])


def compose(config_name: str, overrides: Sequence[str]) -> DictConfig:
    """Compose a command's config with Hydra, so overrides behave as in nuPlan's scripts.

    Bad overrides become one-line :class:`ConfigError` messages: an unknown group option or key
    names the known choices, and ``+key=value`` may not add a top-level key the command does not
    have (Hydra would add it and nothing would read it, e.g. ``+suit=mini``). Nested additions
    (``+model.d_model=64``, ``+planner.params.x=1``) are left to the code that reads them, which
    names unknown fields itself, but their top-level node must exist (``+modl.d_model`` is refused).

    :param config_name: YAML file name under config/ without extension.
    :param overrides: Hydra overrides.
    :return: the resolved config.
    """
    from hydra.errors import HydraException

    _register_resolvers()
    try:
        cfg = _hydra_compose(config_name, overrides)
    except HydraException as error:
        raise _composition_error(config_name, error, overrides) from None
    added = [o.split("=", 1)[0].lstrip("+") for o in overrides if o.startswith("+") and "=" in o]
    top_level = [key.split(".", 1)[0] for key in added]  # '+modl.d_model' would be ignored as silently
    if top_level:
        known = sorted(str(k) for k in _hydra_compose(config_name, []).keys())
        unknown = [key for key in dict.fromkeys(top_level) if key not in known]
        if unknown:
            key = unknown[0]
            raise ConfigError(f"unknown key '+{key}'{_suggest(key, known)}: '{config_name}' has no such option; known keys: {known}")
    OmegaConf.resolve(cfg)
    return cfg
