"""Does a nuPlan command need nuPlan's data, and is it there? The check our Hydra search-path plugin
runs before the devkit composes its config (``betop_planner/nuplan/plugin/hydra_plugin.py``).

Without it, ``run_simulation.py +betop_benchmark=... planner=betop`` on a machine without nuPlan's
data ends, after Hydra has made an output folder under ``~/nuplan/exp``, in an 87-line omegaconf
traceback (``oc.env`` cannot resolve ``NUPLAN_MAPS_ROOT``). The facts, from the devkit:

- ``run_simulation.py`` sets ``NUPLAN_DATA_ROOT`` (``~/nuplan/dataset``) and ``NUPLAN_EXP_ROOT``
  (``~/nuplan/exp``) when they are unset, at import, before Hydra starts
  (``nuplan/planning/script/utils.py:set_default_path``); ``NUPLAN_MAPS_ROOT`` has no default;
- its nuPlan scenario builders (``nuplan``, ``nuplan_mini``, ``nuplan_challenge``; ``nuplan_mini`` is
  the default of ``default_common.yaml``, the benchmark presets pick ``nuplan_challenge``) read
  ``data_root: ${oc.env:NUPLAN_DATA_ROOT}/...`` and ``map_root: ${oc.env:NUPLAN_MAPS_ROOT}``;
- ``default_experiment.yaml`` puts the results under ``${oc.env:NUPLAN_EXP_ROOT}/exp`` unless
  ``output_dir`` is given, so that variable is never missing (the devkit defaults it).

So a run needs the data unless its scenario builder is one of ours (:data:`DATA_FREE_BUILDERS`,
``config/nuplan/scenario_builder/``): synthetic scenarios generated in process. The decision reads
the command line as Hydra will (the last ``scenario_builder=`` override wins; a sweep needs the
data when any of its builders does), because the plugin runs before any config exists.
"""

from __future__ import annotations

import os
from pathlib import PurePath
from typing import Callable, List, Mapping, Optional, Sequence, Tuple

DATA_ROOT_VAR = "NUPLAN_DATA_ROOT"
MAPS_ROOT_VAR = "NUPLAN_MAPS_ROOT"
EXP_ROOT_VAR = "NUPLAN_EXP_ROOT"
#: what ``run_simulation.py`` sets when the variable is unset (``set_default_path``)
DEVKIT_DEFAULTS = {DATA_ROOT_VAR: "~/nuplan/dataset", EXP_ROOT_VAR: "~/nuplan/exp"}
#: our scenario builders (config/nuplan/scenario_builder/): no nuPlan data read
DATA_FREE_BUILDERS = ("betop_synthetic",)
#: the devkit scripts checked: the ones that simulate nuPlan scenarios (training is `betop train`'s)
DATA_SCRIPTS = ("run_simulation.py",)
#: Hydra flags after which nothing is run (help, config printing, info)
NO_RUN_FLAGS = ("-h", "--help", "--hydra-help", "-c", "--cfg", "-i", "--info", "-sc", "--shell-completion")
#: the builder fields that the variables fill; a command line that sets one needs no variable for it
VARIABLE_FIELDS = ((DATA_ROOT_VAR, "scenario_builder.data_root"), (MAPS_ROOT_VAR, "scenario_builder.map_root"))
DOCS = "docs/nuplan.md of betop-planner"


def _overrides(argv: Sequence[str]) -> List[Tuple[str, str]]:
    """:param argv: the command line after the script. :return: (key, value) of each override, in order."""
    out = []
    for token in argv:
        if token.startswith("-") or "=" not in token:
            continue  # a flag, or a flag's value
        key, _, value = token.partition("=")
        out.append((key.lstrip("+~"), value.strip().strip("'\"")))
    return out


def scenario_builders(argv: Sequence[str], default: str = "nuplan_mini") -> Tuple[str, ...]:
    """The scenario builder(s) a command composes, as far as its command line says.

    :param argv: the command line after the script.
    :param default: the devkit's default (``default_common.yaml``); a preset's choice reads the same,
        since every nuPlan builder needs the data.
    :return: the builder names (several for a sweep ``scenario_builder=a,b``).
    """
    chosen = [value for key, value in _overrides(argv) if key == "scenario_builder"]
    if not chosen:
        return (default,)
    return tuple(name.strip() for name in chosen[-1].split(",") if name.strip())


def needs_nuplan_data(argv: Sequence[str]) -> bool:
    """:param argv: the command line after the script. :return: whether the run reads nuPlan's data."""
    if any(token.split("=", 1)[0] in NO_RUN_FLAGS for token in argv):
        return False
    return any(name not in DATA_FREE_BUILDERS for name in scenario_builders(argv))


def missing_variables(argv: Sequence[str], environ: Mapping[str, str], is_dir: Callable[[str], bool] = os.path.isdir) -> List[str]:
    """What a data-reading run lacks: each variable that is unset, or names no folder.

    :param argv: the command line after the script.
    :param environ: the environment (the devkit's defaults already set, as at the plugin's call).
    :param is_dir: folder test (a parameter for tests).
    :return: one phrase per problem, e.g. ``NUPLAN_MAPS_ROOT is not set``.
    """
    given = {key for key, _ in _overrides(argv)}
    problems = []
    for variable, field in VARIABLE_FIELDS:
        if field in given:
            continue
        value = environ.get(variable, "")
        if not value:
            problems.append(f"{variable} is not set")
        elif not is_dir(os.path.expanduser(value)):
            default = os.path.expanduser(DEVKIT_DEFAULTS.get(variable, ""))
            note = " (the devkit's default)" if default and os.path.expanduser(value) == default else ""
            problems.append(f"{variable}={value}{note} is not a folder")
    return problems


def nuplan_data_problem(argv: Sequence[str], environ: Mapping[str, str], is_dir: Callable[[str], bool] = os.path.isdir) -> Optional[str]:
    """The one line to print before exiting, or None when the command may go on.

    :param argv: the whole command line (``sys.argv``: the script first).
    :param environ: the environment.
    :param is_dir: folder test (a parameter for tests).
    :return: what is missing and where our docs are, or None (not a simulation script, a run of our
        synthetic builder, a help / config print, or the data is there).
    """
    if not argv or PurePath(argv[0]).name not in DATA_SCRIPTS or not needs_nuplan_data(argv[1:]):
        return None
    problems = missing_variables(argv[1:], environ, is_dir)
    if not problems:
        return None
    return (
        f"betop-planner: this run reads nuPlan's data, but {'; '.join(problems)}: set {DATA_ROOT_VAR} and "
        f"{MAPS_ROOT_VAR} (and {EXP_ROOT_VAR} for the results) to the folders of the devkit's dataset setup, "
        f"see {DOCS}; without the data, scenario_builder={DATA_FREE_BUILDERS[0]} runs our synthetic scenarios"
    )
