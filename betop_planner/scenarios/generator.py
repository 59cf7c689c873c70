"""``generate(scenario_type, seed) -> ScenarioLog``: build a scenario type from a seed, simulate
every actor jointly over the whole log (history, iterations and future) and package the result
in the scene contract.
"""

from __future__ import annotations

import zlib
from typing import Dict, Tuple

import numpy as np

from betop_planner.common.kinematics import ego_states_from_poses
from betop_planner.common.state import AgentIndex, AgentType
from betop_planner.common.vehicle import center_to_rear_axle
from betop_planner.scenarios.actors import SimulationResult
from betop_planner.scenarios.catalog import EGO_ID, NUM_STEPS, SCENARIO_BUILDERS, SCENARIO_TYPES, ScenarioSetup
from betop_planner.scenarios.driver import simulate_actors
from betop_planner.scene import AgentTracks, ScenarioLog, TrafficLights


class ScenarioGenerationError(ValueError):
    """Unknown scenario type, bad seed, or a generated scenario that breaks its own invariants."""


def scenario_rng(scenario_type: str, seed: int) -> np.random.Generator:
    """The generator a scenario draws from: one independent stream per (type, seed).

    :param scenario_type: type name.
    :param seed: non-negative seed.
    :return: numpy Generator.
    """
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(scenario_type.encode())]))


def _check_inputs(scenario_type: str, seed: int) -> None:
    if scenario_type not in SCENARIO_BUILDERS:
        raise ScenarioGenerationError(f"unknown scenario_type '{scenario_type}'; valid choices: {list(SCENARIO_TYPES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ScenarioGenerationError(f"seed must be a non-negative integer, got {seed!r}")
    if seed < 0:
        raise ScenarioGenerationError(f"seed must be a non-negative integer, got {seed}")


def build_setup(scenario_type: str, seed: int, remove_key_agents: bool = False) -> ScenarioSetup:
    """The seeded set-up of a scenario before simulation.

    :param scenario_type: one of :data:`SCENARIO_TYPES`.
    :param seed: non-negative seed.
    :param remove_key_agents: drop the key interacting agents (everything else identical), to
        measure how ego's behaviour depends on them.
    :return: the set-up.
    """
    _check_inputs(scenario_type, seed)
    setup = SCENARIO_BUILDERS[scenario_type](scenario_rng(scenario_type, int(seed)))
    if remove_key_agents:
        keep = tuple(a for a in setup.actors if a.id not in setup.key_agent_ids)
        setup = ScenarioSetup(
            setup.map,
            keep,
            setup.route_roadblock_ids,
            setup.light_status,
            (),
            setup.parameters,
            setup.outcome,
            setup.passing_roadblock_ids,
        )
    return setup


def _to_log(scenario_type: str, seed: int, setup: ScenarioSetup, result: SimulationResult, remove_key_agents: bool) -> ScenarioLog:
    e = result.index(EGO_ID)
    if not result.valid[e].all():
        raise ScenarioGenerationError(f"{scenario_type}/{seed}: ego left its path before the end of the log")
    rear = center_to_rear_axle(result.poses[e])  # [T, 3]
    ego = ego_states_from_poses(rear)
    # agents whose entry was delayed past the end of the log never appear: leave them out
    others = [k for k in range(len(result.ids)) if k != e and result.valid[k].any()]
    specs = [setup.actors[k] for k in others]
    states = np.zeros((len(others), NUM_STEPS, int(AgentIndex.SIZE)))
    states[..., AgentIndex.X] = result.poses[others, :, 0]
    states[..., AgentIndex.Y] = result.poses[others, :, 1]
    states[..., AgentIndex.HEADING] = result.poses[others, :, 2]
    states[..., AgentIndex.VX] = result.velocities[others, :, 0]
    states[..., AgentIndex.VY] = result.velocities[others, :, 1]
    valid = result.valid[others]
    states[~valid] = 0.0
    types = [int(AgentType.STATIC) if (s.is_static and s.agent_type == AgentType.STATIC) else int(s.agent_type) for s in specs]
    agents = AgentTracks(
        ids=np.array([s.id for s in specs], dtype=object),
        types=np.array(types, dtype=np.int64),
        sizes=np.array([[s.length, s.width] for s in specs]).reshape(len(specs), 2),
        states=states,
        valid=valid,
    )
    lane_ids = tuple(sorted(setup.light_status))
    status = np.stack([setup.light_status[i][:NUM_STEPS] for i in lane_ids], -1) if lane_ids else np.zeros((NUM_STEPS, 0))
    metadata: Dict[str, object] = {
        "seed": int(seed),
        "scenario_type": scenario_type,
        "parameters": dict(setup.parameters),
        "key_agent_ids": [k for k in setup.key_agent_ids if k in agents.ids],
        "outcome": setup.outcome(result, setup) if setup.key_agent_ids else "key_agents_removed",
        "passing_roadblock_ids": list(setup.passing_roadblock_ids),
        "remove_key_agents": bool(remove_key_agents),
        "ego_personality": setup.actors[e].personality.assertiveness,
    }
    suffix = "_no_key" if remove_key_agents else ""
    return ScenarioLog(
        scenario_id=f"{scenario_type}/{int(seed):04d}{suffix}",
        scenario_type=scenario_type,
        map=setup.map,
        route_roadblock_ids=setup.route_roadblock_ids,
        mission_goal=rear[-1],
        ego=ego,
        agents=agents,
        traffic_lights=TrafficLights(lane_ids, status),
        metadata=metadata,
    )


def generate_with_result(scenario_type: str, seed: int, remove_key_agents: bool = False) -> Tuple[ScenarioLog, SimulationResult]:
    """:func:`generate` that also returns the raw simulation (stations, yield records).

    :param scenario_type: one of :data:`SCENARIO_TYPES`.
    :param seed: non-negative seed.
    :param remove_key_agents: drop the key agents before simulating.
    :return: (log, simulation result).
    """
    setup = build_setup(scenario_type, seed, remove_key_agents)
    result = simulate_actors(setup.actors, NUM_STEPS, setup.light_status)
    return _to_log(scenario_type, seed, setup, result, remove_key_agents), result


def generate(scenario_type: str, seed: int, remove_key_agents: bool = False) -> ScenarioLog:
    """Generate one synthetic interactive scenario, deterministically from (type, seed).

    :param scenario_type: one of :data:`SCENARIO_TYPES`.
    :param seed: non-negative seed.
    :param remove_key_agents: drop the key interacting agents (for counterfactual comparisons).
    :return: the log: 20 history + 150 iteration + 80 future steps.
    """
    return generate_with_result(scenario_type, seed, remove_key_agents)[0]
