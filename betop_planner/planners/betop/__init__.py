"""The BeTop planner as a pipeline of stages (``planner.py`` runs them in order).

==================  ==========================================================================
module              stage / role
==================  ==========================================================================
``config.py``       the one typed configuration (a nested dataclass per stage; torch-free)
``shipped.py``      where checkpoints come from (torch-free)
``inference.py``    features -> BeTopNet forward -> outputs, cached per scene
``forecast.py``     the agent forecast read from the outputs (world frame)
``context.py``      one scenario's map, route, PDM scorer and route centreline
``candidates.py``   the network's plans, the braked paths, the centreline candidates; eligibility
``rollout.py``      each candidate tracked by the LQR + bicycle controller
``cost.py``         C_k: trunk cost, drivable and PDM terms; the scores
``selection.py``    confidence - lambda_m C_k, or the authors' PDM ranking
``safety.py``       the safety net's checks, brake and records
``step_record.py``  what a step saw and chose (renders, tests)
``planner.py``      :class:`~betop_planner.planners.betop.planner.BeTopPlanner` and its factories
``motion_model.py`` BeTopNet as PDM-Closed's motion model (``planners/betop_pdm.py``)
==================  ==========================================================================

The package itself imports nothing, so reading the configuration does not import torch.
"""
