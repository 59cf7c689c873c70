"""The package's top folders form layers that only point down, with no import cycle.

Every ``import`` in every module counts, at module level or deferred inside a function: a
deferred import is still a dependency, it only moves the failure to run time. The check reads the
sources (no import), so it also covers ``betop_planner/nuplan/`` without the devkit.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Dict, List, Set, Tuple

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "betop_planner"

# Bottom to top. A unit may import units of its own layer (without a cycle) and of layers below.
LAYERS: Tuple[Tuple[str, ...], ...] = (
    ("common",),
    ("maps",),
    ("scene", "trajectory", "history"),  # the contracts every layer shares
    ("control",),
    ("topology",),
    ("features",),
    ("model",),
    ("metrics",),
    ("planners",),
    ("scenarios",),
    ("sim",),
    ("evaluation", "viz"),
    ("training",),
    ("nuplan",),  # the devkit adapters (inside them: NUPLAN_LAYERS); entered lazily only from app/
    ("app",),  # composition: CLI, Hydra compose, training entry, cache wiring
    ("__init__", "__main__"),
)
LEVEL = {unit: level for level, units in enumerate(LAYERS) for unit in units}

# Inside nuplan/, bottom to top: its root modules ("": the devkit check and the conversions both
# adapters share), world/ (core -> devkit: our maps, scenarios and agents served to the devkit) and
# plugin/ (devkit -> core: the devkit runs our planners, builders, cache source and PDMScore).
# plugin/ may import world/ (it recognises what world/ serves: a served map's bridges, the
# synthetic builder); world/ never imports plugin/, and the root imports neither.
NUPLAN_LAYERS: Tuple[str, ...] = ("", "world", "plugin")


def _unit(module: str) -> str:
    """:param module: dotted name inside the package. :return: its top folder or root module."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _imports(path: Path, package_dir: Path = PACKAGE) -> Set[str]:
    """:param path: a module file. :param package_dir: the package folder it is in.
    :return: every betop_planner module it imports (absolute names)."""
    rel = path.relative_to(package_dir.parent).with_suffix("")
    package = ".".join(rel.parts[:-1]) if path.name != "__init__.py" else ".".join(rel.parts[:-1])
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.add(name)
            found.update(f"{name}.{alias.name}" for alias in node.names)  # `from pkg import module`
    return {name for name in found if name == "betop_planner" or name.startswith("betop_planner.")}


def _unit_graph() -> Dict[str, Dict[str, List[str]]]:
    """:return: unit -> imported unit -> the modules that import it (for the message)."""
    graph: Dict[str, Dict[str, List[str]]] = defaultdict(lambda: defaultdict(list))
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        module = ".".join(rel.parts)
        source = _unit(module)
        for target in {_unit(name) for name in _imports(path)} - {source}:
            graph[source][target].append(module)
    return graph


def _find_cycle(graph: Dict[str, Dict[str, List[str]]]) -> List[str]:
    """:return: one cycle of units (first unit repeated at the end), or [] when there is none."""
    state: Dict[str, int] = {}
    stack: List[str] = []

    def visit(node: str) -> List[str]:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, {})):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return []

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return []


def test_every_top_folder_has_a_layer():
    units = {_unit(".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts)) for p in PACKAGE.rglob("*.py")}
    assert sorted(units - set(LEVEL)) == [], "add the new top folder to LAYERS"


def test_no_import_cycle_between_top_folders():
    graph = _unit_graph()
    cycle = _find_cycle(graph)
    where = [f"{a} -> {b}: {sorted(graph[a][b])[:3]}" for a, b in zip(cycle, cycle[1:])]
    assert cycle == [], f"import cycle {' -> '.join(cycle)}; {where}"


def test_layers_only_point_down():
    graph = _unit_graph()
    upward = [
        f"{source} -> {target} ({sorted(modules)[:3]})"
        for source, targets in graph.items()
        for target, modules in targets.items()
        if LEVEL[target] > LEVEL[source]
    ]
    assert upward == []


def test_common_imports_nothing_above_it():
    assert dict(_unit_graph().get("common", {})) == {}


def test_only_the_composition_layer_enters_the_nuplan_adapters():
    graph = _unit_graph()
    assert sorted(source for source, targets in graph.items() if "nuplan" in targets) == ["app"]


def _nuplan_edges(package_dir: Path = PACKAGE) -> Dict[Tuple[str, str], List[str]]:
    """:param package_dir: the package folder.
    :return: (part of nuplan/, imported part) -> the modules that import it; a part is a subfolder
    of nuplan/, or "" for its root modules."""
    root = package_dir / "nuplan"

    def part(module: str) -> str:
        parts = module.split(".")
        return parts[2] if len(parts) > 2 and (root / parts[2]).is_dir() else ""

    edges: Dict[Tuple[str, str], List[str]] = defaultdict(list)
    for path in sorted(root.rglob("*.py")):
        module = ".".join(path.relative_to(package_dir.parent).with_suffix("").parts)
        for name in _imports(path, package_dir):
            if (name == "betop_planner.nuplan" or name.startswith("betop_planner.nuplan.")) and part(name) != part(module):
                edges[(part(module), part(name))].append(module)
    return edges


def _nuplan_upward(package_dir: Path = PACKAGE) -> List[str]:
    """:param package_dir: the package folder. :return: the imports inside nuplan/ that break NUPLAN_LAYERS."""
    level = {part: i for i, part in enumerate(NUPLAN_LAYERS)}
    where = {part: f"nuplan/{part}/" if part else "nuplan/*.py" for part in level}
    return [
        f"{where[source]} -> {where[target]} ({sorted(set(modules))[:3]})"
        for (source, target), modules in sorted(_nuplan_edges(package_dir).items())
        if level[target] > level[source]
    ]


def test_every_nuplan_subpackage_has_a_layer():
    parts = {p.relative_to(PACKAGE / "nuplan").parts[0] for p in (PACKAGE / "nuplan").glob("*/**/*.py")}
    assert sorted(parts - set(NUPLAN_LAYERS)) == [], "add the new nuplan/ subfolder to NUPLAN_LAYERS"
    assert parts == set(NUPLAN_LAYERS) - {""}


def test_the_nuplan_adapters_point_one_way():
    """world/ (our world served to the devkit) never imports plugin/ (the devkit runs our code);
    the root modules of nuplan/ (the shared conversions) import neither."""
    assert _nuplan_upward() == []


def test_the_one_way_rule_catches_an_import_against_it(tmp_path):
    """The rule above, on a hand-made package: a deferred world -> plugin import and a root ->
    world import are caught; plugin -> world and plugin -> root are allowed."""
    modules = {
        "__init__.py": "",
        "nuplan/__init__.py": "",
        "nuplan/conversions.py": "from betop_planner.nuplan import world\n",
        "nuplan/world/__init__.py": "",
        "nuplan/world/scenario.py": "from betop_planner.nuplan.conversions import x\ndef f():\n    from ..plugin.map_api import y\n",
        "nuplan/plugin/__init__.py": "",
        "nuplan/plugin/map_api.py": "from betop_planner.nuplan.world.scenario import z\nfrom betop_planner.nuplan.conversions import x\n",
    }
    for name, text in modules.items():
        (tmp_path / "betop_planner" / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "betop_planner" / name).write_text(text, encoding="utf-8")
    assert _nuplan_upward(tmp_path / "betop_planner") == [
        "nuplan/*.py -> nuplan/world/ (['betop_planner.nuplan.conversions'])",
        "nuplan/world/ -> nuplan/plugin/ (['betop_planner.nuplan.world.scenario'])",
    ]


@pytest.mark.parametrize("unit", ["common", "maps", "control", "metrics", "planners", "sim", "training", "app"])
def test_each_layer_imports_alone(unit):
    """A layer imports in a fresh interpreter before anything above it is loaded."""
    code = (
        "import importlib, pkgutil, sys\n"
        f"pkg = importlib.import_module('betop_planner.{unit}')\n"
        "for info in pkgutil.walk_packages(pkg.__path__, prefix=pkg.__name__ + '.'):\n"
        "    importlib.import_module(info.name)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
