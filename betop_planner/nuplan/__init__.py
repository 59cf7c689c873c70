"""Adapters between the core and the nuPlan devkit (``pip install -e nuplan-devkit``; see docs/nuplan.md).

Everything under this package may import ``nuplan``; nothing outside it does. Importing this
package without the devkit raises one :class:`NuPlanNotInstalledError` that says how to install it.
"""

from __future__ import annotations

import importlib.util

INSTALL_HINT = (
    "betop_planner.nuplan needs the nuPlan devkit, which is not on PyPI. Install it with\n"
    "  git clone https://github.com/motional/nuplan-devkit && pip install -e nuplan-devkit --no-deps\n"
    "plus its runtime dependencies pinned for Python 3.11 (see docs/nuplan.md in betop-planner)."
)


class NuPlanNotInstalledError(ImportError):
    """The nuPlan devkit (package ``nuplan``) is not importable."""


def devkit_available() -> bool:
    """:return: True when the ``nuplan`` package can be imported (checked without importing it)."""
    try:
        return importlib.util.find_spec("nuplan") is not None
    except (ImportError, ValueError):  # a broken or blocked install counts as absent
        return False


if not devkit_available():
    raise NuPlanNotInstalledError(INSTALL_HINT)
