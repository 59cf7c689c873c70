"""Does a planner plan blind? A self-contained check a learned planner runs before each step.

A network that sees no map (an empty map, or ego kilometres from every lane) still outputs plans,
but they mean nothing: the step brakes instead and records why. A missing route is recorded but
not braked for (BeTop's network does not read the route; its plans stay meaningful). Agents whose
state holds NaN / inf are dropped from the features (``features/builder.py``); they are counted
here so the report says how much of the scene the planner did not see.

The check is scene-only (the map and route travel with the :class:`~betop_planner.scene.Scene`),
so any planner can use it through ``FallbackGuard(blind_check=True)``.
"""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np

from betop_planner.common.state import EgoIndex
from betop_planner.scene import Scene

#: [m] ego farther than this from every lane sees no map polyline (the feature spec's map radius)
OFF_MAP_DISTANCE = 100.0
BLIND_EMPTY_MAP = "empty_map"
BLIND_OFF_MAP = "off_map"
WARN_NO_ROUTE = "no_route"


def blind_reason(scene: Scene, off_map_distance: float = OFF_MAP_DISTANCE) -> Optional[str]:
    """Why a map-reading planner cannot plan meaningfully in this scene, or None.

    :param scene: the present scene.
    :param off_map_distance: [m] ego farther than this from every lane plans blind.
    :return: ``"<kind>: <detail>"`` or None.
    """
    ego = np.asarray(scene.ego_state, dtype=np.float64)
    pose = ego[[EgoIndex.X, EgoIndex.Y, EgoIndex.HEADING]]
    if not np.isfinite(pose).all():
        return None  # not a map question: the planner raises on it and the guard's fallback holds
    if not scene.map.lanes:
        return f"{BLIND_EMPTY_MAP}: map '{scene.map.name}' has no lanes"
    if not scene.map.lanes_in_radius(pose[:2], off_map_distance):
        return f"{BLIND_OFF_MAP}: no lane within {off_map_distance:g} m of ego at ({pose[0]:.0f}, {pose[1]:.0f})"
    return None


def non_finite_agents(scene: Scene) -> int:
    """:param scene: the present scene. :return: agents with a valid step whose state or size is not finite."""
    tracks = scene.agents
    if not tracks.num_agents:
        return 0
    bad_state = (~np.isfinite(tracks.states).all(-1) & tracks.valid).any(-1)  # [N]
    bad_size = ~np.isfinite(tracks.sizes).all(-1) & tracks.valid.any(-1)
    return int((bad_state | bad_size).sum())


class BlindMonitor:
    """Counts blind steps (by kind), route-less steps and non-finite agents over one scenario."""

    def __init__(self) -> None:
        self.blind: Dict[str, int] = {}
        self.no_route_steps = self.non_finite_agent_steps = self.max_non_finite_agents = 0
        self.reset()

    def reset(self) -> None:
        """Forget the previous scenario."""
        self.blind = {}
        self.no_route_steps = self.non_finite_agent_steps = self.max_non_finite_agents = 0

    def check(self, scene: Scene) -> Optional[str]:
        """Record what this step lacks. :param scene: the present scene. :return: a reason to brake, or None."""
        if not scene.route_roadblock_ids:
            self.no_route_steps += 1
        dropped = non_finite_agents(scene)
        self.non_finite_agent_steps += dropped
        self.max_non_finite_agents = max(self.max_non_finite_agents, dropped)
        reason = blind_reason(scene)
        if reason is not None:
            kind = reason.split(":", 1)[0]
            self.blind[kind] = self.blind.get(kind, 0) + 1
        return reason

    def report(self) -> Dict[str, object]:
        """:return: ``blind_steps`` (kind -> steps braked for), ``no_route_steps`` and the non-finite agent counts."""
        return {
            "blind_steps": dict(self.blind),
            "no_route_steps": self.no_route_steps,
            "non_finite_agent_steps": self.non_finite_agent_steps,
            "max_non_finite_agents": self.max_non_finite_agents,
        }
