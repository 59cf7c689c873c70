"""The planner YAMLs only select and override: every option's default lives in its config dataclass.

The core (``config/planner``) and nuPlan (``config/nuplan/planner``) YAMLs of the BeTop planners
(and nuPlan's PDM-Closed) select a node of the ConfigStore group ``planner_options``, generated from
the dataclasses (``planners/option_nodes.py``), and write no field themselves; the composed options
are the dataclass defaults, a nested field is overridden without a ``+``, and each field's rule
(``common/checked_fields.py``) refuses a bad value in one line. These checks need no devkit.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Dict

import pytest
import yaml

from betop_planner.app.compose import compose
from betop_planner.common.checked_fields import RULE_KEY
from betop_planner.planners.baselines import PlannerConfigError
from betop_planner.planners.betop.config import (
    PRESETS,
    BeTopMotionModelConfig,
    BeTopPlannerConfig,
    preset_config,
)
from betop_planner.planners.option_nodes import GROUP, planner_option_nodes
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig

REPO_ROOT = Path(__file__).resolve().parents[1]
CORE = REPO_ROOT / "betop_planner" / "config" / "planner"
NUPLAN = REPO_ROOT / "betop_planner" / "config" / "nuplan" / "planner"
#: keys of a nuPlan planner node that are no core config field: Hydra's, the adapter's map region, and
#: the checkpoint, written null so the adapter resolves the core default in Hydra's original folder
ADAPTER_KEYS = {"_target_", "_convert_", "map_radius", "checkpoint"}
CORE_SELECTING = ("betop", "betop_network", "betop_pdm")
NUPLAN_SELECTING = ("betop", "betop_network", "betop_pdm", "pdm_closed")


def _yaml(path: Path) -> Dict[str, Any]:
    return yaml.safe_load(path.read_text(encoding="utf-8"))


@pytest.mark.parametrize("name", CORE_SELECTING)
def test_core_yaml_selects_its_node_and_writes_no_field(name):
    node = _yaml(CORE / f"{name}.yaml")
    assert node["defaults"][0] == {f"/{GROUP}@params": name}
    assert set(node) == {"defaults", "name"} and node["name"] == name


@pytest.mark.parametrize("name", NUPLAN_SELECTING)
def test_nuplan_yaml_selects_its_node_and_writes_only_adapter_keys(name):
    node = _yaml(NUPLAN / f"{name}.yaml")
    assert node["defaults"][0] == {f"/{GROUP}@{name}": name}
    assert set(node[name]) <= ADAPTER_KEYS, f"{name}.yaml writes config fields: {set(node[name]) - ADAPTER_KEYS}"


def test_the_nodes_are_the_dataclass_defaults():
    nodes = planner_option_nodes()
    assert preset_config("betop", **nodes["betop"]) == BeTopPlannerConfig()
    assert preset_config("betop_network", **nodes["betop_network"]) == preset_config("betop_network")
    assert preset_config("betop_network") != BeTopPlannerConfig()  # the preset is not the default
    fields = [f.name for cls in (BeTopMotionModelConfig, PDMClosedConfig) for f in dataclasses.fields(cls)]
    assert set(nodes["betop_pdm"]) == set(fields)


@pytest.mark.parametrize("name", ["betop", "betop_network"])
def test_the_composed_core_options_build_the_preset_and_take_a_nested_override_without_a_plus(name):
    params = compose("simulate", [f"planner={name}"]).planner.params
    assert preset_config(name, **params) == preset_config(name)
    changed = compose("simulate", [f"planner={name}", "planner.params.cost.lambda_m=0.3", "planner.params.num_threads=1"]).planner.params
    config = preset_config(name, **changed)
    assert config.cost.lambda_m == 0.3 and config.num_threads == 1
    assert config.candidates == preset_config(name).candidates  # the rest of the preset holds


def test_a_nested_mapping_merges_over_the_preset_field_by_field():
    config = preset_config("betop_network", candidates={"braked": 2})
    assert config.candidates.braked == 2 and config.candidates.centreline == PRESETS["betop_network"]["candidates"]["centreline"]


RENAMES = [("lambda_m", "cost.lambda_m"), ("centreline_candidates", "candidates.centreline"), ("scoring", "selection.scoring")]


@pytest.mark.parametrize("old, new", RENAMES)
def test_a_flat_name_from_before_0_12_names_its_new_field(old, new):
    with pytest.raises(PlannerConfigError, match=new.replace(".", r"\.")):
        preset_config("betop", **{old: 1})


def _rule_fields(cls: type):
    for f in dataclasses.fields(cls):
        if RULE_KEY in f.metadata:
            yield cls, f
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else None  # type: ignore[misc]
        if dataclasses.is_dataclass(default):
            yield from _rule_fields(type(default))


_BAD = {"int": 1.5, "number": float("nan"), "choice": "no_such_choice", "flag": "no"}
RULED = sorted({(cls.__name__, f.name): (cls, f) for cls, f in [*_rule_fields(BeTopPlannerConfig), *_rule_fields(BeTopMotionModelConfig)]}.items())


@pytest.mark.parametrize("cls, field", [v for _, v in RULED], ids=[f"{c}.{n}" for (c, n), _ in RULED])
def test_every_ruled_field_refuses_a_bad_value_naming_itself(cls, field):
    rule = field.metadata[RULE_KEY]
    cls()  # the default passes its rule
    with pytest.raises(PlannerConfigError, match=f"'{field.name}'"):
        cls(**{field.name: _BAD[rule.kind]})
    if rule.minimum is not None:
        with pytest.raises(PlannerConfigError, match=f"'{field.name}'"):
            cls(**{field.name: rule.minimum - 1})
