"""The planner YAMLs repeat the core config dataclasses' defaults: they must not drift from them.

The planner configs write their defaults out so that a reader (and a Hydra override without ``+``)
sees every option; the dataclasses stay the one source. These checks read the YAML files and the
dataclasses only, so they run without the nuPlan devkit, and they go both ways: every field a
YAML writes is a config field with its default, and every config field is written, unless
:data:`NOT_WRITTEN` names it with the reason.
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path
from typing import Dict, List, Mapping, NamedTuple

import pytest
import yaml

from betop_planner.planners.betop import BeTopPlannerConfig
from betop_planner.planners.pdm.betop_motion_model import BeTopMotionModelConfig
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig

REPO_ROOT = Path(__file__).resolve().parents[1]
CORE_PLANNER_CONFIGS = REPO_ROOT / "betop_planner" / "config" / "planner"
PLANNER_CONFIGS = REPO_ROOT / "betop_planner" / "config" / "nuplan" / "planner"
MAP_API = REPO_ROOT / "betop_planner" / "nuplan" / "plugin" / "map_api.py"
CLASS_NAMES = {"betop": "NuPlanBeTopPlanner", "betop_pdm": "NuPlanBeTopPDMPlanner", "pdm_closed": "NuPlanPDMClosedPlanner"}
#: the core config dataclasses behind each planner name (the registry's)
CONFIG_CLASSES: Dict[str, List[type]] = {
    "betop": [BeTopPlannerConfig],
    "betop_pdm": [BeTopMotionModelConfig, PDMClosedConfig],
    "pdm_closed": [PDMClosedConfig],
}
#: keys of a nuPlan planner node that are no core config field: Hydra's, and the adapters' map region
ADAPTER_KEYS = ("_target_", "_convert_", "map_radius")
#: keys written with another value than the core default, on purpose: null lets the core default decide
NULL_KEYS = ("checkpoint",)


def _pdm_closed_fields_but(*written: str) -> Dict[str, str]:
    """:param written: the PDM-Closed fields a BeTop-PDM YAML does write.
    :return: every other PDM-Closed field -> why a BeTop-PDM YAML leaves it out."""
    reason = "a PDM-Closed option: added with a plus (the YAML's comment), written out in nuplan/planner/pdm_closed.yaml"
    return {f.name: reason for f in dataclasses.fields(PDMClosedConfig) if f.name not in written}


_NESTED = "a nested ProposalConfig / PDMScorerConfig (default factory): overridden field by field as a mapping"
#: YAML label -> config fields it leaves out -> why
NOT_WRITTEN: Dict[str, Dict[str, str]] = {
    "core/betop": {},
    "nuplan/betop": {},
    "core/betop_pdm": _pdm_closed_fields_but("observation_modes"),
    "nuplan/betop_pdm": _pdm_closed_fields_but("observation_modes"),
    # like idm.yaml, the core PDM-Closed YAML writes no option: its run hash (the planner factory's
    # arguments) then stays that of every PDM-Closed results folder written so far
    "core/pdm_closed": {
        f.name: "the core YAML writes none (params: {}); nuplan/planner/pdm_closed.yaml shows them" for f in dataclasses.fields(PDMClosedConfig)
    },
    "nuplan/pdm_closed": {
        "proposal": _NESTED,
        "scorer": _NESTED,
        "dt": "the step of proposals, forecast and output: nuPlan's 0.1 s log step (common/state.py DT), not a tuning option",
    },
}


class PlannerYaml(NamedTuple):
    """One planner YAML: its label, its option node and the config classes it writes."""

    label: str
    node: Mapping[str, object]
    classes: List[type]


def _planner_yamls() -> List[PlannerYaml]:
    """:return: the core (``config/planner/<name>.yaml`` params) and nuPlan (``config/nuplan/planner``) YAMLs."""
    out = []
    for name, classes in CONFIG_CLASSES.items():
        core = yaml.safe_load((CORE_PLANNER_CONFIGS / f"{name}.yaml").read_text())
        assert core["name"] == name
        out.append(PlannerYaml(f"core/{name}", core["params"] or {}, classes))
        nuplan = yaml.safe_load((PLANNER_CONFIGS / f"{name}.yaml").read_text())[name]
        assert nuplan["_target_"] == f"betop_planner.nuplan.plugin.betop_planners.{CLASS_NAMES[name]}"
        out.append(PlannerYaml(f"nuplan/{name}", nuplan, classes))
    return out


def _defaults(classes: List[type]) -> Dict[str, object]:
    """:param classes: config dataclasses. :return: field name -> default (fields with a plain default)."""
    defaults: Dict[str, object] = {}
    for cls in classes:
        defaults.update({f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING})
    return defaults


def _field_names(classes: List[type]) -> List[str]:
    """:param classes: config dataclasses. :return: every field name, default factories included."""
    return [f.name for cls in classes for f in dataclasses.fields(cls)]


def _default_map_radius() -> float:
    """:return: ``DEFAULT_RADIUS`` of ``nuplan/plugin/map_api.py``, read from its source (the module imports the devkit)."""
    for node in ast.parse(MAP_API.read_text(encoding="utf-8")).body:
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(isinstance(t, ast.Name) and t.id == "DEFAULT_RADIUS" for t in targets):
                return float(ast.literal_eval(node.value))
    raise AssertionError(f"{MAP_API} defines no DEFAULT_RADIUS")


@pytest.mark.parametrize("planner_yaml", _planner_yamls(), ids=lambda p: p.label)
def test_every_yaml_option_is_a_config_field_with_its_default(planner_yaml: PlannerYaml) -> None:
    """The values written in a planner YAML are the core config dataclasses' defaults."""
    label, node, classes = planner_yaml
    defaults = _defaults(classes)
    for key, value in node.items():
        if key in ADAPTER_KEYS:
            continue
        assert key in _field_names(classes), f"{label}.yaml: '{key}' is no core config field"
        if key in NULL_KEYS and label.startswith("nuplan/"):
            assert value is None, f"{label}.yaml: {key} must be null (the core default decides)"
            continue
        assert key in defaults, f"{label}.yaml: '{key}' has no plain default to write"
        assert value == defaults[key], f"{label}.yaml: {key}={value!r}, core default {defaults[key]!r}"


@pytest.mark.parametrize("planner_yaml", _planner_yamls(), ids=lambda p: p.label)
def test_every_config_field_is_in_the_yaml_unless_named_with_a_reason(planner_yaml: PlannerYaml) -> None:
    """A new config field must be written out in each YAML (or named in :data:`NOT_WRITTEN` with why);
    a name there must be a field the YAML really leaves out, so the list cannot go stale."""
    label, node, classes = planner_yaml
    exempt = NOT_WRITTEN[label]
    fields = _field_names(classes)
    missing = sorted(name for name in fields if name not in node and name not in exempt)
    assert not missing, f"{label}.yaml does not write {missing}: add them, or name them in NOT_WRITTEN with the reason"
    stale = sorted(name for name in exempt if name not in fields or name in node)
    assert not stale, f"NOT_WRITTEN['{label}'] names {stale}, which are no field or are written after all"
    assert all(reason.strip() for reason in exempt.values()), f"NOT_WRITTEN['{label}'] has an empty reason"


def test_planner_yaml_map_radius_is_the_adapter_default() -> None:
    """Every nuPlan planner YAML's ``map_radius`` is the adapters' ``DEFAULT_RADIUS``."""
    radius = _default_map_radius()
    for path in sorted(PLANNER_CONFIGS.glob("*.yaml")):
        for name, node in yaml.safe_load(path.read_text()).items():
            if "map_radius" in node:
                assert node["map_radius"] == radius, f"{path.name}: {name}.map_radius={node['map_radius']!r}, DEFAULT_RADIUS {radius!r}"


def test_betop_network_yamls_are_the_preset() -> None:
    """Both ``betop_network`` YAMLs (core and nuPlan) write the core preset's values, and only
    fields of the BeTop config: the preset lives in one place (``PRESETS``), the YAMLs show it."""
    from betop_planner.planners.betop import PRESETS

    expected = {**_defaults([BeTopPlannerConfig]), **PRESETS["betop_network"]}
    core = yaml.safe_load((CORE_PLANNER_CONFIGS / "betop_network.yaml").read_text())
    nuplan = yaml.safe_load((PLANNER_CONFIGS / "betop_network.yaml").read_text())["betop_network"]
    assert core["name"] == "betop_network"
    assert nuplan["_target_"] == "betop_planner.nuplan.plugin.betop_planners.NuPlanBeTopNetworkPlanner"
    for where, params in (("core", core["params"]), ("nuplan", nuplan)):
        fields = {k: v for k, v in params.items() if k not in ("_target_", "_convert_", "checkpoint", "map_radius")}
        for key in PRESETS["betop_network"]:
            assert key in fields, f"{where} betop_network.yaml does not show the preset's '{key}'"
        for key, value in fields.items():
            assert key in expected, f"{where} betop_network.yaml: '{key}' is no core config field"
            assert value == expected[key], f"{where} betop_network.yaml: {key}={value!r}, preset {expected[key]!r}"
