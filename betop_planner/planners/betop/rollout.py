"""How ego would drive each candidate: the simulator's two-stage controller (LQR tracker +
kinematic bicycle, ``control/controller.py``, the batched rollout PDM-Closed's simulation stage
runs too) from the present state, not the plan's own poses, which a tracker cuts or overshoots in turns.
"""

from __future__ import annotations

import numpy as np

from betop_planner.common.state import DT, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.control.controller import rollout_lqr_bicycle


def tracked_states(ego: np.ndarray, world: np.ndarray, steps: int, vehicle: VehicleParameters = PACIFICA) -> np.ndarray:
    """One batched rollout over every candidate.

    The candidate's first ``steps`` are the reference, as PDM tracks its 4 s proposals and PDMScore
    the planner's trajectory (past the reference's end the tracker holds its last pose).

    :param ego: [EgoIndex.SIZE] the present ego state.
    :param world: [K, T, 3] candidates' poses at steps 1..T, world frame.
    :param steps: steps rolled out (at most T).
    :param vehicle: ego geometry.
    :return: [K, min(steps, T) + 1, EgoIndex.SIZE] states, the present first.
    """
    steps = min(steps, world.shape[1])
    present = np.broadcast_to(ego[None, None, : EgoIndex.HEADING + 1], (len(world), 1, 3))
    poses = np.concatenate([present, world[:, :steps]], 1)  # [K, steps + 1, 3]
    return rollout_lqr_bicycle(np.repeat(ego[None], len(world), 0), poses, DT, steps, DT, vehicle)
