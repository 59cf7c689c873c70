"""``time_to_collision_within_bound``: nuPlan's constant-velocity time-to-collision check.

Source: ``nuplan/planning/metrics/evaluation_metrics/common/time_to_collision_within_bound.py``
(``extract_tracks_info_excluding_collided_tracks``, ``_get_relevant_tracks``,
``_compute_time_to_collision_at_timestamp``, ``compute_time_to_collision``) with
``high_level/time_to_collision_within_bound_statistics.yaml`` (step 0.1 s, horizon 3 s,
``least_min_ttc`` 0.95 s) and ``is_agent_ahead`` / ``is_agent_behind`` from
``nuplan/planning/simulation/observation/idm/utils.py``.

Per sample:

- TTC is 0 at the sample of an at-fault collision;
- tracks considered: not collided so far (including at this sample), and either ahead (within
  30 deg of ego's heading seen from the rear axle) or, when ego's corners are not in common or
  connected lanes or its rear axle is in an intersection, anything not behind (> 150 deg);
- ego stopped (speed <= 5e-3 m/s) or no tracks: TTC stays infinite;
- a track is relevant when its box, stretched along its heading over the 3 s horizon, overlaps
  ego's stretched box; ego (box centre) and relevant tracks are moved at constant speed along
  their headings in 0.1 s steps (``np.arange(0.1, 3.0, 0.1)``, so up to 2.9 s) and TTC is the
  first step at which any projected pair intersects.

The score is 1 when every sample's TTC exceeds 0.95 s, else 0. Everything is batched: candidate
(sample, track) pairs, then projected boxes of the relevant pairs at all steps at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from betop_planner.metrics.samples import AgentSamples, EgoSamples, boxes_intersect, relative_angle

AHEAD_ANGLE_DEG = 30.0
BEHIND_ANGLE_DEG = 150.0
EGO_STOPPED_SPEED = 5e-3  # [m/s] compute_time_to_collision's default


@dataclass(frozen=True)
class TTCConfig:
    """:param time_step_size: [s] projection step. :param time_horizon: [s] horizon. :param least_min_ttc: [s] bound."""

    time_step_size: float = 0.1
    time_horizon: float = 3.0
    least_min_ttc: float = 0.95


def time_to_collision(
    ego: EgoSamples,
    agents: AgentSamples,
    in_common_or_connected: np.ndarray,
    rear_axle_in_intersection: np.ndarray,
    collision_samples: np.ndarray,
    at_fault_samples: np.ndarray,
    config: TTCConfig = TTCConfig(),
) -> np.ndarray:
    """TTC at each sample.

    :param ego: ego samples.
    :param agents: track samples.
    :param in_common_or_connected: [S] lane-change metric's mask.
    :param rear_axle_in_intersection: [S] ego rear axle inside an intersection.
    :param collision_samples: [N] sample of each track's collision, or a value >= S when none.
    :param at_fault_samples: sample indices of at-fault collisions.
    :param config: step, horizon, bound.
    :return: [S] TTC [s], inf when none is found.
    """
    num_samples = ego.num_samples
    ttc = np.full(num_samples, np.inf)
    steps = np.arange(config.time_step_size, config.time_horizon, config.time_step_size)  # [K]
    k_scale = np.arange(1, len(steps) + 1, dtype=np.float64)  # [K] displacement multiples
    half_span = (config.time_horizon / config.time_step_size) / 2.0
    span = config.time_horizon / config.time_step_size

    t_idx = np.arange(num_samples)
    not_collided = t_idx[None, :] < np.asarray(collision_samples)[:, None]  # [N, S]
    angle = relative_angle(ego.rear_axle[None], agents.poses[..., :2])  # [N, S]
    with np.errstate(invalid="ignore"):
        ahead = angle < np.deg2rad(AHEAD_ANGLE_DEG)
        behind = angle > np.deg2rad(BEHIND_ANGLE_DEG)
    wide = (~np.asarray(in_common_or_connected, dtype=bool)) | np.asarray(rear_axle_in_intersection, dtype=bool)
    considered = agents.valid & not_collided & (ahead | (wide[None, :] & ~behind))  # [N, S]
    considered &= (ego.speed > EGO_STOPPED_SPEED)[None, :]

    n_idx, s_idx = np.nonzero(considered)  # candidate pairs [P]
    if len(n_idx):
        ego_pose = ego.center[s_idx]  # [P, 3]
        ego_d = np.stack([np.cos(ego_pose[:, 2]), np.sin(ego_pose[:, 2])], -1) * (ego.speed[s_idx] * config.time_step_size)[:, None]
        tr_pose = agents.poses[n_idx, s_idx]  # [P, 3]
        tr_d = np.stack([np.cos(tr_pose[:, 2]), np.sin(tr_pose[:, 2])], -1) * (agents.speed[n_idx, s_idx] * config.time_step_size)[:, None]
        length = agents.sizes[n_idx, 0]
        width = agents.sizes[n_idx, 1]
        ego_long = ego_pose.copy()
        ego_long[:, :2] += half_span * ego_d
        tr_long = tr_pose.copy()
        tr_long[:, :2] += half_span * tr_d
        relevant = boxes_intersect(
            ego_long,
            ego.length + np.hypot(*(span * ego_d).T),
            ego.width,
            tr_long,
            length + np.hypot(*(span * tr_d).T),
            width,
        )  # [P]
        r = np.nonzero(relevant)[0]
        if len(r):
            ego_proj = np.repeat(ego_pose[r, None], len(steps), 1)  # [R, K, 3]
            ego_proj[..., :2] += k_scale[None, :, None] * ego_d[r, None]
            tr_proj = np.repeat(tr_pose[r, None], len(steps), 1)
            tr_proj[..., :2] += k_scale[None, :, None] * tr_d[r, None]
            hit = boxes_intersect(ego_proj, ego.length, ego.width, tr_proj, length[r, None], width[r, None])  # [R, K]
            has_hit = hit.any(axis=1)
            first = np.argmax(hit, axis=1)
            pair_ttc = np.where(has_hit, steps[first], np.inf)  # [R]
            np.minimum.at(ttc, s_idx[r], pair_ttc)
    at_fault = np.asarray(at_fault_samples, dtype=np.int64)
    ttc[at_fault[(at_fault >= 0) & (at_fault < num_samples)]] = 0.0
    return ttc


def ttc_score(ttc: np.ndarray, config: TTCConfig = TTCConfig()) -> float:
    """:param ttc: [S] TTC per sample. :param config: bound. :return: 1.0 if every TTC exceeds the bound, else 0.0."""
    return float(np.all(config.least_min_ttc < ttc))
