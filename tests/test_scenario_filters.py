"""Facts-of-the-data checks for the nuPlan benchmark scenario filters (no devkit needed)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

FILTER_DIR = Path(__file__).resolve().parents[1] / "betop_planner" / "config" / "nuplan" / "scenario_filter"

# split file -> (token count, source repository, source file, commit read)
SPLITS = {
    "test14_hard": (272, "jchengai/planTF", "config/scenario_filter/test14-hard.yaml", "f54060850649710af8999c12d50598c8aeaa69aa"),
    "test14_random": (249, "jchengai/pluto", "config/scenario_filter/random14_benchmark.yaml", "b9964b649c660f1f4a971d614c66f5992e24c18a"),
    "test14_inter": (1364, "OpenDriveLab/BeTop", "planning/config/scenario_filter/test14-filter.yaml", "ad398d8dbca2a88c10b7e0248f14b64c5535b080"),
}

# the fields of nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter the sources set
DEVKIT_KEYS = {
    "scenario_types",
    "scenario_tokens",
    "log_names",
    "map_names",
    "num_scenarios_per_type",
    "limit_total_scenarios",
    "timestamp_threshold_s",
    "ego_displacement_minimum_m",
    "ego_start_speed_threshold",
    "ego_stop_speed_threshold",
    "speed_noise_tolerance",
    "expand_scenarios",
    "remove_invalid_goals",
    "shuffle",
}
TEST14_TYPES = {
    "behind_long_vehicle",
    "changing_lane",
    "following_lane_with_lead",
    "high_lateral_acceleration",
    "high_magnitude_speed",
    "low_magnitude_speed",
    "near_multiple_vehicles",
    "starting_left_turn",
    "starting_right_turn",
    "starting_straight_traffic_light_intersection_traversal",
    "stationary_in_traffic",
    "stopping_with_lead",
    "traversing_pickup_dropoff",
    "waiting_for_pedestrian_to_cross",
}
TOKEN = re.compile(r"[0-9a-f]{16}")


def load(name: str) -> dict:
    return yaml.safe_load((FILTER_DIR / f"{name}.yaml").read_text())


def header(name: str) -> str:
    lines = (FILTER_DIR / f"{name}.yaml").read_text().splitlines()
    return "\n".join(line for line in lines if line.startswith("#"))


@pytest.mark.parametrize("name", sorted(SPLITS))
def test_filter_has_devkit_schema(name: str) -> None:
    cfg = load(name)
    assert cfg["_target_"] == "nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter"
    assert cfg["_convert_"] == "all"
    assert DEVKIT_KEYS <= set(cfg), DEVKIT_KEYS - set(cfg)
    assert set(cfg) - DEVKIT_KEYS == {"_target_", "_convert_"}
    assert set(cfg["scenario_types"]) == TEST14_TYPES
    assert cfg["timestamp_threshold_s"] == 15
    assert cfg["remove_invalid_goals"] is True
    assert cfg["shuffle"] is False
    assert cfg["num_scenarios_per_type"] is None and cfg["limit_total_scenarios"] is None
    assert cfg["log_names"] is None and cfg["map_names"] is None


@pytest.mark.parametrize("name", sorted(SPLITS))
def test_tokens_count_format_unique(name: str) -> None:
    tokens = load(name)["scenario_tokens"]
    assert isinstance(tokens, list)
    assert len(tokens) == SPLITS[name][0]
    bad = [t for t in tokens if not (isinstance(t, str) and TOKEN.fullmatch(t))]
    assert not bad, bad[:5]
    assert len(set(tokens)) == len(tokens)


@pytest.mark.parametrize("name", sorted(SPLITS))
def test_header_names_source(name: str) -> None:
    count, repo, path, commit = SPLITS[name]
    text = header(name)
    assert f"github.com/{repo}" in text
    assert path in text
    assert commit in text
    assert re.search(rf"Token count:\s+{count}\b", text)
    assert "2026-12-13" in text


def test_splits_are_distinct() -> None:
    tokens = {name: set(load(name)["scenario_tokens"]) for name in SPLITS}
    assert tokens["test14_hard"] != tokens["test14_random"]
    assert tokens["test14_inter"] != tokens["test14_hard"]
    # Test14-Inter is a larger pool than either Test14 list
    assert len(tokens["test14_inter"]) > len(tokens["test14_hard"] | tokens["test14_random"])
