"""Closed-loop simulator with nuPlan's stepping, agent policies, parallel runner and results."""
