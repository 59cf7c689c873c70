# The core PDM-Closed (tuplan_garage's defaults, constant-velocity forecasts) behind nuPlan's
# planner API. Fields: betop_planner.planners.pdm.pdm_closed.PDMClosedConfig (values below are its
# defaults; proposal / scorer take ProposalConfig / PDMScorerConfig fields, e.g.
# +planner.pdm_closed.proposal.headway_time=1.0).
pdm_closed:
  _target_: betop_planner.nuplan.plugin.betop_planners.NuPlanPDMClosedPlanner
  _convert_: 'all'
  map_radius: 200.0           # [m]
  proposal_steps: 40          # 4 s simulated and scored
  trajectory_steps: 80        # 8 s output
  emergency_time_to_collision_s: 2.0
  emergency_max_speed: 5.0
  emergency_decel: 4.05
  observation_modes: most_likely
  reanchor_distance: 3.0
  reanchor_heading: 1.0471975511965976  # [rad] pi / 3: rebuild the centreline when ego's heading differs more
  strict: false
