"""BeTopNet losses: hand-computed terms, joint recombination, masking, gradients, overfitting."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from model_fixtures import random_batch

from betop_planner.model import BeTopNet, ModelConfig
from betop_planner.training.losses import (
    LossConfig,
    LossInputError,
    average_displacement,
    betop_loss,
    contingency_cost,
    gaussian_nll,
    layer_losses,
    topology_bce,
    trunk_marginal_cost,
)

torch.set_num_threads(1)

SMALL = ModelConfig(
    d_model=32,
    num_heads=2,
    ffn_dim=64,
    num_encoder_layers=1,
    num_decoder_layers=2,
    map_hidden_dim=16,
    topo_hidden_dim=16,
    topo_top_k=4,
    dropout=0.0,
)


# phi without a cut-off, averaged over every step and trunk: the hand-computed values below
MEAN_NO_CUTOFF = LossConfig(repulsive_radius=None, contingency_reduction="mean")


def _traj(xy: torch.Tensor, log_sigma: float = 0.0, rho: float = 0.0) -> torch.Tensor:
    """[..., T, 2] -> [..., T, 6] with constant sigma / rho and zero heading."""
    extra = torch.zeros(xy.shape[:-1] + (4,))
    extra[..., 0:2] = log_sigma
    extra[..., 2] = rho
    return torch.cat([xy, extra], -1)


def test_gaussian_nll_matches_closed_form() -> None:
    target = torch.tensor([[1.0, 0.0], [0.3, -0.4]])
    traj = _traj(torch.zeros(2, 2))
    mask = torch.tensor([True, False])
    assert gaussian_nll(traj, target, mask).item() == pytest.approx(0.5)
    # Against torch's multivariate normal (the 2 pi constant dropped).
    sx, sy, rho = 2.0, 0.5, 0.3
    traj = torch.tensor([[0.1, 0.2, math.log(sx), math.log(sy), rho, 0.0]])
    cov = torch.tensor([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    ref = -torch.distributions.MultivariateNormal(traj[0, :2], cov).log_prob(target[1]) - math.log(2 * math.pi)
    assert gaussian_nll(traj, target[1:], torch.tensor([True])).item() == pytest.approx(ref.item(), rel=1e-5)


def test_ade_and_bce_masking() -> None:
    xy = torch.tensor([[[0.0, 0.0], [1.0, 0.0]], [[0.0, 3.0], [100.0, 100.0]]])  # [K=2, T=2, 2]
    target = torch.zeros(2, 2)
    ade = average_displacement(xy, target, torch.tensor([True, False]))
    assert ade.tolist() == [0.0, 3.0]
    logits = torch.tensor([0.0, 10.0])
    bce = topology_bce(logits, torch.tensor([1.0, 0.0]), torch.tensor([True, False]))
    assert bce.item() == pytest.approx(math.log(2.0), rel=1e-6)
    focal = topology_bce(logits, torch.tensor([1.0, 0.0]), torch.tensor([True, False]), gamma=2.0)
    assert focal.item() == pytest.approx(0.25 * math.log(2.0), rel=1e-6)
    both = torch.tensor([True, True])
    total = topology_bce(logits, torch.tensor([1.0, 1.0]), both)
    assert total.item() == pytest.approx(math.log(2.0) + math.log1p(math.exp(-10.0)), rel=1e-6)
    mean = topology_bce(logits, torch.tensor([1.0, 1.0]), both, reduction="mean")
    assert mean.item() == pytest.approx(total.item() / 2, rel=1e-6)
    with pytest.raises(ValueError, match="topology_reduction"):
        LossConfig(topology_reduction="max")


def _toy_layer() -> dict:
    """Ego parked at the origin; one agent with two stationary modes at 3 m and 9 m."""
    m, mj, t, tb = 2, 2, 5, 3
    agent_xy = torch.zeros(1, 2, 2, t, 2)
    agent_xy[0, 1, 0, :, 0] = 3.0
    agent_xy[0, 1, 1, :, 0] = 9.0
    agent_xy[0, 0] = 50.0  # the ego's own marginal must be ignored
    return {
        "trunk": _traj(torch.zeros(1, m, tb, 2)),
        "branch": _traj(torch.zeros(1, m, mj, t - tb, 2)),
        "agent_traj": _traj(agent_xy),
        "agent_logits": torch.log(torch.tensor([[[0.5, 0.5], [0.75, 0.25]]])),
        "topo_agent_logits": torch.zeros(1, 2, m, 2),
    }


def test_contingency_cost_known_values() -> None:
    layer = _toy_layer()
    valid = torch.tensor([[True, True]])
    marginal, joint = contingency_cost(layer, valid, MEAN_NO_CUTOFF)
    assert marginal.item() == pytest.approx(1.0 / (1.0 + 3.0))  # worst case: the 3 m mode
    # Branch j faces joint mode j: 0.75 * phi(3) + 0.25 * phi(9).
    assert joint.item() == pytest.approx(0.75 * 0.25 + 0.25 * 0.1)
    marginal, joint = contingency_cost(layer, valid, dataclasses.replace(MEAN_NO_CUTOFF, repulsive_radius=5.0))
    assert joint.item() == pytest.approx(0.75 * 0.25)
    # Per trunk (what the inference scorer uses): a trunk 2 m closer to the agent costs more.
    trunk = layer["trunk"][..., 0:2].clone()
    trunk[0, 1, :, 0] = 2.0
    per_trunk = trunk_marginal_cost(trunk, layer["agent_traj"][..., 0:2], valid)
    torch.testing.assert_close(per_trunk, torch.tensor([[0.25, 0.5]]))
    # No other valid agent: no cost.
    marginal, joint = contingency_cost(layer, torch.tensor([[True, False]]), LossConfig())
    assert marginal.item() == 0.0 and joint.item() == 0.0


def test_near_reduction_keeps_the_cost_size_when_few_steps_are_near() -> None:
    """The authors' reduction divides by the entries within the cut-off: a trunk that comes near the
    agent on one step of three costs as much per near step as one that stays near; the mean over
    every step dilutes it (the inert contingency term of checkpoints before 0.5.0)."""
    layer = _toy_layer()
    layer["trunk"][0, :, 1:, 0] = 100.0  # both trunks leave after their first step
    valid = torch.tensor([[True, True]])
    config = LossConfig(repulsive_radius=5.0, footprint=False)
    near, _ = contingency_cost(layer, valid, config)
    mean, _ = contingency_cost(layer, valid, dataclasses.replace(config, contingency_reduction="mean"))
    assert near.item() == pytest.approx(0.25)
    assert mean.item() == pytest.approx(0.25 / 3)
    # Beyond the cut-off nothing counts: phi(9) with a 5 m cut-off.
    layer["agent_traj"][0, 1, 0, :, 0] = 9.0
    near, _ = contingency_cost(layer, valid, config)
    assert near.item() == 0.0


def test_footprint_costs_see_the_bodies() -> None:
    """The agent 3 m ahead of the rear axle overlaps the ego's body: footprint clearance 0, phi 1.
    Point distance sees 3 m (phi 0.25)."""
    layer = _toy_layer()
    valid = torch.tensor([[True, True]])
    size = torch.tensor([[[5.0, 2.0], [4.5, 1.9]]])
    config = LossConfig(repulsive_radius=None)
    marginal, _ = contingency_cost(layer, valid, config, agent_size=size)
    assert marginal.item() == pytest.approx(1.0)
    marginal, _ = contingency_cost(layer, valid, config)
    assert marginal.item() == pytest.approx(0.25)


def test_joint_cost_follows_the_ego_topology() -> None:
    """With K_M = 1 the branches are costed against the agent the ego's topology ranks first."""
    m, mj, t, tb = 2, 2, 5, 3
    agent_xy = torch.zeros(1, 3, 1, t, 2)
    agent_xy[0, 1, 0, :, 0] = 3.0
    agent_xy[0, 2, 0, :, 0] = 9.0
    topo = torch.zeros(1, 3, m, 3)
    topo[0, 0, 1, 2] = 4.0  # one ego mode finds agent 2 interactive (max over modes counts)
    layer = {
        "trunk": _traj(torch.zeros(1, m, tb, 2)),
        "branch": _traj(torch.zeros(1, m, mj, t - tb, 2)),
        "agent_traj": _traj(agent_xy),
        "agent_logits": torch.zeros(1, 3, 1),
        "topo_agent_logits": topo,
    }
    valid = torch.ones(1, 3, dtype=torch.bool)
    config = dataclasses.replace(MEAN_NO_CUTOFF, num_interactive=1)
    marginal, joint = contingency_cost(layer, valid, config)
    assert marginal.item() == pytest.approx(0.25)  # the marginal cost still sees every agent
    assert joint.item() == pytest.approx(0.1)  # a single joint outcome: agent 2 at 9 m
    topo[0, 0, 1, 2] = -4.0
    topo[0, 0, 0, 1] = 4.0
    _, joint = contingency_cost(layer, valid, config)
    assert joint.item() == pytest.approx(0.25)


def _model_and_batch(num_agents: int, num_polylines: int, seed: int = 0):
    torch.manual_seed(seed)
    model = BeTopNet(SMALL).train()
    batch = random_batch(2, num_agents, num_polylines, seed=seed)
    return model, batch


def test_wta_picks_the_plan_matching_ground_truth() -> None:
    model, batch = _model_and_batch(4, 5)
    with torch.no_grad():
        out = model(batch)
    k = 13
    batch["agent_future"][:, 0, :, 0:2] = out["plan"][:, k, :, 0:2]
    batch["agent_future_mask"][:, 0] = True
    terms = layer_losses(out["layers"][-1], batch, out["agent_valid"], out["map_valid"], LossConfig())
    assert terms["ego_cls"].item() == pytest.approx(-out["plan_log_probs"][:, k].mean().item(), rel=1e-5)


@pytest.mark.parametrize("num_agents,num_polylines", [(1, 0), (2, 4), (7, 6)])
def test_losses_finite_and_differentiable(num_agents: int, num_polylines: int) -> None:
    model, batch = _model_and_batch(num_agents, num_polylines)
    losses = betop_loss(model(batch), batch)
    for name, value in losses.items():
        assert value.dim() == 0 and torch.isfinite(value), name
    losses["total"].backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert all(g is None or torch.isfinite(g).all() for g in grads.values())
    needed = [
        "layers.1.trans_decoder.topo_attn.kv.weight",
        "heads.1.planning.branch.2.weight",
        "heads.1.planning.trunk.4.weight",
        "encoder.layers.0.qkv.weight",
    ]
    if num_agents > 1:
        needed += ["layers.1.topo_head.query.2.weight"]
    if num_agents > 2:
        # An agent attends to the others, not itself: with one other agent the softmax over that
        # single key is constant, so only with two or more may q and the bias get gradient.
        needed += ["layers.1.trans_decoder.topo_attn.q.weight", "layers.1.trans_decoder.topo_attn.rel_bias.weight"]
    for name in needed:
        assert grads[name] is not None and grads[name].abs().sum() > 0, name
    if num_agents >= 7 and num_polylines > 0:
        dead = [n for n, g in grads.items() if g is None or g.abs().sum() == 0]
        assert dead == [], dead


def test_contingency_gradient_reaches_plans_not_predictions() -> None:
    model, batch = _model_and_batch(7, 6, seed=1)
    # no cut-off: the random scene's agents are farther than 3 m from the untrained plans
    losses = betop_loss(model(batch), batch, LossConfig(repulsive_radius=None))
    assert losses["contingency_marginal"] > 0 and losses["contingency_joint"] > 0
    losses["contingency"].backward()
    grads = dict(model.named_parameters())
    assert grads["heads.1.planning.trunk.4.weight"].grad.abs().sum() > 0
    assert grads["heads.1.planning.branch.2.weight"].grad.abs().sum() > 0
    pred_grad = grads["heads.1.prediction.traj.4.weight"].grad
    assert pred_grad is None or pred_grad.abs().sum() == 0


def test_masked_targets_do_not_matter() -> None:
    model, batch = _model_and_batch(6, 5, seed=2)
    model.eval()
    batch["agent_future_mask"][:, 3] = False  # agent 3 has no future
    batch["agent_mask"][1, 5] = False  # sample 1, agent 5 is padding
    batch["agent_history_mask"][1, 5] = False
    with torch.no_grad():
        out = model(batch, all_layers=True)
        ref = betop_loss(out, batch)
        other = {k: v.clone() for k, v in batch.items()}
        other["agent_future"][:, 3] = 1e3
        other["agent_future"][~batch["agent_future_mask"]] = float("nan")
        other["topo_agent"][:, 3, :] = 1.0 - other["topo_agent"][:, 3, :]  # the row without future
        other["topo_agent"][1, :, 5] = 1.0 - other["topo_agent"][1, :, 5]  # the padded column
        other["topo_agent"][:, torch.arange(6), torch.arange(6)] = 0.5  # the diagonal
        got = betop_loss(out, other)
    for name in ref:
        torch.testing.assert_close(got[name], ref[name], msg=name)


def test_missing_targets_raise() -> None:
    model, batch = _model_and_batch(3, 2)
    out = model(batch)
    with pytest.raises(LossInputError, match="topo_agent"):
        betop_loss(out, {k: v for k, v in batch.items() if k != "topo_agent"})
    with pytest.raises(LossInputError, match="agent_future"):
        betop_loss(out, dict(batch, agent_future=batch["agent_future"][:, :, :40]))


@pytest.mark.slow
def test_tiny_batch_overfits() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(
        d_model=32,
        num_heads=2,
        ffn_dim=64,
        num_encoder_layers=1,
        num_decoder_layers=2,
        map_hidden_dim=16,
        topo_hidden_dim=16,
        dropout=0.0,
    )
    model = BeTopNet(cfg).train()
    batch = random_batch(2, 5, 6, seed=3)
    ego_gt = batch["agent_future"][:, 0, :, 0:2]
    ego_mask = batch["agent_future_mask"][:, 0]

    def best_plan_ade() -> float:
        with torch.no_grad():
            plans = model(batch)["plan"][..., 0:2]
        return average_displacement(plans, ego_gt, ego_mask).amin(-1).mean().item()

    ade_before = best_plan_ade()
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(250):
        losses = betop_loss(model(batch), batch)
        optimiser.zero_grad()
        losses["total"].backward()
        optimiser.step()
        if first is None:
            first = {k: v.item() for k, v in losses.items()}
    last = {k: v.item() for k, v in losses.items()}
    assert last["total"] < 0.1 * first["total"]
    assert last["topology"] < 0.1 * first["topology"]
    # The best of the 36 plans closes in on the ground truth (NLL alone also trades sigma for mean).
    assert best_plan_ade() < 0.3 * ade_before
