"""A devkit ``Simulation`` of one scenario from a composed nuPlan simulation config.

What ``run_simulation.py`` builds per scenario (time controller, observations, ego controller,
planner, metric engine), without its callbacks or workers: the nuPlan tests, the cross-check and
the overhead benchmark drive the devkit's simulator this way.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Sequence

from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario
from nuplan.planning.script.builders.observation_builder import build_observations
from nuplan.planning.simulation.history.simulation_history import SimulationHistory
from nuplan.planning.simulation.simulation import Simulation
from nuplan.planning.simulation.simulation_setup import SimulationSetup
from omegaconf import DictConfig

NUPLAN_SIMULATION_CONFIG_MODULE = "nuplan.planning.script.config.simulation"


def compose_simulation_config(overrides: Sequence[str]) -> DictConfig:
    """Compose nuPlan's ``default_simulation`` config the way ``run_simulation.py`` does.

    Our groups (``planner=betop`` ...) resolve only through the installed search-path plugin.

    :param overrides: Hydra overrides, e.g. ``["+simulation=closed_loop_nonreactive_agents", "planner=betop"]``.
    :return: the composed config.
    """
    GlobalHydra.instance().clear()
    initialize_config_module(NUPLAN_SIMULATION_CONFIG_MODULE, version_base=None)
    try:
        return compose("default_simulation", overrides=list(overrides))
    finally:
        GlobalHydra.instance().clear()


def simulation_from_config(cfg: DictConfig, scenario: AbstractScenario) -> Simulation:
    """:param cfg: a composed nuPlan simulation config (``+simulation=<challenge>`` ...).
    :param scenario: the scenario to simulate.
    :return: the devkit simulation, no callback, the config's history buffer duration."""
    setup = SimulationSetup(
        time_controller=instantiate(cfg.simulation_time_controller, scenario=scenario),
        observations=build_observations(cfg.observation, scenario=scenario),
        ego_controller=instantiate(cfg.ego_controller, scenario=scenario),
        scenario=scenario,
    )
    return Simulation(setup, callback=None, simulation_history_buffer_duration=cfg.simulation_history_buffer_duration)


@dataclass
class NuPlanRun:
    """One scenario simulated and scored by the devkit.

    :param history: the devkit's simulation history.
    :param report: the runner report (planner report with step times inside).
    :param planner: the planner instance that ran.
    :param metrics: metric name -> the devkit's metric statistics.
    """

    history: SimulationHistory
    report: Any
    planner: Any
    metrics: Dict[str, List[Any]]

    def scores(self) -> Dict[str, float]:
        """:return: metric name -> the devkit's per-scenario metric score (metrics without one left out)."""
        return {k: float(v[0].metric_score) for k, v in self.metrics.items() if v and v[0].metric_score is not None}


def run_in_nuplan(scenario: AbstractScenario, challenge: str, planner: str, output_dir: Path, overrides: Sequence[str] = ()) -> NuPlanRun:
    """Simulate one scenario in the devkit's ``Simulation`` with a planner config of ours and score
    it with the challenge's metric engine.

    :param scenario: the scenario.
    :param challenge: nuPlan experiment, e.g. ``closed_loop_reactive_agents``.
    :param planner: planner config name (``betop_core_idm``, ``pdm_closed``, ``betop``, ``betop_pdm`` ...).
    :param output_dir: the run's output folder (the metric engine's config needs one; nothing is written).
    :param overrides: further Hydra overrides.
    :return: the run.
    """
    from nuplan.planning.script.builders.metric_builder import build_metrics_engines
    from nuplan.planning.simulation.runner.simulations_runner import SimulationRunner

    cfg = compose_simulation_config([f"+simulation={challenge}", f"planner={planner}", "worker=sequential", f"output_dir={output_dir}", *overrides])
    instance = instantiate(cfg.planner[planner])
    simulation = simulation_from_config(cfg, scenario)
    report = SimulationRunner(simulation, instance).run()
    engine = build_metrics_engines(cfg, [scenario])[scenario.scenario_type]
    metrics = engine.compute_metric_results(history=simulation.history, scenario=scenario)
    return NuPlanRun(simulation.history, report, instance, metrics)


__all__ = ["NuPlanRun", "compose_simulation_config", "run_in_nuplan", "simulation_from_config"]
