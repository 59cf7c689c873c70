"""The devkit runs our code: betop-planner plugged into nuPlan's scripts, simulator and data.

Named ``plugin`` because every module here is something the devkit loads and calls: devkit objects
come in, core objects go to our code, and what it returns goes back as devkit objects.

- our planners behind nuPlan's ``AbstractPlanner`` (``planners``: ``CorePlannerAdapter``;
  ``betop_planners``: BeTop, BeTop-PDM, PDM-Closed), with the one ``PlannerInput`` -> ``Scene``
  step they and the feature builder share (``planner_input``);
- nuPlan data into the core: ``AbstractMap`` -> ``RoadMap`` (``map_api``), ``AbstractScenario`` ->
  ``ScenarioLog`` (``scenario_log``), the core features as the devkit's feature / target builders
  (``feature_builder``), nuPlan scenarios as the source of ``betop cache`` (``cache_source``),
  PDMScore and the Inter mining over nuPlan scenarios (``pdm_score``);
- the Hydra search-path plugin that puts our config groups on nuPlan's scripts' search path
  (``hydra_plugin``, exposed through ``hydra_plugins/betop_planner_searchpath``) and a devkit
  ``Simulation`` from a composed config (``simulation_setup``, for tests and benchmarks).

The direction rule (``tests/test_layers.py``): this subpackage may import
:mod:`betop_planner.nuplan.world` (it recognises the maps and scenarios served from there, e.g. a
synthetic map's bridge connectors) and the shared conversions in :mod:`betop_planner.nuplan.conversions`;
nothing in ``world`` imports from here.
"""
