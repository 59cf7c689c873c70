"""Synthetic interactive scenarios: procedural maps, one rule-based interaction-aware driver for
every actor (ego expert included), the scenario types and named suites.

Public entry points::

    from betop_planner.scenarios import generate, SCENARIO_TYPES, suite, parse_scenarios
    log = generate("unprotected_left_turn", seed=3)       # -> betop_planner.scene.ScenarioLog
    log.metadata["outcome"]                                # e.g. "ego_yielded"
    refs = parse_scenarios("cut_in:0-9,stop_and_go:3")     # [(type, seed), ...]
"""

from __future__ import annotations

from betop_planner.scenarios.catalog import SCENARIO_TYPES
from betop_planner.scenarios.generator import ScenarioGenerationError, generate, generate_with_result
from betop_planner.scenarios.suites import SUITES, SuiteError, parse_scenarios, suite

__all__ = [
    "SCENARIO_TYPES",
    "SUITES",
    "ScenarioGenerationError",
    "SuiteError",
    "generate",
    "generate_with_result",
    "parse_scenarios",
    "suite",
]
