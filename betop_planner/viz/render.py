"""Bird's-eye renders of scenes and simulation runs (PNG / GIF), headless with matplotlib's Agg canvas.

One :class:`BirdsEyeRenderer` holds a figure with the static map drawn once; each frame only redraws
the dynamic layer (agents, ego, plan, overlays, light colours), so a GIF of a run stays fast.
Output is deterministic: fixed canvas size, no timestamps in the files, overlays in input order.

Overlays (:class:`RenderOverlays`) take plain arrays so BeTop / PDM renders reuse the renderer:
predicted agent trajectories with their mode probabilities, several ego plans (contingency
branches) with scores, and ego->agent topology edges weighted by a score.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Dict, List, Mapping, Optional, Sequence, Union

import numpy as np
from matplotlib import colormaps
from matplotlib.artist import Artist
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure

from betop_planner.common.geometry import box_corners, to_global_points
from betop_planner.common.state import AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA, VehicleParameters, rear_axle_to_center
from betop_planner.history import SimulationHistory
from betop_planner.maps.map_model import RoadMap
from betop_planner.scene import AgentTracks, Scene
from betop_planner.trajectory import Trajectory

PathLike = Union[str, "os.PathLike[str]"]

EGO_COLOR = "#8a2be2"  # used by nothing else, so tests (and eyes) can find ego
PLAN_COLOR = "#ff1493"
AGENT_COLORS: Dict[int, str] = {
    int(AgentType.VEHICLE): "#1f77b4",
    int(AgentType.PEDESTRIAN): "#2ca02c",
    int(AgentType.BICYCLE): "#ff7f0e",
    int(AgentType.STATIC): "#7f7f7f",
}
UNKNOWN_AGENT_COLOR = "#bcbd22"
LIGHT_COLORS: Dict[int, str] = {
    int(TrafficLightStatus.GREEN): "#00b050",
    int(TrafficLightStatus.YELLOW): "#ffc000",
    int(TrafficLightStatus.RED): "#e00000",
    int(TrafficLightStatus.UNKNOWN): "#a0a0a0",
}
LANE_FACE = "#e8e8e8"
ROUTE_FACE = "#d6e6ff"
CONNECTOR_FACE = "#f2f2f2"
BOUNDARY_COLOR = "#a8a8a8"
CENTERLINE_COLOR = "#c4c4c4"
CROSSWALK_FACE = "#cccccc"
STOP_LINE_COLOR = "#404040"
TOPOLOGY_COLOR = "#ff8c00"
BRANCH_COLORMAP = "viridis"

TRAIL_STEPS = 20  # 2 s of history behind each box
PLAN_MARK_EVERY_S = 1.0  # dots on the plan every second
MIN_TOPOLOGY_SCORE = 0.05  # edges below this are not drawn

# z-order of the layers, bottom to top
Z_LANE, Z_LINES, Z_LIGHTS, Z_TRAILS, Z_PRED, Z_TOPO, Z_AGENTS, Z_BRANCH, Z_PLAN, Z_EGO, Z_TEXT = range(11)


class RenderError(ValueError):
    """An overlay array has the wrong shape (the message names it)."""


@dataclass(frozen=True)
class RenderOverlays:
    """Optional arrays drawn on top of a scene (world frame unless ``in_ego_frame``).

    :param predictions: [A, M, T, 2] predicted agent positions.
    :param prediction_probs: [A, M] mode probabilities (line alpha); uniform when None.
    :param prediction_agent_index: [A] index into the scene's agents (colour by type); 0..A-1 when None.
    :param ego_plans: [K, T, 2] candidate ego plans / contingency branches (rear axle).
    :param ego_plan_scores: [K] score of each plan (colour, and the best is drawn bold).
    :param topology_scores: [N] ego->agent edge weight in [0, 1] for each scene agent.
    :param in_ego_frame: the arrays are in the present ego rear-axle frame (features / model outputs).
    :param title: text in the top-left corner.
    """

    predictions: Optional[np.ndarray] = None
    prediction_probs: Optional[np.ndarray] = None
    prediction_agent_index: Optional[np.ndarray] = None
    ego_plans: Optional[np.ndarray] = None
    ego_plan_scores: Optional[np.ndarray] = None
    topology_scores: Optional[np.ndarray] = None
    in_ego_frame: bool = False
    title: Optional[str] = None


@dataclass(frozen=True)
class RenderConfig:
    """Canvas and view.

    :param radius: [m] half the side of the square view around ego.
    :param size_px: side of the square image in pixels.
    :param dpi: dots per inch of the canvas (only changes line-width scale).
    :param vehicle: ego geometry.
    """

    radius: float = 50.0
    size_px: int = 800
    dpi: int = 100
    vehicle: VehicleParameters = field(default=PACIFICA)

    def __post_init__(self) -> None:
        if not (self.radius > 0 and np.isfinite(self.radius)):
            raise RenderError(f"radius must be positive, got {self.radius}")
        if int(self.size_px) != self.size_px or self.size_px < 64:
            raise RenderError(f"size_px must be an integer >= 64, got {self.size_px}")


def _agent_colors(types: np.ndarray) -> List[str]:
    return [AGENT_COLORS.get(int(t), UNKNOWN_AGENT_COLOR) for t in types]


class BirdsEyeRenderer:
    """A reusable canvas over one map: static map layer drawn once, a dynamic layer per frame.

    :param road_map: the map.
    :param route_roadblock_ids: route roadblocks (their lanes are highlighted).
    :param config: canvas and view.
    :param map_center: draw only lanes within ``3 x radius`` of this point (whole map when None).
    """

    def __init__(
        self,
        road_map: RoadMap,
        route_roadblock_ids: Sequence[str] = (),
        config: Optional[RenderConfig] = None,
        map_center: Optional[Union[Sequence[float], np.ndarray]] = None,
    ) -> None:
        self.config = config or RenderConfig()
        inches = self.config.size_px / self.config.dpi
        self.figure = Figure(figsize=(inches, inches), dpi=self.config.dpi, facecolor="white")
        self.canvas = FigureCanvasAgg(self.figure)
        self.ax = self.figure.add_axes((0.0, 0.0, 1.0, 1.0))
        self.ax.set_axis_off()
        self.ax.set_aspect("equal")
        self._dynamic: List[Artist] = []
        self._map = road_map
        self._light_lane_ids: List[str] = []
        self._light_lines: Optional[LineCollection] = None
        self._draw_map(road_map, set(route_roadblock_ids), map_center)

    # ------------------------------------------------------------------ static layer
    def _draw_map(self, road_map: RoadMap, route: set, center: Optional[Union[Sequence[float], np.ndarray]]) -> None:
        if center is None:
            lanes = list(road_map.lanes.values())
            crosswalks = list(road_map.crosswalks.values())
        else:
            lanes = road_map.lanes_in_radius(center, 3.0 * self.config.radius)
            crosswalks = road_map.crosswalks_in_radius(center, 3.0 * self.config.radius)
        faces = [ROUTE_FACE if ln.roadblock_id in route else (CONNECTOR_FACE if ln.is_connector else LANE_FACE) for ln in lanes]
        polys = [np.asarray(ln.polygon.exterior.coords) for ln in lanes if not ln.polygon.is_empty]
        faces = [f for f, ln in zip(faces, lanes) if not ln.polygon.is_empty]
        self.ax.add_collection(PolyCollection(polys, facecolors=faces, edgecolors="none", zorder=Z_LANE))
        if crosswalks:
            self.ax.add_collection(
                PolyCollection(
                    [c.polygon for c in crosswalks], facecolors=CROSSWALK_FACE, edgecolors="#999999", hatch="///", linewidths=0.5, zorder=Z_LANE
                )
            )
        bounds = [ln.left_boundary for ln in lanes if not ln.is_connector] + [ln.right_boundary for ln in lanes if not ln.is_connector]
        self.ax.add_collection(LineCollection(bounds, colors=BOUNDARY_COLOR, linewidths=0.8, zorder=Z_LINES))
        self.ax.add_collection(
            LineCollection([ln.centerline for ln in lanes], colors=CENTERLINE_COLOR, linewidths=0.6, linestyles=(0, (4, 4)), zorder=Z_LINES)
        )
        if road_map.stop_lines:
            self.ax.add_collection(
                PolyCollection([s.polygon for s in road_map.stop_lines.values()], facecolors=STOP_LINE_COLOR, edgecolors="none", zorder=Z_LINES)
            )
        lit = [ln for ln in lanes if ln.is_connector]
        self._light_lane_ids = [ln.id for ln in lit]
        if lit:
            self._light_lines = LineCollection(
                [ln.centerline for ln in lit], colors=LIGHT_COLORS[int(TrafficLightStatus.UNKNOWN)], linewidths=2.0, zorder=Z_LIGHTS
            )
            self.ax.add_collection(self._light_lines)

    # ------------------------------------------------------------------ dynamic layer
    def clear_dynamic(self) -> None:
        """Remove everything drawn by the last :meth:`draw_frame`."""
        for artist in self._dynamic:
            artist.remove()
        self._dynamic = []

    def _add(self, artist):
        self._dynamic.append(artist)
        return artist

    def draw_frame(
        self,
        ego_history: np.ndarray,
        agents: AgentTracks,
        traffic_lights: Dict[str, TrafficLightStatus],
        plan: Optional[Trajectory] = None,
        overlays: Optional[RenderOverlays] = None,
        label: Optional[str] = None,
    ) -> None:
        """Draw one moment; the view centres on the present ego rear axle.

        :param ego_history: [H+1, EgoIndex.SIZE] ego states, last = present.
        :param agents: tracks over the same steps, last = present.
        :param traffic_lights: connector id -> status (connectors not listed are drawn as UNKNOWN).
        :param plan: ego plan to draw.
        :param overlays: predictions, branches, topology.
        :param label: text in the top-left corner (overrides ``overlays.title``).
        """
        self.clear_dynamic()
        ego = np.asarray(ego_history, dtype=np.float64)
        present = ego[-1]
        r = self.config.radius
        self.ax.set_xlim(present[EgoIndex.X] - r, present[EgoIndex.X] + r)
        self.ax.set_ylim(present[EgoIndex.Y] - r, present[EgoIndex.Y] + r)
        if self._light_lines is not None:
            self._light_lines.set_colors([self._light_color(i, traffic_lights) for i in self._light_lane_ids])
        self._draw_agents(agents)
        if overlays is not None:
            self._draw_overlays(overlays, present, agents)
        if plan is not None:
            self._draw_plan(plan)
        self._draw_ego(ego)
        text = label if label is not None else (overlays.title if overlays is not None else None)
        if text:
            self._add(
                self.ax.text(
                    0.01,
                    0.99,
                    text,
                    transform=self.ax.transAxes,
                    va="top",
                    ha="left",
                    fontsize=10,
                    zorder=Z_TEXT,
                    bbox=dict(facecolor="white", alpha=0.8, edgecolor="none"),
                )
            )

    def _light_color(self, lane_id: str, traffic_lights: Dict[str, TrafficLightStatus]):
        """A listed connector takes its light's colour, an unlisted signalised one UNKNOWN, others none."""
        if lane_id in traffic_lights:
            return LIGHT_COLORS[int(traffic_lights[lane_id])]
        if self._map.lane(lane_id).has_traffic_light:
            return LIGHT_COLORS[int(TrafficLightStatus.UNKNOWN)]
        return (0.0, 0.0, 0.0, 0.0)

    def _draw_agents(self, agents: AgentTracks) -> None:
        if agents.num_agents == 0:
            return
        now = agents.valid[:, -1]  # [N]
        colors = _agent_colors(agents.types)
        trails = []
        trail_colors = []
        for i in np.nonzero(agents.valid.any(-1))[0]:
            pts = agents.states[i, -TRAIL_STEPS - 1 :][agents.valid[i, -TRAIL_STEPS - 1 :], : AgentIndex.Y + 1]
            if len(pts) >= 2:
                trails.append(pts)
                trail_colors.append(to_rgba(colors[i], 0.45))
        if trails:
            self._add(self.ax.add_collection(LineCollection(trails, colors=trail_colors, linewidths=1.5, zorder=Z_TRAILS)))
        if not now.any():
            return
        idx = np.nonzero(now)[0]
        poses = agents.states[idx, -1, : AgentIndex.HEADING + 1]  # [K, 3]
        corners = box_corners(poses, agents.sizes[idx, 0], agents.sizes[idx, 1])  # [K, 4, 2]
        self._add(
            self.ax.add_collection(
                PolyCollection(list(corners), facecolors=[colors[i] for i in idx], edgecolors="black", linewidths=0.6, zorder=Z_AGENTS)
            )
        )
        front_mid = 0.5 * (corners[:, 0] + corners[:, 3])  # [K, 2]
        heading_lines = np.stack([poses[:, :2], front_mid], 1)  # [K, 2, 2]
        self._add(self.ax.add_collection(LineCollection(list(heading_lines), colors="black", linewidths=0.8, zorder=Z_AGENTS)))

    def _draw_ego(self, ego: np.ndarray) -> None:
        veh = self.config.vehicle
        present = ego[-1]
        trail = ego[-TRAIL_STEPS - 1 :, : EgoIndex.Y + 1]
        if len(trail) >= 2:
            self._add(self.ax.plot(trail[:, 0], trail[:, 1], color=EGO_COLOR, alpha=0.45, linewidth=1.5, zorder=Z_TRAILS)[0])
        center = rear_axle_to_center(present[: EgoIndex.HEADING + 1], veh)
        corners = box_corners(center, veh.length, veh.width)  # [4, 2]
        self._add(self.ax.add_collection(PolyCollection([corners], facecolors=EGO_COLOR, edgecolors="black", linewidths=0.8, zorder=Z_EGO)))
        front_mid = 0.5 * (corners[0] + corners[3])
        self._add(self.ax.plot([center[0], front_mid[0]], [center[1], front_mid[1]], color="white", linewidth=1.0, zorder=Z_EGO + 0.1)[0])

    def _draw_plan(self, plan: Trajectory) -> None:
        xy = plan.states[:, : EgoIndex.Y + 1]
        self._add(self.ax.plot(xy[:, 0], xy[:, 1], color=PLAN_COLOR, linewidth=2.0, zorder=Z_PLAN)[0])
        every = max(int(round(PLAN_MARK_EVERY_S / plan.dt)), 1)
        marks = xy[every::every]
        if len(marks):
            self._add(self.ax.scatter(marks[:, 0], marks[:, 1], s=12, color=PLAN_COLOR, zorder=Z_PLAN))

    def _draw_overlays(self, ov: RenderOverlays, present: np.ndarray, agents: AgentTracks) -> None:
        origin = present[: EgoIndex.HEADING + 1]

        def world(points: np.ndarray) -> np.ndarray:  # [..., T, 2]
            return to_global_points(points, origin) if ov.in_ego_frame else points

        pred = None if ov.predictions is None else np.asarray(ov.predictions, dtype=np.float64)
        if pred is not None and (pred.ndim != 4 or pred.shape[-1] != 2):
            raise RenderError(f"predictions must be [A, M, T, 2], got {pred.shape}")
        # a scene with no agent to predict (A = 0) draws no prediction
        if pred is not None and pred.size:
            a, m = pred.shape[:2]
            probs = np.full((a, m), 1.0 / max(m, 1)) if ov.prediction_probs is None else np.asarray(ov.prediction_probs, float)
            if probs.shape != (a, m):
                raise RenderError(f"prediction_probs must be [{a}, {m}], got {probs.shape}")
            index = np.arange(a) if ov.prediction_agent_index is None else np.asarray(ov.prediction_agent_index, int)
            if index.shape != (a,):
                raise RenderError(f"prediction_agent_index must be [{a}], got {index.shape}")
            types = [agents.types[i] if 0 <= i < agents.num_agents else -1 for i in index]
            colors = _agent_colors(np.asarray(types))
            alpha = 0.15 + 0.85 * probs / np.maximum(probs.max(-1, keepdims=True), 1e-9)  # [A, M]
            pts = world(pred.reshape(a * m, -1, 2))  # [A*M, T, 2]
            rgba = [to_rgba(colors[i // m], float(alpha.reshape(-1)[i])) for i in range(a * m)]
            self._add(self.ax.add_collection(LineCollection(list(pts), colors=rgba, linewidths=1.2, zorder=Z_PRED)))
        if ov.ego_plans is not None:
            plans = np.asarray(ov.ego_plans, dtype=np.float64)
            if plans.ndim != 3 or plans.shape[-1] != 2:
                raise RenderError(f"ego_plans must be [K, T, 2], got {plans.shape}")
            k = plans.shape[0]
            scores = np.zeros(k) if ov.ego_plan_scores is None else np.asarray(ov.ego_plan_scores, dtype=np.float64)
            if scores.shape != (k,):
                raise RenderError(f"ego_plan_scores must be [{k}], got {scores.shape}")
            pts = world(plans)
            span = scores.max() - scores.min() if k else 0.0
            norm = (scores - scores.min()) / span if span > 0 else np.ones(k)
            cmap = colormaps[BRANCH_COLORMAP]
            best = int(np.argmax(scores)) if k else -1
            widths = [2.5 if i == best else 1.0 for i in range(k)]
            self._add(self.ax.add_collection(LineCollection(list(pts), colors=[cmap(float(v)) for v in norm], linewidths=widths, zorder=Z_BRANCH)))
            if ov.ego_plan_scores is not None and k:
                end = pts[best, -1]
                self._add(self.ax.text(end[0], end[1], f"{scores[best]:.2f}", fontsize=8, zorder=Z_TEXT))
        if ov.topology_scores is not None:
            score = np.asarray(ov.topology_scores, dtype=np.float64)
            if score.shape != (agents.num_agents,):
                raise RenderError(f"topology_scores must be [{agents.num_agents}] (one per scene agent), got {score.shape}")
            show = (score >= MIN_TOPOLOGY_SCORE) & agents.valid[:, -1]
            if show.any():
                ego_center = rear_axle_to_center(origin, self.config.vehicle)[:2]
                ends = agents.states[show, -1, : AgentIndex.Y + 1]
                segs = np.stack([np.broadcast_to(ego_center, ends.shape), ends], 1)  # [E, 2, 2]
                s = np.clip(score[show], 0.0, 1.0)
                self._add(
                    self.ax.add_collection(
                        LineCollection(
                            list(segs),
                            colors=[to_rgba(TOPOLOGY_COLOR, 0.2 + 0.8 * v) for v in s],
                            linewidths=0.5 + 3.0 * s,
                            zorder=Z_TOPO,
                        )
                    )
                )

    # ------------------------------------------------------------------ output
    def to_rgba(self) -> np.ndarray:
        """:return: [size_px, size_px, 4] uint8 image of the current frame."""
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba()).copy()

    def save_png(self, path: PathLike) -> str:
        """Write the current frame. :param path: output file. :return: the path written."""
        path = os.fspath(path)
        parent = os.path.dirname(path)
        if parent:
            os.makedirs(parent, exist_ok=True)
        self.figure.savefig(path, format="png", dpi=self.config.dpi, metadata={"Software": None})
        return path


def render_scene(
    scene: Scene,
    plan: Optional[Trajectory] = None,
    extra: Optional[RenderOverlays] = None,
    path: Optional[PathLike] = None,
    config: Optional[RenderConfig] = None,
) -> Union[str, np.ndarray]:
    """Bird's-eye view of a scene: lanes (route highlighted, connectors coloured by light), crosswalks,
    stop lines, agents with trails, ego box and plan, plus optional overlays.

    :param scene: the scene.
    :param plan: ego plan to draw.
    :param extra: predictions / branches / topology overlays.
    :param path: PNG file to write; when None the image is returned instead.
    :param config: canvas and view.
    :return: the path written, or [H, W, 4] uint8 RGBA when ``path`` is None.
    """
    renderer = BirdsEyeRenderer(scene.map, scene.route_roadblock_ids, config, map_center=scene.ego_state[:2])
    label = extra.title if extra is not None and extra.title else f"{scene.scenario_id}  t={scene.time_s:.1f}s"
    renderer.draw_frame(scene.ego_history, scene.agents, scene.traffic_lights, plan, extra, label)
    if path is None:
        return renderer.to_rgba()
    return renderer.save_png(path)


def render_history_gif(
    history: SimulationHistory,
    path: PathLike,
    every: int = 2,
    config: Optional[RenderConfig] = None,
    overlays: Optional[Mapping[int, RenderOverlays]] = None,
) -> str:
    """Animate a simulation run: one frame per ``every`` iterations, with the plan made at that iteration.

    :param history: a simulation run.
    :param path: GIF file to write.
    :param every: iterations between frames (frame duration = every x dt).
    :param config: canvas and view.
    :param overlays: iteration -> what the planner saw and decided then (branches, predictions,
        topology; see :class:`~betop_planner.viz.overlays.OverlayRecorder`).
    :return: the path written.
    """
    from PIL import Image  # pillow is a declared dependency; imported here to keep module import light

    if int(every) != every or every < 1:
        raise RenderError(f"every must be a positive integer, got {every}")
    log = history.log
    renderer = BirdsEyeRenderer(log.map, log.route_roadblock_ids, config)
    frames = []
    for i in range(0, history.num_iterations, int(every)):
        start = max(0, i - TRAIL_STEPS)
        lights = log.traffic_lights.at(min(log.num_history + i, log.num_steps - 1))
        plan = history.trajectories[i] if i < len(history.trajectories) else None
        label = f"{log.scenario_id}  {history.planner_name}  t={i * log.dt:.1f}s"
        extra = (overlays or {}).get(i)
        if extra is not None and extra.title:
            label = f"{label}  {extra.title}"
        renderer.draw_frame(history.ego[start : i + 1], history.agents.slice_time(start, i + 1), lights, plan, extra, label)
        frames.append(Image.fromarray(renderer.to_rgba()[..., :3]).quantize(colors=128, method=Image.Quantize.MEDIANCUT))
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    duration_ms = int(round(every * log.dt * 1000))
    frames[0].save(path, format="GIF", save_all=True, append_images=frames[1:], duration=duration_ms, loop=0, optimize=False, disposal=1)
    return path
