"""The core never imports the nuPlan devkit; the adapter package says how to install it when absent.

Both checks run in a fresh interpreter (subprocess) so modules imported by other tests do not leak in.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

WALK_AND_REPORT = textwrap.dedent(
    """
    import importlib, json, pkgutil, sys
    import betop_planner
    after_top = sorted(m for m in sys.modules if m == "nuplan" or m.startswith("nuplan."))
    failed = {}
    unavailable = {}
    for info in pkgutil.walk_packages(betop_planner.__path__, prefix="betop_planner."):
        if info.name == "betop_planner.nuplan" or info.name.startswith("betop_planner.nuplan."):
            continue
        if info.name.endswith(".__main__"):  # running the CLI is not importing it
            continue
        try:
            importlib.import_module(info.name)
        except ModuleNotFoundError as exc:
            top = (exc.name or "").split(".")[0]
            if top in ("nuplan", "betop_planner") or not top:
                failed[info.name] = f"{type(exc).__name__}: {exc}"
            else:  # an optional third-party dependency absent from this venv (e.g. lightning)
                unavailable[info.name] = top
        except Exception as exc:  # a module that fails to import is reported, not hidden
            failed[info.name] = f"{type(exc).__name__}: {exc}"
    leaked = sorted(m for m in sys.modules if m == "nuplan" or m.startswith("nuplan."))
    walked = sorted(m for m in sys.modules if m.startswith("betop_planner."))
    print(json.dumps({"after_top": after_top, "leaked": leaked, "failed": failed, "walked": walked, "unavailable": unavailable}))
    """
)

# Hides the devkit from a child interpreter, whether or not it is installed, by refusing the
# top-level ``nuplan`` name at the front of the import machinery.
HIDE_DEVKIT = textwrap.dedent(
    """
    import importlib.abc, sys
    class _NoNuplan(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "nuplan" or name.startswith("nuplan."):
                raise ModuleNotFoundError(f"No module named '{name}'", name=name)
            return None
    sys.meta_path.insert(0, _NoNuplan())
    """
)


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_core_modules_do_not_import_nuplan() -> None:
    """Importing betop_planner and every core module puts no ``nuplan`` module in sys.modules."""
    proc = _run(WALK_AND_REPORT)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["after_top"] == [], f"'import betop_planner' imported {report['after_top']}"
    assert report["leaked"] == [], f"core modules imported nuPlan modules: {report['leaked']}"
    assert report["failed"] == {}, f"core modules failed to import: {report['failed']}"
    # the walk really covered the core (guards against a walk that silently visits nothing)
    for expected in ("betop_planner.scene", "betop_planner.maps.map_model", "betop_planner.planners.registry"):
        assert expected in report["walked"]


def test_adapter_without_devkit_raises_one_clear_import_error() -> None:
    """``import betop_planner.nuplan`` without the devkit raises NuPlanNotInstalledError with install steps."""
    code = HIDE_DEVKIT + textwrap.dedent(
        """
        import betop_planner
        try:
            import betop_planner.nuplan
        except ImportError as exc:
            print(type(exc).__name__)
            print(str(exc))
        else:
            print("NO ERROR")
        """
    )
    proc = _run(code)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0] == "NuPlanNotInstalledError", proc.stdout
    message = "\n".join(lines[1:])
    assert "nuplan-devkit" in message and "pip install" in message and "docs/nuplan.md" in message


@pytest.mark.parametrize("module", ["betop_planner.nuplan.plugin.planners", "betop_planner.nuplan.world.scenario"])
def test_adapter_submodules_without_devkit_raise_the_same_error(module: str) -> None:
    """A submodule import fails at the package guard, not deep inside with a bare ModuleNotFoundError."""
    proc = _run(HIDE_DEVKIT + f"\ntry:\n    import {module}\nexcept ImportError as exc:\n    print(type(exc).__name__)\n")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "NuPlanNotInstalledError"
