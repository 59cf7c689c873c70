"""nuPlan's open-loop score (OLS) of one run.

Sources: ``nuplan/planning/metrics/evaluation_metrics/common/planner_expert_average_l2_error_within_bound.py``
(sampling and errors), ``planner_expert_final_l2_error_within_bound.py``,
``planner_expert_{average,final}_heading_error_within_bound.py``, ``planner_miss_rate_within_bound.py``,
``evaluation_metrics/base/metric_base.py`` (``_construct_open_loop_metric_results``),
``utils/expert_comparisons.py``, the configs under
``script/config/common/simulation_metric/{low,high}_level/planner_*`` (horizons [3, 5, 8] s at
1 Hz; thresholds ADE 8 m, FDE 8 m, AHE 0.8 rad, FHE 0.8 rad; miss if the max displacement
exceeds [6, 8, 16] m; miss rate <= 0.3) and
``script/config/simulation/metric_aggregator/open_loop_boxes_weighted_average.yaml``.

Every 10th planner call (1 Hz, frames ``0, 10, ..., 140`` of a 149-call run), the plan is
sampled at the expert's 1 Hz times up to 8 s ahead and compared, centre to centre, with the
expert (beyond the scenario the log's future is used). For horizon ``h``: ADE = mean of the first
``h`` errors, FDE the ``h``-th, likewise for the heading error; the max of the first ``h``
errors decides a miss. Each error metric scores ``max(0, 1 - mean over horizons and frames /
threshold)``; the miss-rate metric is 1 when every horizon's miss rate is <= 0.3. OLS =
``miss_rate * (ADE + 2 AHE + FDE + 2 FHE) / 6``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple

import numpy as np

from betop_planner.common.geometry import wrap_angle
from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA, rear_axle_to_center
from betop_planner.history import SimulationHistory
from betop_planner.metrics.closed_loop import weighted_score
from betop_planner.metrics.samples import MetricInputError, num_metric_samples
from betop_planner.trajectory import Trajectory

OPEN_LOOP_MULTIPLIERS: Tuple[str, ...] = ("planner_miss_rate_within_bound",)
OPEN_LOOP_WEIGHTS: Dict[str, float] = {
    "planner_expert_average_l2_error_within_bound": 1.0,
    "planner_expert_average_heading_error_within_bound": 2.0,
    "planner_expert_final_l2_error_within_bound": 1.0,
    "planner_expert_final_heading_error_within_bound": 2.0,
}


@dataclass(frozen=True)
class OpenLoopConfig:
    """nuPlan's open-loop settings.

    :param comparison_horizon: [s] horizons.
    :param comparison_frequency: [Hz] sampling of frames and of comparison points.
    :param max_average_l2_error_threshold: [m].
    :param max_final_l2_error_threshold: [m].
    :param max_average_heading_error_threshold: [rad].
    :param max_final_heading_error_threshold: [rad].
    :param max_displacement_threshold: [m] per horizon, for the miss rate.
    :param max_miss_rate_threshold: tolerated miss rate.
    """

    comparison_horizon: Tuple[int, ...] = (3, 5, 8)
    comparison_frequency: int = 1
    max_average_l2_error_threshold: float = 8.0
    max_final_l2_error_threshold: float = 8.0
    max_average_heading_error_threshold: float = 0.8
    max_final_heading_error_threshold: float = 0.8
    max_displacement_threshold: Tuple[float, ...] = (6.0, 8.0, 16.0)
    max_miss_rate_threshold: float = 0.3


def _interp_poses(traj: Trajectory, times_s: np.ndarray) -> np.ndarray:
    """Rear-axle poses of a trajectory at given times (linear, headings on the circle). :return: [Q, 3]."""
    s = traj.states
    u = np.clip((np.asarray(times_s) - traj.start_time_s) / traj.dt, 0.0, len(s) - 1)
    i = np.minimum(np.floor(u).astype(np.int64), len(s) - 2)
    w = (u - i)[:, None]
    a, b = s[i][:, :3], s[i + 1][:, :3]
    out = a * (1.0 - w) + b * w
    out[:, 2] = a[:, 2] + w[:, 0] * wrap_angle(b[:, 2] - a[:, 2])
    return out


def _interp_expert(times_s: np.ndarray, poses: np.ndarray, query_s: float) -> np.ndarray:
    """Expert rear-axle pose at a time between its samples. :return: [3]."""
    j = int(np.clip(np.searchsorted(times_s, query_s) - 1, 0, len(times_s) - 2))
    w = (query_s - times_s[j]) / (times_s[j + 1] - times_s[j])
    out = poses[j] * (1.0 - w) + poses[j + 1] * w
    out[2] = poses[j, 2] + w * wrap_angle(poses[j + 1, 2] - poses[j, 2])
    return out


def open_loop_errors(history: SimulationHistory, config: OpenLoopConfig = OpenLoopConfig()) -> Dict[str, np.ndarray]:
    """Displacement and heading errors at the sampled frames.

    :param history: an open-loop run.
    :param config: horizons and sampling.
    :return: ``ade``, ``fde``, ``max_de``, ``ahe``, ``fhe``: [H, F] arrays (horizons x frames).
    """
    log = history.log
    num = num_metric_samples(history)
    if not history.trajectories:
        raise MetricInputError(f"scenario '{log.scenario_id}': open-loop metrics need the planner's trajectories")
    step = int(round(1.0 / log.dt)) // config.comparison_frequency
    frames = np.arange(0, num, step)  # [F] sampled planner calls
    h_max = max(config.comparison_horizon)
    n_future = h_max // config.comparison_frequency
    # expert 1 Hz states over the scenario, then the log's future after the last sampled frame
    scen_idx = np.arange(0, log.num_iterations, step)
    fut_idx = frames[-1] + step * np.arange(1, n_future + 1)
    exp_iter = np.concatenate([scen_idx, fut_idx])  # [E] iterations
    log_idx = log.num_history + exp_iter
    if log_idx[-1] >= log.num_steps:
        raise MetricInputError(f"scenario '{log.scenario_id}': the log ends at step {log.num_steps - 1}, the expert is needed until {log_idx[-1]}")
    exp_rear = log.ego[log_idx][:, [EgoIndex.X, EgoIndex.Y, EgoIndex.HEADING]]
    exp_center = rear_axle_to_center(exp_rear, PACIFICA)
    exp_t = exp_iter * log.dt  # [E]

    num_h, num_f = len(config.comparison_horizon), len(frames)
    res = {k: np.zeros((num_h, num_f)) for k in ("ade", "fde", "max_de", "ahe", "fhe")}
    for f, frame in enumerate(frames):
        traj = history.trajectories[int(frame)]
        end_s = traj.start_time_s + traj.duration_s
        times = exp_t[f : f + n_future + 1]
        times = times[times <= end_s + 1e-9]
        plan = _interp_poses(traj, times)
        if len(plan) < n_future + 1:
            # plan shorter than the horizon: its last state is compared with the expert at the plan's end
            plan = np.concatenate([plan, traj.states[-1:, :3]])
            expert = np.concatenate([exp_center[f + 1 : f + n_future], rear_axle_to_center(_interp_expert(exp_t, exp_rear, end_s), PACIFICA)[None]])
        else:
            expert = exp_center[f + 1 : f + n_future + 1]
        plan_c = rear_axle_to_center(plan, PACIFICA)[1:]  # [<=8, 3]
        m = min(len(plan_c), len(expert))
        if m < n_future:
            raise MetricInputError(
                f"scenario '{log.scenario_id}': the plan at iteration {int(frame)} covers {traj.duration_s:.2f} s, {h_max} s are compared"
            )
        disp = np.hypot(*(plan_c[:m, :2] - expert[:m, :2]).T)
        head = np.abs(wrap_angle(plan_c[:m, 2] - expert[:m, 2]))
        for h_i, horizon in enumerate(config.comparison_horizon):
            k = horizon // config.comparison_frequency
            res["ade"][h_i, f] = disp[:k].mean()
            res["max_de"][h_i, f] = disp[:k].max()
            res["fde"][h_i, f] = disp[k - 1]
            res["ahe"][h_i, f] = head[:k].mean()
            res["fhe"][h_i, f] = head[k - 1]
    return res


def open_loop_metrics(history: SimulationHistory, config: OpenLoopConfig = OpenLoopConfig()) -> Dict[str, float]:
    """nuPlan's OLS sub-scores and ``score`` of one run.

    :param history: an open-loop run (ego = expert, trajectories = the planner's plans).
    :param config: horizons and thresholds.
    :return: metric name -> score, plus ``score``.
    """
    err = open_loop_errors(history, config)
    miss_rates = np.array([np.mean(err["max_de"][i] > config.max_displacement_threshold[i]) for i in range(len(config.comparison_horizon))])
    out: Dict[str, float] = {
        "planner_expert_average_l2_error_within_bound": max(0.0, 1.0 - err["ade"].mean() / config.max_average_l2_error_threshold),
        "planner_expert_final_l2_error_within_bound": max(0.0, 1.0 - err["fde"].mean() / config.max_final_l2_error_threshold),
        "planner_expert_average_heading_error_within_bound": max(0.0, 1.0 - err["ahe"].mean() / config.max_average_heading_error_threshold),
        "planner_expert_final_heading_error_within_bound": max(0.0, 1.0 - err["fhe"].mean() / config.max_final_heading_error_threshold),
        "planner_miss_rate_within_bound": float(np.all(miss_rates <= config.max_miss_rate_threshold)),
    }
    out = {k: float(v) for k, v in out.items()}
    out["score"] = weighted_score(out, OPEN_LOOP_MULTIPLIERS, OPEN_LOOP_WEIGHTS)
    return out
