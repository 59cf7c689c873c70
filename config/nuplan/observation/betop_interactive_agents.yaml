# The interactive closed loop in nuPlan's simulator: the synthetic scenario's own driver moves its
# actors with the simulated ego as a participant (betop_planner/nuplan/world/interactive_observation.py).
# Use with +simulation=closed_loop_reactive_agents observation=betop_interactive_agents scenario_builder=betop_synthetic.
_target_: betop_planner.nuplan.world.interactive_observation.BetopInteractiveAgents
_convert_: 'all'
