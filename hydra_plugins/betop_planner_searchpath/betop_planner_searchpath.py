"""Exposes :class:`BetopPlannerSearchPathPlugin` to Hydra's plugin scan, only where nuPlan is installed
(without the devkit there are no nuPlan scripts to extend, and importing the adapter would fail)."""

from __future__ import annotations

import importlib.util

if importlib.util.find_spec("nuplan") is not None:
    from betop_planner.nuplan.plugin.hydra_plugin import BetopPlannerSearchPathPlugin  # noqa: F401
