"""Training samples of the expert's recovery from the states a learned planner reaches (DAgger-style).

:class:`RecoverySampleBuilder` wraps a cache's sample builder: for each scenario it drives the
planner once in closed loop (the interactive one by default, so that the actors react to it),
and the sample at an iteration is built from
:func:`~betop_planner.sim.interactive_agents.recovery_log`: the run's past, and from that
iteration on the world's own driver with ego handed back, so that ego's target is the expert's
recovery from where the planner had put it. The cache stores these samples like any other.

Use it with ``data.build.recovery`` (``app/wiring.py``): ``planner`` (a registry name),
``checkpoint`` and ``challenge``; the config enters the cache's hash through the builder id.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import numpy as np

from betop_planner.scene import ScenarioLog

SampleBuilder = Callable[[ScenarioLog, int], Mapping[str, np.ndarray]]


@dataclass(frozen=True)
class RecoveryConfig:
    """Which planner's closed loop the recoveries start from.

    :param planner: a planner registry name (``betop_network``: the network's own plans).
    :param checkpoint: its checkpoint (``shipped`` or a path), for the BeTop planners (ignored by the others).
    :param challenge: the closed loop it drives (``cls_i``: the actors react to it; ``cls_nr``).
    :param num_threads: torch threads of its model in each cache worker (BeTop planners).
    """

    planner: str = "betop_network"
    checkpoint: str = "shipped"
    challenge: str = "cls_i"
    num_threads: int = 1

    @staticmethod
    def from_node(node: Mapping[str, Any]) -> "RecoveryConfig":
        """:param node: the ``data.build.recovery`` mapping. :return: the config (unknown keys named)."""
        known = {"planner", "checkpoint", "challenge", "num_threads"}
        unknown = sorted(set(node) - known)
        if unknown:
            raise ValueError(f"data.build.recovery has no option(s) {unknown}; known: {sorted(known)}")
        return RecoveryConfig(**{k: type(getattr(RecoveryConfig, k))(v) for k, v in node.items()})

    @property
    def builder_suffix(self) -> str:
        """:return: what names these samples in a cache's builder id (so its hash changes with them)."""
        return f"+recovery({self.planner},{self.checkpoint},{self.challenge})"


class RecoverySampleBuilder:
    """``(log, iteration) -> sample`` of the expert's recovery from the planner's state at that iteration.

    The planner is built once per process and each scenario is driven once (its ego states are
    kept for the scenario's iterations); neither is pickled to worker processes.

    :param base: the sample builder of the cache (features and targets of a log at an iteration).
    :param config: the planner and its closed loop.
    """

    def __init__(self, base: SampleBuilder, config: RecoveryConfig) -> None:
        self.base, self.config = base, config
        self._planner: Optional[Any] = None
        self._run: Optional[Tuple[str, np.ndarray]] = None

    def __getstate__(self) -> Dict[str, Any]:
        return {"base": self.base, "config": self.config}

    def __setstate__(self, state: Dict[str, Any]) -> None:
        self.__init__(state["base"], state["config"])  # type: ignore[misc]

    def _ego_of(self, log: ScenarioLog) -> np.ndarray:
        """:return: [I, EgoIndex.SIZE] the planner's ego over the scenario (driven on first use)."""
        if self._run is None or self._run[0] != log.scenario_id:
            from betop_planner.planners.registry import build_planner
            from betop_planner.sim.engine import simulate

            if self._planner is None:
                # the learned planners take a checkpoint and torch threads; the rule-based ones neither
                learned = self.config.planner.startswith("betop")
                options = {"num_threads": self.config.num_threads, "checkpoint": self.config.checkpoint} if learned else {}
                self._planner = build_planner(self.config.planner, **options)
            history = simulate(log, self._planner, self.config.challenge)
            self._run = (log.scenario_id, np.asarray(history.ego))
        return self._run[1]

    def __call__(self, log: ScenarioLog, iteration: int) -> Mapping[str, np.ndarray]:
        """:param log: a synthetic scenario. :param iteration: the sampled iteration. :return: the sample."""
        from betop_planner.sim.interactive_agents import recovery_log

        return self.base(recovery_log(log, self._ego_of(log), int(iteration)), int(iteration))


__all__ = ["RecoveryConfig", "RecoverySampleBuilder"]
