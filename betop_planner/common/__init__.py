"""Geometry, vehicle parameters, state layouts, kinematic models, controllers and IDM."""
