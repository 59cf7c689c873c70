"""Our world served to the devkit: synthetic maps, scenarios and agents as nuPlan's own objects.

Named ``world`` because what it serves is the core's synthetic world (maps, scenario logs, the
scenarios' own driver), shaped so that nuPlan's simulator, observations and metric engine run on it
as on nuPlan's data: core objects come in, devkit objects go out.

- a core ``RoadMap`` as an in-memory maps DB in the GPKG layer schema that ``NuPlanMap`` reads
  (``maps_db``);
- a synthetic ``ScenarioLog`` as an ``AbstractScenario`` (``scenario``) and the scenario builder
  for nuPlan's Hydra scripts (``scenario_builder``: ``scenario_builder=betop_synthetic``);
- the interactive closed loop as a devkit observation (``interactive_observation``:
  ``observation=betop_interactive_agents``).

The direction rule (``tests/test_layers.py``): this subpackage imports only the core and the shared
conversions in :mod:`betop_planner.nuplan.conversions`, never :mod:`betop_planner.nuplan.plugin`
(which sits above it and may import from here), so our world serves the devkit without our planners.
"""
