"""Open-loop validation metrics: minADE / minFDE / miss rate of multi-modal trajectories, and
accuracy / ROC-AUC of topology logits.

Definitions (over K modes, T steps, positions only):

- ADE_k = mean over the target's valid steps of ||pred_k(t) - target(t)||; minADE = min_k ADE_k,
  defined where the target has at least one valid step.
- FDE_k = ||pred_k(t_f) - target(t_f)|| at the evaluation step t_f (default the last, 8 s);
  minFDE = min_k FDE_k, defined where the target is valid at t_f.
- top-1 variants (``ego_top1_ADE`` ..., ``agent_top1_ADE`` ...) score only the plan / mode with
  the highest score (what a planner or a motion model that keeps one mode uses).
- ``ego_top1_trunk_minADE`` / ``_minFDE`` / ``_miss_rate``: the best of the M_J plans that share
  the top-ranked trunk (trunk score = logsumexp of its plans' scores: log p(m) when the scores
  are plan log-probabilities). Between ``ego_minADE`` and ``ego_top1_ADE``, it splits the top-1
  gap into the trunk choice and the branch choice.
- miss = minFDE > threshold (2 m by default), defined where minFDE is (a sample is a miss when
  no mode ends within the threshold of the truth at 8 s).
- mode spread = mean distance of the K modes' positions at one time from their mean, a collapse
  detector (0 when every mode is the same trajectory): ``ego_spread_3s`` over the 36 plans at the
  trunk's end (t_b = 3 s: the spread of the trunks), ``agent_spread_8s`` over each observed agent's
  M modes at 8 s (the last step).
- topology accuracy = share of valid pairs with (logit > 0) == label; AUC = ROC-AUC of the
  logits against the labels (Mann-Whitney statistic, ties counted half), NaN with one class.

Everything is numpy over a leading batch axis; :class:`MetricAccumulator` sums per-sample values
over batches so an epoch's mean is exact, not a mean of batch means.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, cast

import numpy as np
from scipy.special import logsumexp
from scipy.stats import rankdata

MISS_THRESHOLD_M = 2.0  # [m] miss if no mode ends within this of the truth
DT_S = 0.1  # [s] step of trajectories
EGO_SPREAD_TIME_S = 3.0  # [s] the trunks' end, t_b: plans differ there only where the trunks do


def mode_spread(preds: np.ndarray, step: int) -> np.ndarray:
    """:param preds: [N, K, T, 2] K modes of N samples. :param step: time index (negative from the end).
    :return: [N] mean distance of the K positions at ``step`` from their mean [m]."""
    at = np.asarray(preds, dtype=np.float64)[:, :, step]  # [N, K, 2]
    return np.linalg.norm(at - at.mean(axis=1, keepdims=True), axis=-1).mean(axis=1)


@dataclass(frozen=True)
class TrajectoryErrors:
    """Per-sample errors of the best mode.

    :param min_ade: [N] minADE (NaN where undefined).
    :param min_fde: [N] minFDE at the evaluation step (NaN where undefined).
    :param miss: [N] bool, minFDE > threshold (False where undefined).
    :param ade_valid: [N] bool, minADE defined.
    :param fde_valid: [N] bool, minFDE / miss defined.
    """

    min_ade: np.ndarray
    min_fde: np.ndarray
    miss: np.ndarray
    ade_valid: np.ndarray
    fde_valid: np.ndarray


def trajectory_errors(
    pred: np.ndarray,
    target: np.ndarray,
    mask: np.ndarray,
    fde_step: int = -1,
    miss_threshold: float = MISS_THRESHOLD_M,
) -> TrajectoryErrors:
    """minADE / minFDE / miss of multi-modal predictions.

    :param pred: [N, K, T, >=2] predicted trajectories (only x, y are used).
    :param target: [N, T, >=2] ground truth.
    :param mask: [N, T] bool, ground truth valid.
    :param fde_step: the evaluation step index (negative counts from the end).
    :param miss_threshold: [m] miss distance.
    :return: per-sample errors.
    """
    pred = np.asarray(pred, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if pred.ndim != 4 or target.ndim != 3 or mask.ndim != 2:
        raise ValueError(f"pred must be [N, K, T, 2], target [N, T, 2], mask [N, T]; got {pred.shape}, {target.shape}, {mask.shape}")
    n, _, t = pred.shape[:3]
    if target.shape[:2] != (n, t) or mask.shape != (n, t):
        raise ValueError(f"pred {pred.shape}, target {target.shape} and mask {mask.shape} disagree on [N, T]")
    dist = np.linalg.norm(pred[..., :2] - target[:, None, :, :2], axis=-1)  # [N, K, T]
    count = mask.sum(-1)  # [N]
    ade_valid = count > 0
    ade = (dist * mask[:, None, :]).sum(-1) / np.maximum(count, 1)[:, None]  # [N, K]
    min_ade = np.where(ade_valid, ade.min(-1), np.nan)  # [N]
    fde_valid = mask[:, fde_step]  # [N]
    min_fde = np.where(fde_valid, dist[:, :, fde_step].min(-1), np.nan)  # [N]
    miss = fde_valid & (np.nan_to_num(min_fde, nan=0.0) > miss_threshold)
    return TrajectoryErrors(min_ade, min_fde, miss, ade_valid, fde_valid)


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """ROC-AUC (probability a random positive scores above a random negative; ties count half).

    :param scores: [N] scores (logits or probabilities).
    :param labels: [N] in {0, 1}.
    :return: AUC, NaN when only one class is present.
    """
    scores = np.asarray(scores, dtype=np.float64).ravel()
    labels = np.asarray(labels).ravel() > 0.5
    n_pos = int(labels.sum())
    n_neg = labels.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(scores)  # average ranks: ties count half
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def topology_accuracy(logits: np.ndarray, labels: np.ndarray) -> float:
    """:param logits: [N] logits. :param labels: [N] in {0, 1}. :return: share with (logit > 0) == label (NaN if empty)."""
    logits = np.asarray(logits, dtype=np.float64).ravel()
    labels = np.asarray(labels).ravel() > 0.5
    if logits.size == 0:
        return float("nan")
    return float(((logits > 0.0) == labels).mean())


@dataclass(frozen=True)
class PredictionBatch:
    """What the metrics need from one batch of model outputs and targets (numpy).

    :param ego_plans: [B, K, T, 2] ego plan positions (all K plans).
    :param ego_target: [B, T, 2] ego's expert future.
    :param ego_target_mask: [B, T] bool.
    :param ego_plan_scores: [B, K] plan scores (higher = preferred) for top-1 errors, or None.
    :param ego_num_branches: M_J, plans k = m * M_J + j share trunk m (for the trunk-choice errors
        with ``ego_plan_scores``), or None.
    :param agent_preds: [B, A, M, T, 2] predictions of the other agents, or None.
    :param agent_target: [B, A, T, 2] their futures, or None.
    :param agent_target_mask: [B, A, T] bool (False for empty slots), or None.
    :param agent_scores: [B, A, M] mode scores of the agents (higher = preferred) for top-1 errors, or None.
    :param topo_logits: [B, ...] topology logits, or None.
    :param topo_labels: same shape, in {0, 1}, or None.
    :param topo_mask: same shape, bool, pairs that count, or None.
    """

    ego_plans: np.ndarray
    ego_target: np.ndarray
    ego_target_mask: np.ndarray
    ego_plan_scores: Optional[np.ndarray] = None
    ego_num_branches: Optional[int] = None
    agent_preds: Optional[np.ndarray] = None
    agent_target: Optional[np.ndarray] = None
    agent_target_mask: Optional[np.ndarray] = None
    agent_scores: Optional[np.ndarray] = None
    topo_logits: Optional[np.ndarray] = None
    topo_labels: Optional[np.ndarray] = None
    topo_mask: Optional[np.ndarray] = None


class MetricAccumulator:
    """Sums per-sample metrics over batches; :meth:`compute` gives exact means over all samples.

    :param fde_step: evaluation step of FDE / miss (negative counts from the end).
    :param miss_threshold: [m] miss distance.
    """

    def __init__(self, fde_step: int = -1, miss_threshold: float = MISS_THRESHOLD_M) -> None:
        self.fde_step = int(fde_step)
        self.miss_threshold = float(miss_threshold)
        self._sums: Dict[str, float] = {}
        self._counts: Dict[str, int] = {}
        self._topo_logits: List[np.ndarray] = []
        self._topo_labels: List[np.ndarray] = []

    def _add(self, name: str, values: np.ndarray, valid: np.ndarray) -> None:
        self._sums[name] = self._sums.get(name, 0.0) + float(np.asarray(values, dtype=np.float64)[valid].sum())
        self._counts[name] = self._counts.get(name, 0) + int(np.count_nonzero(valid))

    def _add_errors(self, prefix: str, err: TrajectoryErrors, top1: bool = False) -> None:
        ade, fde = ("top1_ADE", "top1_FDE") if top1 else ("minADE", "minFDE")
        self._add(f"{prefix}_{ade}", err.min_ade, err.ade_valid)
        self._add(f"{prefix}_{fde}", err.min_fde, err.fde_valid)
        self._add(f"{prefix}_{'top1_' if top1 else ''}miss_rate", err.miss.astype(np.float64), err.fde_valid)

    def update(self, batch: PredictionBatch) -> None:
        """:param batch: one batch of predictions and targets."""
        ego = trajectory_errors(batch.ego_plans, batch.ego_target, batch.ego_target_mask, self.fde_step, self.miss_threshold)
        self._add_errors("ego", ego)
        plans = np.asarray(batch.ego_plans)
        ego_step = min(int(round(EGO_SPREAD_TIME_S / DT_S)), plans.shape[2]) - 1
        self._add("ego_spread_3s", mode_spread(plans, ego_step), np.ones(len(plans), dtype=bool))
        if batch.ego_plan_scores is not None:
            scores = np.asarray(batch.ego_plan_scores)  # [B, K]
            best = np.argmax(scores, axis=-1)  # [B]
            chosen = plans[np.arange(len(plans)), best][:, None]  # [B, 1, T, 2]
            top1 = trajectory_errors(chosen, batch.ego_target, batch.ego_target_mask, self.fde_step, self.miss_threshold)
            self._add_errors("ego", top1, top1=True)
            if batch.ego_num_branches is not None:
                self._add_trunk_choice(plans, scores, int(batch.ego_num_branches), batch)
        if batch.agent_preds is not None:
            b, a, m, t = np.shape(batch.agent_preds)[:4]
            preds = np.asarray(batch.agent_preds).reshape(b * a, m, t, -1)  # one row per agent slot
            target = np.asarray(batch.agent_target).reshape(b * a, t, -1)
            target_mask = np.asarray(batch.agent_target_mask, dtype=bool).reshape(b * a, t)
            err = trajectory_errors(preds, target, target_mask, self.fde_step, self.miss_threshold)
            self._add_errors("agent", err)
            if batch.agent_scores is not None:
                best = np.argmax(np.asarray(batch.agent_scores).reshape(b * a, m), axis=-1)
                chosen = preds[np.arange(b * a), best][:, None]  # [B*A, 1, T, 2]
                top1 = trajectory_errors(chosen, target, target_mask, self.fde_step, self.miss_threshold)
                self._add_errors("agent", top1, top1=True)
            # cast: a reduction of the 2-d mask is an array
            self._add("agent_spread_8s", mode_spread(preds, -1), cast(np.ndarray, target_mask.any(-1)))
        if batch.topo_logits is not None:
            logits = np.asarray(batch.topo_logits, dtype=np.float64)
            labels = np.asarray(batch.topo_labels, dtype=np.float64)
            if labels.shape != logits.shape:
                raise ValueError(f"topology labels {labels.shape} do not match logits {logits.shape}")
            mask = np.ones(logits.shape, bool) if batch.topo_mask is None else np.asarray(batch.topo_mask, dtype=bool)
            self._topo_logits.append(logits[mask])
            self._topo_labels.append(labels[mask])

    def _add_trunk_choice(self, plans: np.ndarray, scores: np.ndarray, num_branches: int, batch: PredictionBatch) -> None:
        b, k = scores.shape
        if num_branches < 1 or k % num_branches:
            raise ValueError(f"{k} plans do not split into trunks of ego_num_branches={num_branches}")
        trunk_scores = logsumexp(scores.reshape(b, k // num_branches, num_branches), axis=-1)  # [B, M]
        trunk = np.argmax(trunk_scores, axis=-1)  # [B]
        shape = (b, k // num_branches, num_branches) + plans.shape[2:]
        branches = plans.reshape(shape)[np.arange(b), trunk]  # [B, M_J, T, 2]
        err = trajectory_errors(branches, batch.ego_target, batch.ego_target_mask, self.fde_step, self.miss_threshold)
        self._add_errors("ego_top1_trunk", err)

    def compute(self) -> Dict[str, float]:
        """:return: metric name -> mean (NaN where nothing was counted); topo_accuracy / topo_auc if given."""
        out = {k: (self._sums[k] / self._counts[k] if self._counts[k] else float("nan")) for k in self._sums}
        if self._topo_logits:
            logits = np.concatenate(self._topo_logits)
            labels = np.concatenate(self._topo_labels)
            out["topo_accuracy"] = topology_accuracy(logits, labels)
            out["topo_auc"] = roc_auc(logits, labels)
        return out

    def state(self) -> Dict[str, object]:
        """:return: the accumulated sums, counts and topology scores (picklable; see :meth:`merge`)."""
        return {
            "sums": dict(self._sums),
            "counts": dict(self._counts),
            "topo_logits": list(self._topo_logits),
            "topo_labels": list(self._topo_labels),
        }

    def merge(self, state: Mapping[str, Any]) -> None:
        """Add another accumulator's :meth:`state` (another rank's share of a validation epoch).

        :param state: what :meth:`state` returned there.
        """
        for name, value in dict(state["sums"]).items():
            self._sums[name] = self._sums.get(name, 0.0) + float(value)
        for name, value in dict(state["counts"]).items():
            self._counts[name] = self._counts.get(name, 0) + int(value)
        self._topo_logits.extend(state["topo_logits"])
        self._topo_labels.extend(state["topo_labels"])

    def reset(self) -> None:
        """Forget everything accumulated."""
        self._sums.clear()
        self._counts.clear()
        self._topo_logits.clear()
        self._topo_labels.clear()


def constant_velocity_positions(velocity: np.ndarray, num_steps: int, dt: float = DT_S) -> np.ndarray:
    """Constant-velocity rollout from the origin (the baseline the trained model must beat).

    :param velocity: [N, 2] present velocity in the sample frame.
    :param num_steps: future steps.
    :param dt: [s] step.
    :return: [N, 1, num_steps, 2] positions (one mode).
    """
    times = dt * np.arange(1, num_steps + 1)  # [T]
    return np.asarray(velocity, dtype=np.float64)[:, None, None, :] * times[None, None, :, None]
