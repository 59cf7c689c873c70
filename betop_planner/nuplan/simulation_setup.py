"""A devkit ``Simulation`` of one scenario from a composed nuPlan simulation config.

What ``run_simulation.py`` builds per scenario (time controller, observations, ego controller),
without its callbacks or workers: the nuPlan tests and the overhead benchmark drive the devkit's
simulator this way.
"""

from __future__ import annotations

from hydra.utils import instantiate
from omegaconf import DictConfig

from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario
from nuplan.planning.script.builders.observation_builder import build_observations
from nuplan.planning.simulation.simulation import Simulation
from nuplan.planning.simulation.simulation_setup import SimulationSetup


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


__all__ = ["simulation_from_config"]
