# Synthetic interactive scenarios generated in process (no nuPlan data needed).
# nuPlan's simulation builder accepts it with NUPLAN_SIMULATION_ALLOW_ANY_BUILDER=1.
_target_: betop_planner.nuplan.world.scenario_builder.SyntheticScenarioBuilder
_convert_: 'all'
suite: mini          # candidates: train | val | test | mini (betop_planner.scenarios.suites)
scenarios: null      # or an explicit list, e.g. "cut_in:10000-10001,stop_and_go:10000"

defaults:
  - vehicle_parameters: nuplan_vehicle_parameters   # nuPlan's group; the ego controller reads it
