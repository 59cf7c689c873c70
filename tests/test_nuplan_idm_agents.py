"""Our reactive agents against nuPlan's ``IDMAgents`` observation, step by step under the same ego
(benchmarks/nuplan_idm_stepwise.py; docs/crosscheck.md, "CLS-R"). Each remaining rule of nuPlan's
that ours do not follow by default is shown: off, the agents part; on, they agree at every step.

Skips (with the reason) when the nuPlan devkit is not importable.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); the IDM-agent comparison needs it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")

from benchmark_modules import load_benchmark  # noqa: E402

from betop_planner.nuplan import conversions  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402
from betop_planner.sim.idm_agents import NUPLAN_OPEN_LOOP_TYPES, IDMAgentsConfig  # noqa: E402

pytestmark = pytest.mark.nuplan

stepwise = load_benchmark("nuplan_idm_stepwise")
#: nuPlan's rules where ours keep their own by default
NUPLAN_RULES = IDMAgentsConfig(open_loop_types=NUPLAN_OPEN_LOOP_TYPES, nuplan_starting_segment=True)


def _parting(scenario_type: str, seed: int, config: IDMAgentsConfig, ego: str = "log"):
    log = generate(scenario_type, seed)
    ego_rows = stepwise.ego_sequence(log, ego)
    return log, stepwise.first_parting(stepwise.run_ours(log, ego_rows, config), stepwise.run_nuplan(log, ego_rows))


def test_served_tokens_read_back_and_spell_nothing_nuplan_looks_for() -> None:
    ids = ["ego_lane_lead", "merge_1", "merge_10", "stop_line_car"]
    tokens = [conversions.served_token(i) for i in ids]
    assert [conversions.core_id(t) for t in tokens] == ids
    assert len({len(t) for t in tokens}) == 1 and not any("ego" in t or "stop_line" in t for t in tokens)
    assert not any(a in b for a in tokens for b in tokens if a != b)  # no token inside another
    assert sorted(tokens) == [conversions.served_token(i) for i in sorted(ids)]  # same order as the ids
    assert conversions.core_id("0123456789abcdef") == "0123456789abcdef"  # the devkit's own tokens pass
    with pytest.raises(conversions.ConversionError, match="longer than 32 bytes"):
        conversions.served_token("x" * 33)


@pytest.mark.slow
def test_agents_agree_with_nuplans_at_every_step_and_part_on_text_tokens(monkeypatch) -> None:
    """A merge whose vehicles follow ``ego_lane_lead``: with hex tokens every agent's pose and speed
    agree at every step; served under their ids, nuPlan takes that leader for ego (its token
    contains "ego") and reads ego's speed instead."""
    _, agree = _parting("zipper_merge", 31000, NUPLAN_RULES)
    assert agree.iteration is None and agree.max_state_diff < 1e-9
    monkeypatch.setattr(conversions, "served_token", str)
    monkeypatch.setattr(conversions, "core_id", str)
    log, apart = _parting("zipper_merge", 31000, NUPLAN_RULES)
    assert apart.iteration is not None and apart.what == "state"


@pytest.mark.slow
def test_nuplans_starting_segment_rule_is_an_option() -> None:
    """Westbound vehicles heading -pi: nuPlan's unwrapped heading difference puts one on a turning
    connector (ours: the straight one); with ``nuplan_starting_segment`` they agree."""
    log, apart = _parting("signalized_intersection", 31000, IDMAgentsConfig(open_loop_types=NUPLAN_OPEN_LOOP_TYPES))
    assert apart.iteration == 0 and apart.what == "state"
    assert abs(abs(log.agents.states[apart.row, log.num_history, 2]) - np.pi) < 1e-9
    _, agree = _parting("signalized_intersection", 31000, NUPLAN_RULES)
    assert agree.iteration is None


@pytest.mark.slow
def test_nuplan_drops_a_vehicle_starting_on_a_bridge_connector_with_the_option() -> None:
    """An oncoming vehicle within the last 5 m of a lane linked straight to the next: nuPlan's map
    has a bridge connector there, outside any intersection, so nuPlan drops the vehicle; ours keep
    it unless ``nuplan_starting_segment`` is on."""
    from betop_planner.maps.bridges import BRIDGE_SUFFIX, bridged_map

    log, apart = _parting("parked_vehicle_pass", 31001, IDMAgentsConfig(open_loop_types=NUPLAN_OPEN_LOOP_TYPES))
    assert apart.iteration == 0 and apart.what == "presence" and np.isnan(apart.theirs).all()
    start = log.agents.states[apart.row, log.num_history, :2]
    assert all(BRIDGE_SUFFIX in lane.id for lane in bridged_map(log.map).lanes_containing(start))
    _, agree = _parting("parked_vehicle_pass", 31001, NUPLAN_RULES)
    assert agree.iteration is None


@pytest.mark.slow
def test_bicycles_replay_unless_nuplans_open_loop_list_is_chosen() -> None:
    log, apart = _parting("cyclist_alongside", 31000, IDMAgentsConfig(nuplan_starting_segment=True))
    assert apart.iteration == 0 and apart.what == "presence" and log.agents.types[apart.row] == 2  # BICYCLE
    _, agree = _parting("cyclist_alongside", 31000, NUPLAN_RULES)
    assert agree.iteration is None
