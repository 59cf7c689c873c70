"""What one BeTop step saw and decided, in the world frame (for renders, tests and reports)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from betop_planner.common.geometry import to_global_poses
from betop_planner.planners.betop.candidates import POSE
from betop_planner.planners.betop.inference import BeTopOutputs
from betop_planner.planners.plan_sources import SOURCE_SAFETY_BRAKE


@dataclass(frozen=True)
class BeTopStep:
    """One step's candidates, scores, choice and the network's view of the agents.

    :param plans_xy: [K, T, 2] rear-axle positions of every candidate (contingency selection: the
        network's plans first, then the braked paths, then the centreline candidates).
    :param confidence: [K] confidence term of each candidate.
    :param cost: [K] short-term cost C_k (contingency selection; NaN in "pdm" selection).
    :param scores: [K] final ranking score (-inf for plans not considered in "pdm" selection).
    :param chosen: index of the output plan (-1 when braking).
    :param predictions: [N, M, T, 2] agents' predicted box centres (feature slots 1..N).
    :param prediction_probs: [N, M] their mode probabilities.
    :param prediction_agent_index: [N] indices into ``scene.agents``.
    :param topology_scores: [N] ego -> agent topology probability (max over ego's modes).
    :param fallback: why the step braked ("" when it did not).
    :param source: where the output plan came from (one of ``plan_sources.PLAN_SOURCES``).
    """

    plans_xy: np.ndarray
    confidence: np.ndarray
    cost: np.ndarray
    scores: np.ndarray
    chosen: int
    predictions: np.ndarray
    prediction_probs: np.ndarray
    prediction_agent_index: np.ndarray
    topology_scores: np.ndarray
    fallback: str = ""
    source: str = ""


def step_record(
    out: BeTopOutputs,
    world: np.ndarray,
    confidence: np.ndarray,
    cost: np.ndarray,
    scores: np.ndarray,
    chosen: int,
    fallback: str,
    source: str = SOURCE_SAFETY_BRAKE,
) -> BeTopStep:
    """:param out: the step's network outputs. :param world: [K, T, 3] candidates, world frame.
    :param confidence: [K]. :param cost: [K]. :param scores: [K]. :param chosen: the output's index
    (-1: braked). :param fallback: why it braked. :param source: where the output came from.
    :return: the record, with the network's agent predictions and topology."""
    raw = out.raw
    n = len(out.agent_index)
    traj = raw["agent_traj"][0, 1 : 1 + n].double().numpy()  # [N, M, T, 6]
    pred = to_global_poses(traj[..., POSE], out.ego_pose)[..., :2] if n else np.zeros((0,) + traj.shape[1:3] + (2,))
    probs = torch.softmax(raw["agent_logits"][0, 1 : 1 + n].double(), -1).numpy()
    topo = torch.sigmoid(raw["topo_agent_logits"][0, 0].double()).amax(0)[1 : 1 + n].numpy()  # [N]
    return BeTopStep(
        plans_xy=world[..., :2],
        confidence=confidence,
        cost=cost,
        scores=scores,
        chosen=int(chosen),
        predictions=pred,
        prediction_probs=probs,
        prediction_agent_index=out.agent_index.copy(),
        topology_scores=topo,
        fallback=fallback,
        source=source,
    )


def non_finite_record(out: BeTopOutputs, reason: str) -> BeTopStep:
    """:return: the record of a step whose network output was not finite (nothing of it is shown)."""
    nan = np.full(out.raw["plan"].shape[1], np.nan)
    return BeTopStep(
        np.zeros((0, 0, 2)),
        nan,
        nan,
        nan,
        -1,
        np.zeros((0, 0, 0, 2)),
        np.zeros((0, 0)),
        out.agent_index.copy(),
        np.zeros(0),
        reason,
        SOURCE_SAFETY_BRAKE,
    )
