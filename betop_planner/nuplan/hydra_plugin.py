"""Hydra ``SearchPathPlugin`` that puts ``betop_planner.config.nuplan`` (``config/nuplan`` with the
``sim_configs/`` presets) on the search path of
nuPlan's scripts (``run_simulation.py`` etc.), so ``planner=betop_core_idm`` or
``scenario_builder=betop_synthetic`` resolve with no ``hydra.searchpath`` override.

Hydra finds it through ``hydra_plugins/betop_planner_searchpath`` (the package must be installed).
It adds the path only to applications whose search path already holds nuPlan's configs, so the
core's own Hydra apps keep their groups to themselves.
"""

from __future__ import annotations

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

BETOP_NUPLAN_CONFIG_PATH = "pkg://betop_planner.config.nuplan"
# nuPlan's scripts name their primary config by file path and add the rest as pkg:// paths
NUPLAN_CONFIG_MARKERS = ("nuplan.planning.script", "nuplan/planning/script")


def is_nuplan_search_path(search_path: ConfigSearchPath) -> bool:
    """:param search_path: an application's search path. :return: True when it holds nuPlan's configs."""
    return any(marker in (element.path or "") for element in search_path.get_path() for marker in NUPLAN_CONFIG_MARKERS)


class BetopPlannerSearchPathPlugin(SearchPathPlugin):
    """Appends :data:`BETOP_NUPLAN_CONFIG_PATH` to nuPlan applications' config search path."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        """:param search_path: the application's search path, edited in place."""
        if is_nuplan_search_path(search_path):
            search_path.append(provider="betop-planner", path=BETOP_NUPLAN_CONFIG_PATH)
