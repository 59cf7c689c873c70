"""Where an executed step's plan came from: the names the BeTop planner reports per step.

Torch-free, so that the nuPlan adapter's report and the results tables can name the sources
without loading the model. The BeTop planner records one source per planner call (each call's
plan is executed for one 0.1 s step); ``plan_sources`` in a run's summary is their share.
"""

from __future__ import annotations

from typing import Dict, Mapping, Tuple

#: the network's most confident plan
SOURCE_NETWORK_TOP1 = "network_top1"
#: another of the network's plans, ranked first by the scorer
SOURCE_NETWORK_OTHER = "network_other"
#: a network plan's speed profile laid on the route's centreline
SOURCE_CENTRELINE = "centreline"
#: a network plan's path braked to a stop
SOURCE_BRAKED = "braked"
#: the planner's own safety net (non-finite output, every trunk about to collide)
SOURCE_SAFETY_BRAKE = "safety_brake"
#: the shared guard's brake (the step raised, returned an undrivable plan, or planned blind)
SOURCE_FALLBACK = "fallback"
PLAN_SOURCES: Tuple[str, ...] = (
    SOURCE_NETWORK_TOP1,
    SOURCE_NETWORK_OTHER,
    SOURCE_CENTRELINE,
    SOURCE_BRAKED,
    SOURCE_SAFETY_BRAKE,
    SOURCE_FALLBACK,
)
NETWORK_SOURCES: Tuple[str, ...] = (SOURCE_NETWORK_TOP1, SOURCE_NETWORK_OTHER)


def step_count_key(source: str) -> str:
    """:param source: a plan source. :return: the flat report counter of its executed steps."""
    return f"num_{source}_steps"


def source_counts(steps: Tuple[str, ...]) -> Dict[str, int]:
    """:param steps: the source of every executed step. :return: source -> steps, every source named."""
    return {source: sum(1 for s in steps if s == source) for source in PLAN_SOURCES}


def network_share(counts: Mapping[str, int]) -> float:
    """:param counts: source -> executed steps. :return: the share driven by the network's own plans (NaN for none)."""
    total = sum(int(v) for v in counts.values())
    return sum(int(counts.get(s, 0)) for s in NETWORK_SOURCES) / total if total else float("nan")
