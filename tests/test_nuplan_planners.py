"""nuPlan planner classes BeTop / BeTop-PDM / PDM-Closed: full runs in nuPlan's Simulation, Hydra
configs (planner groups and sim_configs presets), checkpoint errors and the stage-time report.

Every test skips (with the reason) when the nuPlan devkit is not importable.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); nuPlan planner tests need it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")
torch = pytest.importorskip("torch")

from hydra.utils import instantiate  # noqa: E402
from model_fixtures import TINY_PLANNER_MODEL  # noqa: E402
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization  # noqa: E402
from test_nuplan_adapter import _compose, _planner_input  # noqa: E402

from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.model.checkpoint import save_checkpoint  # noqa: E402
from betop_planner.nuplan.plugin.betop_planners import (  # noqa: E402
    CheckpointPathError,
    CoreStageReport,
    NuPlanBeTopPDMPlanner,
    NuPlanBeTopPlanner,
    NuPlanPDMClosedPlanner,
    resolve_nuplan_checkpoint,
    summarize_stage_segments,
)
from betop_planner.nuplan.plugin.planners import CorePlannerAdapter  # noqa: E402
from betop_planner.nuplan.world.scenario import SyntheticScenario  # noqa: E402
from betop_planner.planners.baselines import PlannerConfigError  # noqa: E402
from betop_planner.planners.betop.config import BeTopPlannerConfig  # noqa: E402
from betop_planner.planners.betop.shipped import SHIPPED, SHIPPED_CHECKPOINT  # noqa: E402

pytestmark = pytest.mark.nuplan

REPO_ROOT = Path(__file__).resolve().parents[1]
PLANNER_CONFIGS = REPO_ROOT / "betop_planner" / "config" / "nuplan" / "planner"
SIM_CONFIGS = REPO_ROOT / "sim_configs"
PRESETS = REPO_ROOT / "betop_planner" / "config" / "nuplan" / "betop_benchmark"
TINY = ModelConfig(**TINY_PLANNER_MODEL)
STAGE_KEYS = ("core_features_mean_ms", "core_inference_mean_ms", "core_scoring_mean_ms")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """:return: a random-weight tiny BeTopNet checkpoint."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    return save_checkpoint(path, BeTopNet(TINY).eval(), dataclasses.asdict(TINY), {"note": "random weights, test"})


@pytest.fixture(scope="module")
def cut_in() -> SyntheticScenario:
    """:return: the synthetic cut-in scenario seen through nuPlan's interface."""
    return SyntheticScenario.from_reference("cut_in", 10000)


def _initialize(planner, scenario: SyntheticScenario) -> None:
    planner.initialize(PlannerInitialization(scenario.get_route_roadblock_ids(), scenario.get_mission_goal(), scenario.map_api))


# ---------------------------------------------------------------------------- full nuPlan runs
@pytest.mark.parametrize("experiment", ["closed_loop_nonreactive_agents", "closed_loop_reactive_agents"])
def test_betop_planner_runs_all_steps_in_nuplan_simulation(checkpoint, cut_in, experiment, tmp_path) -> None:
    """149 steps of nuPlan's Simulation with planner=betop; the report carries the core's stage times."""
    from nuplan.planning.simulation.runner.simulations_runner import SimulationRunner

    from betop_planner.nuplan.plugin.simulation_setup import simulation_from_config

    # the random model's predictions are arbitrary: the imminent-collision brake is switched off
    cfg = _compose(
        [
            f"+simulation={experiment}",
            "planner=betop",
            f"planner.betop.checkpoint={checkpoint}",
            "planner.betop.safety.imminent_distance=0.0",
            "planner.betop.num_threads=1",
            "worker=sequential",
            f"output_dir={tmp_path}",
        ]
    )
    planner = instantiate(cfg.planner.betop)
    assert isinstance(planner, NuPlanBeTopPlanner) and planner.name() == "betop" and planner.checkpoint == checkpoint
    simulation = simulation_from_config(cfg, cut_in)
    report = SimulationRunner(simulation, planner).run()
    assert report.succeeded, report.error_message
    steps = cut_in.get_number_of_iterations() - 1
    assert len(simulation.history.data) == steps
    planner_report = report.planner_report
    assert isinstance(planner_report, CoreStageReport)
    assert len(planner_report.compute_trajectory_runtimes) == steps
    assert planner_report.fallback_reasons == []
    stats = planner_report.compute_summary_statistics()
    assert stats["core_num_steps"] == steps and stats["core_num_fallbacks"] == 0
    for key in STAGE_KEYS:
        assert math.isfinite(stats[key]) and stats[key] > 0, key
    # the core's stages happen inside its step, which happens inside nuPlan's compute_trajectory
    stage_sum = sum(stats[k] for k in STAGE_KEYS)
    assert stage_sum <= stats["core_mean_compute_ms"] + 1e-6
    assert stats["core_mean_compute_ms"] <= 1e3 * stats["compute_trajectory_runtimes_mean"] + 1e-6
    # runtime reports are saved as one scalar per key (nuPlan's save_runner_reports)
    assert all(isinstance(v, float) for v in stats.values())


# ----------------------------------------------------------------------------------- Hydra
@pytest.mark.slow
def test_hydra_composes_and_instantiates_betop_pdm_and_pdm_closed(checkpoint, cut_in) -> None:
    """planner=betop_pdm / planner=pdm_closed resolve, instantiate (nested options included) and plan."""
    cfg = _compose(
        [
            "planner=betop_pdm",
            f"planner.betop_pdm.checkpoint={checkpoint}",
            "planner.betop_pdm.forecast.mode=joint",
            "planner.betop_pdm.proposal.lateral_offsets=[-0.5,0.0,0.5]",
        ]
    )
    betop_pdm = instantiate(cfg.planner.betop_pdm)
    assert isinstance(betop_pdm, NuPlanBeTopPDMPlanner) and betop_pdm.name() == "betop_pdm"
    assert betop_pdm.core_planner.name() == "betop_pdm"
    assert betop_pdm.core_planner.motion_model.config.forecast.mode == "joint"
    assert betop_pdm.core_planner.config.proposal.lateral_offsets == (-0.5, 0.0, 0.5)
    cfg = _compose(["planner=pdm_closed", "planner.pdm_closed.proposal.headway_time=1.0", "planner.pdm_closed.scorer.progress_weight=3.0"])
    pdm = instantiate(cfg.planner.pdm_closed)
    assert isinstance(pdm, NuPlanPDMClosedPlanner) and isinstance(pdm, CorePlannerAdapter)
    assert pdm.core_planner.config.proposal.headway_time == 1.0
    assert pdm.core_planner.config.scorer.progress_weight == 3.0
    stats = {}
    for planner in (betop_pdm, pdm):
        _initialize(planner, cut_in)
        for iteration in (0, 1):
            trajectory = planner.compute_trajectory(_planner_input(cut_in, iteration))
            assert (trajectory.end_time - trajectory.start_time).time_s >= 8.0 - 1e-6
        stats[planner.name()] = planner.generate_planner_report().compute_summary_statistics()
    for name, values in stats.items():
        assert values["core_num_steps"] == 2 and values["num_fallbacks"] == 0, name
        assert math.isfinite(values["core_scoring_mean_ms"]) and values["core_scoring_mean_ms"] > 0, name
    # BeTop-PDM reports BeTopNet's stages next to PDM-Closed's; PDM-Closed has no network
    assert stats["betop_pdm"]["core_inference_mean_ms"] > 0 and "core_inference_mean_ms" not in stats["pdm_closed"]


@pytest.mark.slow
def test_sim_config_presets_compose_with_the_devkit() -> None:
    """Every preset composes with planner=betop, with no search-path override (the plugin finds it),
    and picks its challenge, data and split."""
    expected_tokens = {"test14_hard": 272, "test14_random": 249, "test14_inter": 1364}
    challenges = {
        "cls_nr": ("closed_loop_nonreactive_agents", "TracksObservation"),
        "cls_r": ("closed_loop_reactive_agents", "IDMAgents"),
        "ols": ("open_loop_boxes", "TracksObservation"),
    }
    presets = sorted(p.stem for p in PRESETS.glob("*.yaml"))
    assert presets == sorted(f"{c}_{s}" for c in challenges for s in expected_tokens)
    for preset in presets:
        challenge = next(c for c in challenges if preset.startswith(c + "_"))
        split = preset[len(challenge) + 1 :]
        cfg = _compose([f"+betop_benchmark={preset}", "planner=betop"])
        assert cfg.job_name == challenges[challenge][0], preset
        assert cfg.observation._target_.endswith(challenges[challenge][1]), preset
        assert cfg.planner.betop._target_.endswith("BeTopPlanner")
        assert cfg.scenario_builder._target_.endswith("NuPlanScenarioBuilder")
        assert len(cfg.scenario_filter.scenario_tokens) == expected_tokens[split], preset


def test_sim_configs_readme_lists_a_command_per_benchmark() -> None:
    """The README gives one run_simulation.py command per preset and planner (betop, betop_pdm)."""
    text = (SIM_CONFIGS / "README.md").read_text()
    assert "hydra.searchpath" not in text
    for preset in (p.stem for p in PRESETS.glob("*.yaml")):
        for planner in ("betop", "betop_pdm"):
            lines = [ln for ln in text.splitlines() if f"+betop_benchmark={preset} " in ln and f"planner={planner} " in ln]
            assert len(lines) == 1, (preset, planner)
            assert "run_simulation.py" in lines[0]


# ---------------------------------------------------------------------------------- checkpoints
def test_checkpoint_errors_name_the_path(checkpoint, tmp_path, monkeypatch) -> None:
    """Missing / nonexistent checkpoints and unknown options fail at construction, naming the culprit."""
    missing = tmp_path / "nowhere" / "model.pt"
    for cls in (NuPlanBeTopPlanner, NuPlanBeTopPDMPlanner):
        with pytest.raises(CheckpointPathError, match=str(missing)):
            cls(checkpoint=str(missing))
    with pytest.raises(CheckpointPathError, match="none was given"):
        resolve_nuplan_checkpoint(None, None, "betop")
    # the default is the core config's ("shipped": the package's model, which may not be built yet)
    if BeTopPlannerConfig().checkpoint == SHIPPED and not SHIPPED_CHECKPOINT.is_file():
        with pytest.raises(CheckpointPathError, match=str(SHIPPED_CHECKPOINT)):
            NuPlanBeTopPlanner()
    assert resolve_nuplan_checkpoint(None, str(checkpoint), "betop") == checkpoint.resolve()
    with pytest.raises(PlannerConfigError, match="lamda_m"):
        NuPlanBeTopPlanner(checkpoint=str(checkpoint), lamda_m=0.5)
    with pytest.raises(PlannerConfigError, match="headway"):
        NuPlanPDMClosedPlanner(proposal={"headway": 1.0})
    # a relative path resolves against the working directory
    monkeypatch.chdir(checkpoint.parent)
    assert NuPlanBeTopPlanner(checkpoint=checkpoint.name).checkpoint == checkpoint.resolve()


# ---------------------------------------------------------------------------------- stage times
def test_stage_segments_merge_by_step_weight() -> None:
    """Means are step-weighted (NaN segments skipped), counters summed, p95 the largest."""
    segments = [
        {"num_steps": 3.0, "features_mean_ms": 2.0, "features_p95_ms": 4.0, "num_fallbacks": 1.0},
        {"num_steps": 1.0, "features_mean_ms": 6.0, "features_p95_ms": 7.0, "num_fallbacks": 0.0},
        {"num_steps": 2.0, "features_mean_ms": float("nan"), "features_p95_ms": float("nan")},
    ]
    out = summarize_stage_segments(segments)
    assert out["core_features_mean_ms"] == pytest.approx(3.0)
    assert out["core_features_p95_ms"] == 7.0
    assert out["core_num_steps"] == 6.0 and out["core_num_fallbacks"] == 1.0
    assert math.isnan(summarize_stage_segments([{"num_steps": 1.0, "scoring_mean_ms": float("nan")}])["core_scoring_mean_ms"])
    assert summarize_stage_segments([]) == {}


def test_stage_times_survive_core_reinitialisation(cut_in) -> None:
    """A small map region makes the adapter re-initialise the core as ego drives; no step is lost."""
    planner = NuPlanPDMClosedPlanner(map_radius=90.0)  # covers only 10 m around its centre (80 m margin)
    _initialize(planner, cut_in)
    iterations = (0, 40, 80, 120, 121)
    for iteration in iterations:
        planner.compute_trajectory(_planner_input(cut_in, iteration))
    assert planner.map_cache.num_builds >= 3
    report = planner.generate_planner_report()
    assert len(report.core_stage_segments) >= 3
    assert sum(s["num_steps"] for s in report.core_stage_segments) == len(iterations)
    stats = report.compute_summary_statistics()
    assert stats["core_num_steps"] == len(iterations)
    means = np.array([s["scoring_mean_ms"] for s in report.core_stage_segments])
    weights = np.array([s["num_steps"] for s in report.core_stage_segments])
    assert stats["core_scoring_mean_ms"] == pytest.approx(float((means * weights).sum() / weights.sum()))
    assert planner.generate_planner_report().core_stage_segments == []  # cleared with the stats
    # a second scenario counts only its own steps, even without a report in between
    for _ in range(2):
        _initialize(planner, cut_in)
        for iteration in (0, 1):
            planner.compute_trajectory(_planner_input(cut_in, iteration))
    assert planner.generate_planner_report().compute_summary_statistics()["core_num_steps"] == 2


# ------------------------------------------------------------------------------- model per process
def test_model_loads_once_per_process_and_stays_out_of_pickles(checkpoint, cut_in, tmp_path, monkeypatch) -> None:
    """nuPlan builds one planner per scenario in its main process and pickles them to its workers:
    construction loads nothing, a pickle carries no weights, and every planner of one process
    shares one load per checkpoint content (an edited file is a new key)."""
    import pickle
    import shutil

    from betop_planner.nuplan.plugin import betop_planners

    monkeypatch.setattr(betop_planners, "_MODELS", {})
    monkeypatch.setattr(betop_planners, "MODEL_LOADS", [])
    planners = [
        NuPlanBeTopPlanner(checkpoint=str(checkpoint)),
        NuPlanBeTopPDMPlanner(checkpoint=str(checkpoint)),
        NuPlanBeTopPlanner(checkpoint=str(checkpoint)),
    ]
    assert betop_planners.MODEL_LOADS == []
    shipped = [pickle.loads(pickle.dumps(p)) for p in planners]  # what a worker receives
    assert all(len(pickle.dumps(p)) < checkpoint.stat().st_size for p in planners)
    for p in shipped:
        _initialize(p, cut_in)
        p.compute_trajectory(_planner_input(cut_in, 0))
    assert len(betop_planners.MODEL_LOADS) == 1
    assert shipped[0].core_planner.inference.model is shipped[2].core_planner.inference.model
    # an initialised planner pickles without its model too, and rebuilds from the cache
    again = pickle.loads(pickle.dumps(shipped[0]))
    _initialize(again, cut_in)
    assert len(betop_planners.MODEL_LOADS) == 1
    other = tmp_path / "retrained.pt"
    torch.manual_seed(1)
    save_checkpoint(other, BeTopNet(TINY).eval(), dataclasses.asdict(TINY), {"note": "other weights"})
    _initialize(NuPlanBeTopPlanner(checkpoint=str(other)), cut_in)
    copy = tmp_path / "copy.pt"
    shutil.copy(checkpoint, copy)
    _initialize(NuPlanBeTopPlanner(checkpoint=str(copy)), cut_in)  # same bytes, same key
    assert len(betop_planners.MODEL_LOADS) == 2


def test_hydra_composes_the_network_preset_and_counts_its_plan_sources(checkpoint, cut_in) -> None:
    """planner=betop_network builds the core preset under its own name; the runner report sums
    where the executed steps' plans came from (the core's flat counters)."""
    from betop_planner.nuplan.plugin.betop_planners import NuPlanBeTopNetworkPlanner
    from betop_planner.planners.betop.config import preset_config

    cfg = _compose(["planner=betop_network", f"planner.betop_network.checkpoint={checkpoint}", "planner.betop_network.safety.imminent_distance=0.0"])
    planner = instantiate(cfg.planner.betop_network)
    assert isinstance(planner, NuPlanBeTopNetworkPlanner) and planner.name() == "betop_network"
    _initialize(planner, cut_in)
    core = planner.core_planner
    assert core.name() == "betop_network"
    assert core.config == preset_config("betop_network", checkpoint=str(checkpoint), safety={"imminent_distance": 0.0})
    for iteration in (0, 1):
        planner.compute_trajectory(_planner_input(cut_in, iteration))
    stats = planner.generate_planner_report().compute_summary_statistics()
    network = stats["core_num_network_top1_steps"] + stats["core_num_network_other_steps"]
    assert network + stats["core_num_safety_brake_steps"] + stats["core_num_fallback_steps"] == 2
    assert stats["core_num_centreline_steps"] == 0 and stats["core_num_braked_steps"] == 0
