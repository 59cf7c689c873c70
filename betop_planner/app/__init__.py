"""The composition layer: the ``betop`` command line, Hydra composition of ``config/``, the
training entry point and the wiring of a config's data source (the one lazy entry into
:mod:`betop_planner.nuplan`). Nothing below this layer imports it."""
