"""Controllers that track a :class:`~betop_planner.trajectory.Trajectory`: nuPlan's two-stage
LQR + kinematic bicycle, perfect tracking, and the batched closed-loop rollout PDM uses."""
