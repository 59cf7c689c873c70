"""Stand-ins for the training-pipeline tests: a fake log source, a fake sample builder, a tiny model.

They follow the feature spec's key names with small sizes so the cache / trainer / checkpoint
tests do not depend on the real generator, feature builder or BeTopNet.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Dict, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from betop_planner.training.metrics import PredictionBatch

A, H, FUT, P, Q = 4, 3, 8, 5, 4  # agents, history, future, polylines, points
DT = 0.1


@dataclass(frozen=True)
class FakeLog:
    """What the cache needs from a ScenarioLog: an id and an iteration count."""

    scenario_id: str
    seed: int
    num_iterations: int = 30


def fake_log_factory(scenario_type: str, seed: int) -> FakeLog:
    """(type, seed) -> FakeLog; the type 'broken' fails like a generator bug."""
    if scenario_type == "broken":
        raise ValueError(f"cannot generate scenario {scenario_type}/{seed}")
    return FakeLog(f"{scenario_type}/{seed:04d}", seed)


@dataclass(frozen=True)
class FakeBuilder:
    """Spec-like sample: ego drives along x at speed v with acceleration acc; trailing slots are padding.

    :param fail_iterations: iterations whose build raises (to test failure accounting).
    """

    fail_iterations: Tuple[int, ...] = ()

    def __call__(self, log: FakeLog, iteration: int) -> Dict[str, np.ndarray]:
        if iteration in self.fail_iterations:
            raise RuntimeError(f"no lane near ego at iteration {iteration}")
        rng = np.random.default_rng([log.seed, iteration])
        n_agents = 1 + (log.seed + iteration) % A  # valid agent slots, the rest is padding
        n_lines = 1 + (log.seed * 3 + iteration) % P
        v = 2.0 + (log.seed % 5) + 0.1 * iteration
        acc = 0.5 * ((log.seed % 3) - 1)
        hist = np.zeros((A, H, 8), np.float32)
        hmask = np.zeros((A, H), bool)
        hist[0, -1] = [0.0, 0.0, 1.0, 0.0, v, 0.0, 4.0, 2.0]
        hmask[0, -1] = True
        hist[1:n_agents] = rng.normal(size=(n_agents - 1, H, 8)).astype(np.float32)
        hmask[1:n_agents] = True
        t = DT * np.arange(1, FUT + 1)
        fut = np.zeros((A, FUT, 3), np.float32)
        fmask = np.zeros((A, FUT), bool)
        fut[0, :, 0] = v * t + 0.5 * acc * t**2
        fmask[0] = True
        fut[1:n_agents, :, :2] = hist[1:n_agents, -1:, :2] + hist[1:n_agents, -1:, 4:6] * t[None, :, None]
        fmask[1:n_agents] = True
        points = np.zeros((P, Q, 4), np.float32)
        pmask = np.zeros((P, Q), bool)
        points[:n_lines] = rng.normal(size=(n_lines, Q, 4)).astype(np.float32)
        pmask[:n_lines] = True
        topo = np.zeros((A, A), np.float32)
        topo[:n_agents, :n_agents] = rng.random((n_agents, n_agents)) > 0.5
        agent_mask = np.zeros(A, bool)
        agent_mask[:n_agents] = True
        return {
            "agent_history": hist,
            "agent_history_mask": hmask,
            "agent_mask": agent_mask,
            "agent_future": fut,
            "agent_future_mask": fmask,
            "map_points": points,
            "map_points_mask": pmask,
            "topo_agent": topo,
            "ego_pose": np.array([float(log.seed), float(iteration), 0.1], np.float64),
            "speed_scale": np.float32(v),  # a 0-d key
        }


@dataclass
class DyingBuilder:
    """Builds like FakeBuilder, then kills its process (no cleanup) on the ``limit``-th sample."""

    limit: int
    count: int = 0
    inner: FakeBuilder = field(default_factory=FakeBuilder)

    def __call__(self, log: FakeLog, iteration: int) -> Dict[str, np.ndarray]:
        self.count += 1
        if self.count >= self.limit:
            os._exit(17)
        return self.inner(log, iteration)


class TinyPlanner(nn.Module):
    """Per-agent MLP on the present state -> K trajectories, plus pairwise topology logits."""

    def __init__(self, config: Dict[str, object]) -> None:
        super().__init__()
        self.num_modes = int(config["num_modes"])
        self.num_future = int(config["num_future"])
        hidden = int(config["hidden"])
        layers = [nn.Linear(8, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()]
        if float(config.get("dropout", 0.0)) > 0:  # only then: a resumed run must restore its masks' random state
            layers.append(nn.Dropout(float(config["dropout"])))
        self.encoder = nn.Sequential(*layers)
        self.traj = nn.Linear(hidden, self.num_modes * self.num_future * 2)
        self.topo = nn.Bilinear(hidden, hidden, 1)

    def forward(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        x = batch["agent_history"][:, :, -1, :].float()  # [B, A, 8]
        h = self.encoder(x)  # [B, A, D]
        b, a, d = h.shape
        traj = self.traj(h).view(b, a, self.num_modes, self.num_future, 2)  # [B, A, M, T, 2]
        hi = h[:, :, None, :].expand(b, a, a, d).reshape(-1, d)
        hj = h[:, None, :, :].expand(b, a, a, d).reshape(-1, d)
        topo = self.topo(hi, hj).view(b, a, a)  # [B, A, A]
        return {"traj": traj, "topo": topo}


TINY_CONFIG = {"hidden": 16, "num_modes": 3, "num_future": FUT}


def tiny_factory(config: Dict[str, object]) -> nn.Module:
    """Model config dict -> TinyPlanner."""
    return TinyPlanner(config)


def tiny_loss(outputs: Dict[str, torch.Tensor], batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """Winner-take-all ADE over modes for every valid agent + topology BCE."""
    target = batch["agent_future"][..., :2].float()  # [B, A, T, 2]
    mask = batch["agent_future_mask"].float()  # [B, A, T]
    dist = (outputs["traj"] - target[:, :, None]).norm(dim=-1)  # [B, A, M, T]
    ade = (dist * mask[:, :, None]).sum(-1) / mask[:, :, None].sum(-1).clamp(min=1.0)  # [B, A, M]
    valid = batch["agent_mask"].float()  # [B, A]
    imitation = (ade.min(-1).values * valid).sum() / valid.sum().clamp(min=1.0)
    pair = valid[:, :, None] * valid[:, None, :]
    bce = F.binary_cross_entropy_with_logits(outputs["topo"], batch["topo_agent"].float(), reduction="none")
    topology = (bce * pair).sum() / pair.sum().clamp(min=1.0)
    return {"imitation": imitation, "topology": topology, "total": imitation + 0.1 * topology}


def tiny_extractor(outputs: Dict[str, torch.Tensor], batch: Dict[str, torch.Tensor]) -> PredictionBatch:
    """Outputs -> metric inputs: slot 0 is the ego plan, the rest are predictions."""
    traj = outputs["traj"].detach().numpy()
    fut = batch["agent_future"].numpy()
    fmask = batch["agent_future_mask"].numpy() & batch["agent_mask"].numpy()[:, :, None]
    pair = batch["agent_mask"].numpy()[:, :, None] & batch["agent_mask"].numpy()[:, None, :]
    return PredictionBatch(
        ego_plans=traj[:, 0],
        ego_target=fut[:, 0, :, :2],
        ego_target_mask=fmask[:, 0],
        agent_preds=traj[:, 1:],
        agent_target=fut[:, 1:, :, :2],
        agent_target_mask=fmask[:, 1:],
        topo_logits=outputs["topo"].detach().numpy(),
        topo_labels=batch["topo_agent"].numpy(),
        topo_mask=pair,
    )
