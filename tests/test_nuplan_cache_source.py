"""The training cache over a nuPlan scenario builder + filter: refs by (type, token), a picklable
log factory, the command line, and samples equal to the core path's on the same synthetic logs.

Every test skips (with the reason) when the nuPlan devkit is not importable.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Dict, Tuple

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); nuPlan cache-source tests need it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")

from betop_planner.app.wiring import log_factory as core_log_factory  # noqa: E402
from betop_planner.features.builder import build_sample  # noqa: E402
from betop_planner.features.factory import sample_builder  # noqa: E402
from betop_planner.features.spec import FeatureSpec  # noqa: E402
from betop_planner.nuplan.plugin.cache_source import (  # noqa: E402
    NuPlanSourceError,
    build_cache_from_nuplan_config,
    build_nuplan_cache,
    compose_nuplan_configs,
    list_scenarios,
    main,
    parse_arguments,
)
from betop_planner.nuplan.plugin.scenario_log import scenario_to_log  # noqa: E402
from betop_planner.nuplan.world.scenario import SyntheticScenario  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402
from betop_planner.training.cache import CacheConfig, CacheError, CacheReader, build_cache  # noqa: E402

pytestmark = pytest.mark.nuplan

SCENARIOS = "cut_in:10000,stop_and_go:10000"
OVERRIDES = ["scenario_builder=betop_synthetic", "scenario_filter=betop_synthetic_all", f"scenario_builder.scenarios='{SCENARIOS}'"]
REFS = [("cut_in", 10000), ("stop_and_go", 10000)]
SAMPLE_EVERY = 60
MAP_KEYS = (
    "map_points",
    "map_points_mask",
    "map_mask",
    "map_type",
    "map_on_route",
    "map_traffic_light",
    "map_speed_limit",
    "map_has_speed_limit",
    "topo_map",
)


@pytest.fixture(scope="module")
def configs() -> Tuple[dict, dict]:
    """:return: composed (scenario_builder, scenario_filter) configs of the synthetic builder."""
    return compose_nuplan_configs(OVERRIDES)


def _samples(root: Path) -> Dict[Tuple[str, int], Dict[str, np.ndarray]]:
    reader = CacheReader(root)
    out = {}
    for s in range(reader.num_shards):
        shard = reader.load_shard(s)
        for j in range(shard.num_samples):
            out[(str(shard.scenario_ids[j]), int(shard.iterations[j]))] = shard.sample(j)
    return out


def test_listing_gives_type_token_refs_and_a_picklable_factory(configs) -> None:
    """Refs are (scenario_type, token) in the builder's order; the factory rebuilds a scenario by token, pickled."""
    refs, factory = list_scenarios(*configs)
    assert refs == [("cut_in", "cut_in-10000"), ("stop_and_go", "stop_and_go-10000")]
    clone = pickle.loads(pickle.dumps(factory))
    log = clone("stop_and_go", "stop_and_go-10000")
    want = scenario_to_log(SyntheticScenario(generate("stop_and_go", 10000)))
    assert log.scenario_id == "stop_and_go-10000"
    np.testing.assert_array_equal(log.ego, want.ego)
    assert log.route_roadblock_ids == want.route_roadblock_ids
    with pytest.raises(NuPlanSourceError, match="'cut_in-10000' has type 'cut_in'"):
        factory("stop_and_go", "cut_in-10000")
    with pytest.raises(Exception, match="cut_in-0042"):
        factory("cut_in", "cut_in-0042")


def test_nuplan_cache_equals_the_core_cache(configs, tmp_path) -> None:
    """The same synthetic scenarios cached through nuPlan and through the core: same samples.

    Agent, ego and topology-between-agents arrays equal the core path's on the original logs;
    the map arrays (and topo_map, built on them) come from the nuPlan view of the map (renamed,
    bridge-split lanes), and equal the core builder on the converted log.
    """
    spec = FeatureSpec()
    ours = build_nuplan_cache(tmp_path / "nuplan", OVERRIDES, {"sample_every": SAMPLE_EVERY, "scenarios_per_shard": 1})
    assert ours["complete"] and ours["num_failed"] == 0 and ours["num_shards"] == 2
    assert [e["scenarios"] for e in ours["shards"]] == [["cut_in/cut_in-10000"], ["stop_and_go/stop_and_go-10000"]]
    config = CacheConfig(sample_every=SAMPLE_EVERY, scenarios_per_shard=1)
    build_cache(tmp_path / "core", REFS, core_log_factory, sample_builder(spec), config, spec)
    got, want = _samples(tmp_path / "nuplan"), _samples(tmp_path / "core")
    assert len(got) == len(want) == 2 * len(range(0, 150, SAMPLE_EVERY))
    for scenario_type, seed in REFS:
        converted = scenario_to_log(SyntheticScenario(generate(scenario_type, seed)))
        for it in range(0, 150, SAMPLE_EVERY):
            mine = got[(f"{scenario_type}-{seed}", it)]
            core = want[(f"{scenario_type}/{seed}", it)]
            assert set(mine) == set(core)
            for key in set(core) - set(MAP_KEYS):
                np.testing.assert_allclose(mine[key], core[key], atol=1e-5, err_msg=key)
            direct = build_sample(converted, it, spec)
            for key in core:
                np.testing.assert_array_equal(mine[key], direct[key], err_msg=key)


def test_training_config_hook_and_resume(tmp_path) -> None:
    """data.build.nuplan.overrides (as the composed training config holds it) drives the build; a rerun resumes."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.create(
        {
            "data": {
                "cache_dir": str(tmp_path / "c"),
                "build": {
                    "sample_every": 100,
                    "scenarios_per_shard": 4,
                    "workers": 1,
                    "nuplan": {"overrides": OVERRIDES[:2] + ["scenario_builder.scenarios='cut_in:10000'"], "log": {"max_iterations": 101}},
                },
            }
        }
    )
    first = build_cache_from_nuplan_config(cfg)
    assert first["num_samples"] == 2 and first["num_scenarios"] == 1
    again = build_cache_from_nuplan_config(cfg)
    assert again["config_hash"] == first["config_hash"] and again["shards"] == first["shards"]
    assert "max_iterations=101" in first["config"]["builder_id"]
    with pytest.raises(NuPlanSourceError, match="overrides is empty"):
        build_cache_from_nuplan_config({"data": {"cache_dir": str(tmp_path / "d"), "build": {"nuplan": {}}}})


def test_command_line_parsing_and_usage_errors(tmp_path, capsys) -> None:
    """Devkit overrides and cache options are split; unknown options and missing cache_dir are refused."""
    devkit, options = parse_arguments(OVERRIDES + ["cache_dir=/x", "workers=2", "+spec.num_polylines=64", "log.map_margin=150"])
    assert devkit == OVERRIDES
    assert options == {"cache_dir": "/x", "workers": 2, "spec": {"num_polylines": 64}, "log": {"map_margin": 150}}
    with pytest.raises(NuPlanSourceError, match="bogus"):
        parse_arguments(["bogus=1"])
    assert main(OVERRIDES) == 2 and "cache_dir" in capsys.readouterr().err
    assert main(["scenario_filter=betop_synthetic_all", f"cache_dir={tmp_path}"]) == 2
    with pytest.raises(NuPlanSourceError, match="planner=idm"):
        compose_nuplan_configs(["planner=idm"])


def test_cache_refuses_refs_that_are_neither_seeds_nor_tokens(tmp_path) -> None:
    """The widened cache key: ints and strs are kept apart in the hash, anything else is refused by name."""
    from betop_planner.training.cache import cache_config_hash

    spec = FeatureSpec()
    assert cache_config_hash(CacheConfig(), spec, [("a", 1)]) != cache_config_hash(CacheConfig(), spec, [("a", "1")])
    with pytest.raises(CacheError, match="float 1.5"):
        build_cache(tmp_path, [("cut_in", 1.5)], core_log_factory, sample_builder(spec))
