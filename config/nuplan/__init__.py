"""Hydra config groups that nuPlan's scripts find through the betop-planner search-path plugin."""
