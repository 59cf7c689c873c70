"""Planners: the interface (mirroring nuPlan's), baselines, BeTop and PDM-Closed."""
