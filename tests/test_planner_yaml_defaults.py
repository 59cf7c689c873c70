"""The planner YAMLs repeat the core config dataclasses' defaults: they must not drift from them.

The planner configs write their defaults out so that a reader (and a Hydra override without ``+``)
sees every option; the dataclasses stay the one source. These checks read the YAML files and the
dataclasses only, so they run without the nuPlan devkit and fail the moment a YAML value and its
dataclass default differ.
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path
from typing import Dict, List

import yaml

from betop_planner.planners.betop import BeTopPlannerConfig
from betop_planner.planners.pdm.betop_motion_model import BeTopMotionModelConfig
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig

REPO_ROOT = Path(__file__).resolve().parents[1]
CORE_PLANNER_CONFIGS = REPO_ROOT / "betop_planner" / "config" / "planner"
PLANNER_CONFIGS = REPO_ROOT / "betop_planner" / "config" / "nuplan" / "planner"
MAP_API = REPO_ROOT / "betop_planner" / "nuplan" / "map_api.py"
CLASS_NAMES = {"betop": "NuPlanBeTopPlanner", "betop_pdm": "NuPlanBeTopPDMPlanner", "pdm_closed": "NuPlanPDMClosedPlanner"}
#: the core config dataclasses behind each planner name (the registry's)
CONFIG_CLASSES: Dict[str, List[type]] = {
    "betop": [BeTopPlannerConfig],
    "betop_pdm": [BeTopMotionModelConfig, PDMClosedConfig],
    "pdm_closed": [PDMClosedConfig],
}


def _defaults(classes: List[type]) -> Dict[str, object]:
    """:param classes: config dataclasses. :return: field name -> default (fields with a plain default)."""
    defaults: Dict[str, object] = {}
    for cls in classes:
        defaults.update({f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING})
    return defaults


def _default_map_radius() -> float:
    """:return: ``DEFAULT_RADIUS`` of ``nuplan/map_api.py``, read from its source (the module imports the devkit)."""
    for node in ast.parse(MAP_API.read_text(encoding="utf-8")).body:
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(isinstance(t, ast.Name) and t.id == "DEFAULT_RADIUS" for t in targets):
                return float(ast.literal_eval(node.value))
    raise AssertionError(f"{MAP_API} defines no DEFAULT_RADIUS")


def test_planner_yaml_defaults_match_core_configs() -> None:
    """The values written in the planner YAMLs are the core config dataclasses' defaults."""
    cases = {"betop": [BeTopPlannerConfig], "betop_pdm": [BeTopMotionModelConfig, PDMClosedConfig], "pdm_closed": [PDMClosedConfig]}
    for name, classes in cases.items():
        node = yaml.safe_load((PLANNER_CONFIGS / f"{name}.yaml").read_text())[name]
        assert node["_target_"] == f"betop_planner.nuplan.betop_planners.{CLASS_NAMES[name]}"
        defaults = {}
        for cls in classes:
            defaults.update({f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING})
        fields = {k: v for k, v in node.items() if k not in ("_target_", "_convert_", "checkpoint", "map_radius")}
        assert fields, name
        for key, value in fields.items():
            assert key in defaults, f"{name}.yaml: '{key}' is no core config field"
            assert value == defaults[key], f"{name}.yaml: {key}={value!r}, core default {defaults[key]!r}"
        if "checkpoint" in node:
            assert node["checkpoint"] is None  # the core default decides


def test_core_planner_yaml_params_match_core_configs() -> None:
    """``config/planner/<name>.yaml`` params are fields of the planner's config with its default values."""
    for name, classes in CONFIG_CLASSES.items():
        node = yaml.safe_load((CORE_PLANNER_CONFIGS / f"{name}.yaml").read_text())
        assert node["name"] == name
        defaults = _defaults(classes)
        for key, value in (node["params"] or {}).items():
            assert key in defaults, f"config/planner/{name}.yaml: '{key}' is no core config field"
            assert value == defaults[key], f"config/planner/{name}.yaml: {key}={value!r}, core default {defaults[key]!r}"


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
    assert nuplan["_target_"] == "betop_planner.nuplan.betop_planners.NuPlanBeTopNetworkPlanner"
    for where, params in (("core", core["params"]), ("nuplan", nuplan)):
        fields = {k: v for k, v in params.items() if k not in ("_target_", "_convert_", "checkpoint", "map_radius")}
        for key in PRESETS["betop_network"]:
            assert key in fields, f"{where} betop_network.yaml does not show the preset's '{key}'"
        for key, value in fields.items():
            assert key in expected, f"{where} betop_network.yaml: '{key}' is no core config field"
            assert value == expected[key], f"{where} betop_network.yaml: {key}={value!r}, preset {expected[key]!r}"
