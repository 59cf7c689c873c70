"""Where each executed step's plan comes from (``plan_sources``), and the ``betop_network`` preset."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_centreline_candidates import BASE, NUM_CANDIDATES, SidewaysPlans  # noqa: E402

from betop_planner.common.state import EgoIndex  # noqa: E402
from betop_planner.planners.baselines import PlannerConfigError  # noqa: E402
from betop_planner.planners.betop.config import PRESETS, BeTopPlannerConfig, preset_config, updated  # noqa: E402
from betop_planner.planners.betop.planner import BeTopPlanner  # noqa: E402
from betop_planner.planners.interface import PlannerInitialization, PlannerInput  # noqa: E402
from betop_planner.planners.plan_sources import PLAN_SOURCES, network_share, source_counts, step_count_key  # noqa: E402
from betop_planner.planners.registry import build_planner  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402
from betop_planner.sim.runner import _plan_source_fields  # noqa: E402


@pytest.fixture(scope="module")
def cut_in():
    log = generate("cut_in", 10000)
    return log, log.scene_at(10)


class Raising(torch.nn.Module):
    """A model whose forward raises (the guard must brake, and the step is the guard's)."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.model, self.config = inner, inner.config

    def forward(self, batch, all_layers=False):
        raise RuntimeError("broken on purpose")


def _steps(cfg: BeTopPlannerConfig, model, log, scene, steps: int = 2) -> BeTopPlanner:
    planner = BeTopPlanner(cfg, model=model)
    planner.initialize(PlannerInitialization(log.map, log.route_roadblock_ids, log.mission_goal, log.scenario_id))
    for _ in range(steps):
        planner.compute_planner_trajectory(PlannerInput(10, scene))
    return planner


def _sources(planner: BeTopPlanner):
    report = planner.generate_planner_report()
    return report["plan_source_steps"], report["plan_sources"], report


def test_the_network_plan_and_the_centreline_candidate_are_told_apart(cut_in):
    """Plans drifting off the road: the model-only planner drives a network plan (top-1 exactly
    when the chosen plan is the most confident one); with centreline candidates the step is a
    centreline step. The counts, the flat counters and the per-step list agree."""
    log, scene = cut_in
    model = SidewaysPlans(drift=4.0, speed=float(scene.ego_state[EgoIndex.VX]))
    only = _steps(BASE, model, log, scene)
    steps, counts, report = _sources(only)
    top1 = int(np.argsort(-only.last_step.confidence, kind="stable")[0])
    expected = "network_top1" if only.last_step.chosen == top1 else "network_other"
    assert steps == [expected, expected] and only.last_step.source == expected
    assert counts == {s: (2 if s == expected else 0) for s in PLAN_SOURCES}
    assert report[step_count_key(expected)] == 2
    lined = _steps(updated(BASE, candidates={"centreline": NUM_CANDIDATES}), model, log, scene)
    steps, counts, _ = _sources(lined)
    assert steps == ["centreline", "centreline"] and counts["centreline"] == 2
    assert network_share(counts) == 0.0


def test_a_raised_step_is_the_guards_and_the_safety_net_its_own(cut_in):
    log, scene = cut_in
    model = SidewaysPlans(drift=0.0, speed=float(scene.ego_state[EgoIndex.VX]))
    broken = _steps(dataclasses.replace(BASE, strict=False), Raising(model.model), log, scene, steps=1)
    assert _sources(broken)[0] == ["fallback"]
    # every trunk "within 1 km" of an agent in 1 s: the planner's own safety net brakes
    braking = _steps(updated(BASE, safety={"imminent_distance": 1e3}), model, log, scene, steps=1)
    assert _sources(braking)[0] == ["safety_brake"] and braking.last_step.source == "safety_brake"
    # a new scenario forgets the old steps
    braking.initialize(PlannerInitialization(log.map, log.route_roadblock_ids, log.mission_goal, log.scenario_id))
    assert _sources(braking)[0] == [] and set(_sources(braking)[1].values()) == {0}


def test_runner_row_fields_and_shares():
    assert _plan_source_fields({"num_fallbacks": 0}) == {}  # planners that do not say where plans came from
    fields = _plan_source_fields(
        {"plan_sources": {"network_top1": 1, "centreline": 2}, "plan_source_steps": ["centreline", "network_top1", "centreline"]}
    )
    assert fields == {"plan_sources": {"network_top1": 1, "centreline": 2}, "plan_source_steps": ["centreline", "network_top1", "centreline"]}
    counts = source_counts(("network_top1", "network_other", "braked", "network_top1"))
    assert counts["network_top1"] == 2 and sum(counts.values()) == 4
    assert network_share(counts) == pytest.approx(0.75)
    assert np.isnan(network_share({}))


def test_betop_network_preset_is_the_network_plans_only():
    cfg = preset_config("betop_network")
    assert (cfg.candidates.braked, cfg.candidates.centreline, cfg.cost.drivable_weight) == (0, 0, 0.0)
    assert cfg.cost.pdm_weight > 0 and cfg.cost.lambda_m == BeTopPlannerConfig().cost.lambda_m  # the PDM short-term term stays
    assert preset_config("betop") == BeTopPlannerConfig()
    tuned = preset_config("betop_network", cost={"lambda_m": 0.25})
    assert tuned.cost.lambda_m == 0.25 and tuned.cost.drivable_weight == 0.0  # the caller's options win, field by field
    with pytest.raises(PlannerConfigError, match="unknown field"):
        preset_config("betop_network", centreline=3)
    with pytest.raises(PlannerConfigError, match="unknown BeTop preset"):
        preset_config("betop_nothing")
    planner = build_planner("betop_network", num_threads=1)
    assert planner.name() == "betop_network" and planner.config == preset_config("betop_network", num_threads=1)
    assert build_planner("betop", num_threads=1).name() == "betop"
    assert set(PRESETS) == {"betop", "betop_network"}


def test_the_summary_and_the_table_carry_the_sources(tmp_path):
    """Two scenarios' rows: the summary's shares pool their steps; each flat row gets its network share."""
    import json

    from betop_planner.app.cli import NETWORK_SHARE, flatten_rows, summary_fields
    from betop_planner.metrics import write_results

    def row(name, sources):
        return {
            "scenario_id": name,
            "scenario_type": "cut_in",
            "planner": "betop",
            "challenge": "cls_nr",
            "status": "ok",
            "metrics": {"score": 1.0},
            "plan_sources": sources,
        }

    rows = [
        row("cut_in/0001", {"network_top1": 3, "centreline": 1}),
        row("cut_in/0002", {"network_other": 1, "braked": 3}),
        {**row("cut_in/0003", {}), "plan_sources": None},
    ]
    flat = flatten_rows(rows)
    assert [r.get(NETWORK_SHARE) for r in flat] == [0.75, 0.25, None]
    _, path = write_results(flat, tmp_path, extra=summary_fields(rows))
    summary = json.loads(path.read_text())
    assert summary["plan_sources"] == {"network_top1": 3 / 8, "centreline": 1 / 8, "network_other": 1 / 8, "braked": 3 / 8}
    assert summary_fields([{"scenario_id": "x"}]) == {}  # planners without sources write none
