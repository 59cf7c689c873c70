"""betop-planner: BeTopNet (NeurIPS 2024) for nuPlan-style closed-loop planning.

The core package never imports ``nuplan``; :mod:`betop_planner.nuplan` is the adapter layer.
"""

__version__ = "0.14.0"
