"""The agent forecast read from one BeTopNet step: world-frame poses of the scene's selected agents.

BeTop's PDM term (``cost.py``) and BeTop-PDM's motion model (``motion_model.py``) read the
network's marginal predictions through :func:`forecast_from_outputs`: each agent's present pose
from the scene first, then the network's poses moved to the world frame and resampled to the
asked step; optionally (BeTop-PDM) held where they reverse, the mean of the modes off ego's lane,
and capped at the present speed (``config.BeTopPDMForecastConfig``).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from betop_planner.common.geometry import (
    path_stations,
    poses_at_stations,
    project_points,
    to_global_poses,
    to_local_poses,
    unwrap_heading,
    wrap_angle,
)
from betop_planner.common.state import DT, AgentIndex, AgentType
from betop_planner.maps.map_model import MapError
from betop_planner.planners.betop.config import CAP_AHEAD, CAP_MODES, CAP_NONE, MODE_TOP1, MOTION_MODES
from betop_planner.planners.betop.inference import BeTopOutputs
from betop_planner.planners.pdm.motion_models import AgentForecast, ForecastError, _check_horizon
from betop_planner.scene import Scene
from betop_planner.topology.joint import recombine_joint, select_interactive_agents

# Agents that do not drive backwards in traffic: with no_reversing their forecasts never go back along the heading.
FORWARD_ONLY_TYPES = (int(AgentType.VEHICLE), int(AgentType.BICYCLE))
# An agent is on ego's route lane when its box centre lies within this lateral offset of the route's
# centreline, heading along it within this angle (half a lane: a car beside ego or on a merging ramp is not).
ROUTE_LATERAL_M = 1.5
ROUTE_HEADING_RAD = 0.5
# The agents whose forecast off ego's lane is the mean of their modes: vehicles, where the modes differ
# in who passes first. The mean of a pedestrian's modes is one that half crosses and stops (ego drove
# into the real one: 0.9.3's first build, test suite pedestrian_crossing 10011); cyclists ride beside ego.
MEAN_OFF_ROUTE_TYPES = (int(AgentType.VEHICLE),)


def resample_poses(poses: np.ndarray, source_dt: float, num_steps: int, dt: float) -> np.ndarray:
    """Linear resampling of timed poses (index 0 = time 0) onto another step; past the end the last pose holds.

    :param poses: [..., S+1, 3] (x, y, heading) at ``source_dt``.
    :param source_dt: [s] their step.
    :param num_steps: T, output steps after time 0.
    :param dt: [s] output step.
    :return: [..., T+1, 3].
    """
    last = poses.shape[-2] - 1
    u = np.clip(dt * np.arange(num_steps + 1) / source_dt, 0.0, last)  # [T+1] fractional source index
    lo = np.minimum(np.floor(u + 1e-9).astype(np.int64), max(last - 1, 0))
    hi = np.minimum(lo + 1, last)
    w = (u - lo)[:, None]
    src = poses.copy()
    src[..., 2] = unwrap_heading(poses[..., 2], axis=-1)
    out = src[..., lo, :] * (1.0 - w) + src[..., hi, :] * w
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def hold_reversals(poses: np.ndarray, holds: np.ndarray) -> np.ndarray:
    """Forecast poses that never fall back behind the farthest point reached along the agent's heading.

    The network's forecast of a stopping or waiting vehicle jitters by decimetres a step and often
    drifts backwards, by metres over a few seconds (towards a follower, whose TTC check then fails
    against a leader that stays put). Each step's travel is measured along that step's heading;
    wherever the distance travelled falls below its running maximum, the pose at that maximum holds.
    A forecast that only moves forward is returned unchanged.

    :param poses: [N, M, T+1, 3] world poses (x, y, heading), index 0 = present.
    :param holds: [N] bool, the agents to hold (the others are returned as they are).
    :return: [N, M, T+1, 3].
    """
    holds = np.asarray(holds, dtype=bool)
    if poses.shape[-2] < 2 or not holds.any():
        return poses
    sub = poses[holds]  # [H, M, T+1, 3]
    step = np.diff(sub[..., :2], axis=-2)  # [H, M, T, 2]
    heading = sub[..., 1:, 2]
    along = step[..., 0] * np.cos(heading) + step[..., 1] * np.sin(heading)  # [H, M, T]
    travelled = np.zeros(sub.shape[:-1])  # [H, M, T+1]
    np.cumsum(along, axis=-1, out=travelled[..., 1:])
    farthest = travelled >= np.maximum.accumulate(travelled, axis=-1)
    back = ~farthest.all(axis=-1)  # [H, M] forecasts that go back somewhere
    if not back.any():
        return poses
    source = np.maximum.accumulate(np.where(farthest[back], np.arange(travelled.shape[-1]), 0), axis=-1)  # [R, T+1]
    rows = sub[back]  # [R, T+1, 3]
    sub[back] = rows[np.arange(len(rows))[:, None], source]
    out = poses.copy()
    out[holds] = sub
    return out


def cap_speed(poses: np.ndarray, speeds: np.ndarray, dt: float) -> np.ndarray:
    """Forecast poses retimed along their own path so that they never travel faster than the present speed.

    The path is kept; only the time at which each point is reached changes: by time t the agent has
    covered min(s(t), v0 t) of it, s(t) being the forecast's own arc length. A forecast that never
    exceeds v0 t is returned unchanged; one that stands still stays still.

    :param poses: [N, T+1, 3] world poses (x, y, heading), index 0 = present, moving forward only.
    :param speeds: [N] present speeds [m/s].
    :param dt: [s] step.
    :return: [N, T+1, 3].
    """
    s = path_stations(poses)  # [N, T+1]
    target = np.minimum(s, np.maximum(speeds, 0.0)[:, None] * dt * np.arange(poses.shape[-2]))  # [N, T+1]
    out = poses.copy()
    faster = np.flatnonzero((target < s - 1e-9).any(axis=-1))  # the forecasts that ever go faster than now
    if len(faster):
        out[faster] = poses_at_stations(poses[faster], s[faster], target[faster])
        out[faster, :, 2] = wrap_angle(out[faster, :, 2])
    return out


def mode_mean(poses: np.ndarray, probabilities: np.ndarray) -> np.ndarray:
    """Probability-weighted mean of each agent's modes: one future that spreads its bets.

    :param poses: [N, M, T+1, 3] world poses (x, y, heading) of M modes.
    :param probabilities: [N, M] mode probabilities (each row sums to 1).
    :return: [N, T+1, 3]: weighted mean positions, weighted circular mean headings.
    """
    w = probabilities[..., None]  # [N, M, 1]
    xy = np.einsum("nm,nmtc->ntc", probabilities, poses[..., :2])  # [N, T+1, 2]
    heading = np.arctan2((w * np.sin(poses[..., 2])).sum(axis=1), (w * np.cos(poses[..., 2])).sum(axis=1))  # [N, T+1]
    return np.concatenate([xy, heading[..., None]], axis=-1)


def on_route_agents(scene: Scene, present: np.ndarray) -> np.ndarray:
    """Which agents drive in ego's route lane now: leaders on the route's lanes ahead, followers in ego's present lane.

    :param scene: the present scene (map, route, ego pose).
    :param present: [N, 3] the agents' present box-centre poses.
    :return: [N] bool; every agent counts as on the route where ego is not near a route lane.
    """
    try:
        centreline = scene.map.route_centerline(scene.route_roadblock_ids, scene.ego_state[:3])  # [P, 2]
    except MapError:
        return np.ones(len(present), dtype=bool)
    _, lateral, heading = project_points(centreline, present[:, :2])  # [N] each
    return (np.abs(lateral) <= ROUTE_LATERAL_M) & (np.abs(wrap_angle(present[:, 2] - heading)) <= ROUTE_HEADING_RAD)


def forecast_from_outputs(
    outputs: BeTopOutputs,
    scene: Scene,
    horizon_steps: int,
    dt: float,
    mode: str = MODE_TOP1,
    num_interactive: int = 4,
    num_joint: int = 6,
    radius: Optional[float] = None,
    no_reversing: bool = False,
    mean_off_route: bool = False,
    cap_off_route: str = CAP_NONE,
) -> AgentForecast:
    """World-frame forecast of the scene's selected agents from one BeTopNet step.

    :param outputs: the inference result for ``scene``.
    :param scene: the scene the outputs were computed on.
    :param horizon_steps: T.
    :param dt: [s] step.
    :param mode: "top1" or "joint".
    :param num_interactive: K_M for "joint".
    :param num_joint: alternative futures K for "joint".
    :param radius: [m] keep only agents within this distance of ego now (None: all).
    :param no_reversing: vehicles and cyclists never go back along their heading (:func:`hold_reversals`).
    :param mean_off_route: vehicles outside ego's route lane (:func:`on_route_agents`) get the
        probability-weighted mean of their modes (:func:`mode_mean`) as their one future instead of
        their top-1 mode; leaders, followers, pedestrians and cyclists keep the top-1.
    :param cap_off_route: which of those same vehicles never go faster than their present speed
        (:func:`cap_speed`): "none", "ahead" (box centre ahead of ego's rear axle) or "all".
    :return: the forecast (agents in feature-slot order).
    """
    _check_horizon(horizon_steps, dt)
    if mode not in MOTION_MODES:
        raise ForecastError(f"BeTop motion model mode must be one of {MOTION_MODES}, got {mode!r}")
    if cap_off_route not in CAP_MODES:
        raise ForecastError(f"cap_off_route must be one of {CAP_MODES}, got {cap_off_route!r}")
    sel = outputs.agent_index  # [N] indices into scene.agents, slots 1..N
    n = len(sel)
    if n == 0:
        return AgentForecast.empty(int(horizon_steps), dt)
    raw = outputs.raw
    traj = raw["agent_traj"][0, 1 : 1 + n].double().numpy()  # [N, M, F, 6] ego frame
    logits = raw["agent_logits"][0, 1 : 1 + n]  # [N, M]
    local = traj[..., [0, 1, 5]]  # [N, M, F, 3] x, y, heading
    world = to_global_poses(local, outputs.ego_pose)  # [N, M, F, 3]
    present = scene.agents.states[sel, -1, : AgentIndex.HEADING + 1]  # [N, 3] box centres
    m = world.shape[1]
    world = np.concatenate([np.broadcast_to(present[:, None, None], (n, m, 1, 3)), world], axis=2)  # [N, M, F+1, 3]
    world = resample_poses(world, DT, int(horizon_steps), dt)  # [N, M, T+1, 3]
    types = scene.agents.types[sel]  # [N]
    forward_only = np.isin(types, FORWARD_ONLY_TYPES) & no_reversing  # [N]
    rows = np.arange(n)
    top = logits.argmax(dim=-1).numpy()  # [N]
    single = world[rows, top]  # [N, T+1, 3] each agent's one future: its top-1 mode ...
    off = np.zeros(n, dtype=bool)
    if mean_off_route or cap_off_route != CAP_NONE:
        off = np.isin(types, MEAN_OFF_ROUTE_TYPES)  # [N] only these may get the mean or the cap: look up only them
        if off.any():
            off[off] = ~on_route_agents(scene, present[off])
    if mean_off_route and off.any():
        # ... or, off ego's lane, the mean of its modes: the top-1 of a merging or crossing vehicle
        # commits to one order of passage (it goes first where the log has it yield); a leader's
        # top-1 is kept because it catches the braking that a mean with its driving-on modes blurs
        probabilities_off = torch.softmax(logits[torch.from_numpy(off)].double(), dim=-1).numpy()  # [O, M]
        single[off] = mode_mean(world[off], probabilities_off)
    top_poses = hold_reversals(single[:, None], forward_only)[:, 0]  # [N, T+1, 3]
    capped = off.copy() if cap_off_route != CAP_NONE else np.zeros(n, dtype=bool)
    if cap_off_route == CAP_AHEAD:
        capped &= to_local_poses(present, scene.ego_state[:3])[:, 0] > 0.0  # box centre ahead of the rear axle
    speed_of = np.zeros(n)  # [N] present speeds, needed only for the capped agents
    if capped.any():
        speed_of[capped] = np.hypot(*scene.agents.states[sel[capped], -1, AgentIndex.VX : AgentIndex.VY + 1].T)
        top_poses[capped] = cap_speed(top_poses[capped], speed_of[capped], dt)
    probabilities = None
    if mode == MODE_TOP1:
        poses = top_poses
    else:
        # Interactive agents come from the decoded slots: the others' modes are one constant-velocity future.
        agent_valid = raw["agent_valid"] & raw.get("agent_decoded", raw["agent_valid"])  # [1, A]
        index, valid = select_interactive_agents(raw["topo_agent_logits"][:, 0], agent_valid, num_interactive)  # [1, K_M]
        inter_logits = raw["agent_logits"].gather(1, index[..., None].expand(-1, -1, m))  # [1, K_M, M]
        joint = recombine_joint(inter_logits, valid, num_joint)
        k = num_joint
        outcome_ok = joint.valid[0].numpy()  # [K]
        prob = np.where(outcome_ok, joint.prob[0].double().numpy(), 0.0)
        prob = prob / max(prob.sum(), 1e-12)  # [K]
        poses = np.repeat(top_poses[:, None], k, axis=1)  # [N, K, T+1, 3]
        inter = valid[0].numpy()  # [K_M]
        rows_i = index[0].numpy()[inter] - 1  # [K_v] interactive agents' rows (slot 1 = row 0)
        modes = joint.modes[0].numpy()[:, inter].T  # [K_v, K] mode of each agent in each outcome
        chosen = hold_reversals(world[rows_i[:, None], modes], forward_only[rows_i])  # [K_v, K, T+1, 3]
        for r in np.flatnonzero(capped[rows_i]):  # each outcome of a capped agent is capped as its one future is
            chosen[r] = cap_speed(chosen[r], np.full(k, speed_of[rows_i[r]]), dt)
        poses[rows_i] = np.where(outcome_ok[None, :, None, None], chosen, top_poses[rows_i][:, None])
        probabilities = np.broadcast_to(prob[None], (n, k)).copy()
    keep = np.ones(n, dtype=bool)
    if radius is not None:
        keep = np.linalg.norm(present[:, :2] - scene.ego_state[:2], axis=-1) <= radius
    if not keep.any():
        return AgentForecast.empty(int(horizon_steps), dt)
    agents = scene.agents
    return AgentForecast(
        agents.ids[sel[keep]],
        types[keep],
        agents.sizes[sel[keep]],
        poses[keep],
        np.ones((int(keep.sum()), int(horizon_steps) + 1), dtype=bool),
        dt,
        probabilities=None if probabilities is None else probabilities[keep],
    )
