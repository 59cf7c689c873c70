"""Hydra plugin package of betop-planner (``hydra_plugins`` itself is a namespace package)."""
