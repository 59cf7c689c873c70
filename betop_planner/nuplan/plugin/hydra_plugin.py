"""Hydra ``SearchPathPlugin`` that puts ``betop_planner.config.nuplan`` (``config/nuplan`` with the
``sim_configs/`` presets) on the search path of
nuPlan's scripts (``run_simulation.py`` etc.), so ``planner=betop_core_idm`` or
``scenario_builder=betop_synthetic`` resolve with no ``hydra.searchpath`` override.

Hydra finds it through ``hydra_plugins/betop_planner_searchpath`` (the package must be installed).
It adds the path only to applications whose search path already holds nuPlan's configs, so the
core's own Hydra apps keep their groups to themselves.

It runs before the devkit composes anything, so it is also where a ``run_simulation.py`` that needs
nuPlan's data and lacks it stops: one line on stderr naming the missing variables and our docs,
exit status 2 (:func:`~betop_planner.common.nuplan_env.nuplan_data_problem`), instead of an
omegaconf traceback after an output folder was made under the home directory. Runs of our
synthetic scenario builder need no data and are never stopped. It also registers the planners'
option nodes (``planners/option_nodes.py``) that our planner YAMLs select.
"""

from __future__ import annotations

import os
import sys

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

from betop_planner.common.nuplan_env import nuplan_data_problem

#: exit status of a command that cannot run as given (the ``betop`` commands' convention)
EXIT_USAGE = 2

BETOP_NUPLAN_CONFIG_PATH = "pkg://betop_planner.config.nuplan"
# nuPlan's scripts name their primary config by file path and add the rest as pkg:// paths
NUPLAN_CONFIG_MARKERS = ("nuplan.planning.script", "nuplan/planning/script")


def is_nuplan_search_path(search_path: ConfigSearchPath) -> bool:
    """:param search_path: an application's search path. :return: True when it holds nuPlan's configs."""
    return any(marker in (element.path or "") for element in search_path.get_path() for marker in NUPLAN_CONFIG_MARKERS)


class BetopPlannerSearchPathPlugin(SearchPathPlugin):
    """Appends :data:`BETOP_NUPLAN_CONFIG_PATH` to nuPlan applications' config search path."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        """:param search_path: the application's search path, edited in place.
        :raises SystemExit: (status 2) when the command needs nuPlan's data and its variables are missing."""
        if is_nuplan_search_path(search_path):
            problem = nuplan_data_problem(sys.argv, os.environ)
            if problem is not None:
                print(problem, file=sys.stderr)
                raise SystemExit(EXIT_USAGE)
            search_path.append(provider="betop-planner", path=BETOP_NUPLAN_CONFIG_PATH)
            # the planner YAMLs select their options from the ConfigStore (generated from the core dataclasses)
            from betop_planner.planners.option_nodes import register_planner_options

            register_planner_options()
