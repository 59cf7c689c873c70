"""BeTopNet's mechanisms do work at the defaults: perturb each one and see the output move.

On real generated scenes (val seeds, 5-9 agents each): noise in the topology logits changes the
plans (and does not when K >= the number of agents: dense attention, which the test proves it
can tell apart); the relation stream and the attended agents differ between the modes; every
weighted loss term has a real share of the gradient on the parameters it should reach.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from betop_planner.features.builder import build_sample
from betop_planner.features.collate import collate_samples
from betop_planner.model import BeTopNet, ModelConfig
from betop_planner.model.decoder import TopoDecoder
from betop_planner.scenarios import generate
from betop_planner.training.grad_shares import gradient_shares, weighted_terms
from betop_planner.training.losses import LossConfig, betop_loss

torch.set_num_threads(1)

TINY = ModelConfig(
    d_model=32,
    num_heads=2,
    ffn_dim=64,
    num_encoder_layers=1,
    num_decoder_layers=2,
    map_hidden_dim=16,
    topo_hidden_dim=16,
    dropout=0.0,
    velocity_prior=True,
)
# A term below ~1% of a group's gradient is inert (the contingency term of checkpoints before
# 0.5.0 had 0.04% of the planning heads'); 5% is far above that and far below the shares the
# defaults give at initialisation (~12% contingency on the planning heads, ~57% topology on the
# encoder), so the floor fails on a regression to the old reductions, not on noise.
SHARE_FLOOR = 0.05
# The floor's negative control: the reductions checkpoints before 0.5.0 were trained with (plain
# BCE summed per row, phi without a cut-off averaged over every step and trunk, the NLL summed over
# the steps), under which the contingency term is inert.
INERT_REDUCTIONS = LossConfig(
    focal_gamma=0.0,
    focal_alpha=None,
    repulsive_radius=None,
    topology_reduction="sum",
    mask_non_movers=False,
    contingency_reduction="mean",
    regression_reduction="sum",
)


@pytest.fixture(scope="module")
def scenes():
    samples = [
        build_sample(generate(kind, 200), iteration)
        for kind in ("lane_change_dense_traffic", "zipper_merge", "cut_in", "unprotected_left_turn")
        for iteration in (20, 80)
    ]
    batch = collate_samples(samples)
    # most scenes hold more other agents than K, so K selects
    assert int((batch["agent_mask"].sum(1) > TINY.topo_top_k + 1).sum()) >= 6
    return batch


def _model(config: ModelConfig = TINY) -> BeTopNet:
    torch.manual_seed(0)
    return BeTopNet(config).eval()


def _plans_with_topology_noise(model: BeTopNet, batch, scale: float, seed: int = 1) -> torch.Tensor:
    """Plans when every layer's topology logits (which rank the attended agents) get noise."""
    generator = torch.Generator().manual_seed(seed)

    def noisy(module, inputs, output):
        return output + scale * torch.randn(output.shape, generator=generator)

    handles = [layer.topo_head.register_forward_hook(noisy) for layer in model.layers]
    try:
        with torch.no_grad():
            return model(batch, all_layers=False)["plan"]
    finally:
        for h in handles:
            h.remove()


def test_topology_noise_changes_the_plans_at_the_default_k(scenes):
    model = _model()
    clean = _plans_with_topology_noise(model, scenes, 0.0)
    noisy = _plans_with_topology_noise(model, scenes, 100.0)
    assert (noisy - clean).abs().max() > 1e-3  # [m]; an untrained model: its agent tokens are alike
    # Dense attention (K >= every agent): the topology selects nothing, so the noise changes no plan.
    dense = _model(dataclasses.replace(TINY, topo_top_k=64))
    torch.testing.assert_close(_plans_with_topology_noise(dense, scenes, 100.0), _plans_with_topology_noise(dense, scenes, 0.0))


def test_relations_and_attended_agents_differ_between_modes(scenes):
    model = _model()
    relations = []
    handle = model.layers[0].topo_decoder.register_forward_hook(lambda m, i, out: relations.append(out))
    with torch.no_grad():
        out = model(scenes)
    handle.remove()
    rel = relations[0]  # [B, A, M, A, D]
    assert rel.dim() == 5 and rel.shape[2] == TINY.num_modes
    assert (rel[:, :, 0] - rel[:, :, 1]).abs().amax() > 1e-3
    # each mode query gathers its own agents: the attended sets are not the same for every mode
    index = out["topo_index"].sort(-1).values  # [B, A, M, K]
    assert (index != index[:, :, :1]).any()
    # the agent's own slot is never one of its top-K when others are there
    ego_index = out["topo_index"][:, 0]  # [B, M, K]
    assert not (ego_index == 0).any()


def test_pooled_relations_are_the_same_for_every_mode():
    """The layout checkpoints before 0.5.0 use (``relation_per_mode=False``): one relation per pair."""
    cfg = dataclasses.replace(TINY, relation_per_mode=False)
    decoder = TopoDecoder(cfg)
    queries = torch.randn(2, 3, cfg.num_modes, cfg.d_model)
    out = decoder(queries, torch.randn(2, 3, 3, cfg.d_model), torch.randn(2, 3, cfg.d_model))
    assert out.shape == (2, 3, 3, cfg.d_model)


def _shares(model: BeTopNet, batch, config: LossConfig):
    model.train()
    losses = betop_loss(model(batch), batch, config)
    return gradient_shares(model, weighted_terms(losses, config.topology_weight, config.contingency_weight))


def test_every_loss_term_has_a_real_share_of_the_gradient(scenes):
    shares = _shares(_model(), scenes, LossConfig(ade_weight=1.0)).shares
    assert shares["planning/contingency"] > SHARE_FLOOR
    assert shares["planning/imitation"] > SHARE_FLOOR
    assert shares["encoder/topology"] > SHARE_FLOOR and shares["encoder/imitation"] > SHARE_FLOOR
    assert shares["planning/topology"] == 0.0  # the topology head is not part of the planning heads
    # The reductions before 0.5.0 leave the contingency term inert: the floor tells them apart.
    old = _shares(_model(), scenes, dataclasses.replace(INERT_REDUCTIONS, ade_weight=1.0)).shares
    assert old["planning/contingency"] < 0.01


def test_gradient_shares_keep_the_graph_for_the_total(scenes):
    model = _model()
    model.train()
    config = LossConfig()
    losses = betop_loss(model(scenes), scenes, config)
    result = gradient_shares(model, weighted_terms(losses, config.topology_weight, config.contingency_weight))
    assert all(abs(sum(v for k, v in result.shares.items() if k.startswith(g)) - 1.0) < 1e-6 for g in ("planning/", "encoder/"))
    losses["total"].backward()  # the diagnostic kept the graph
    assert model.heads[-1].planning.trunk[-1].weight.grad is not None


def test_a_stored_config_without_the_newer_fields_keeps_the_old_decoder(tmp_path):
    """Checkpoints written before 0.5.0 store configs without ``relation_per_mode`` and
    ``topo_attend_self``: the factory fills in what they were trained with (pooled relations, self
    among the top-K; ``LEGACY_FIELD_VALUES``), not today's defaults, and the weights load strictly."""
    from betop_planner.model.build import betop_model_factory
    from betop_planner.model.checkpoint import load_checkpoint, save_checkpoint

    old = dataclasses.replace(TINY, relation_per_mode=False, topo_attend_self=True, topo_top_k=32)
    stored = {k: v for k, v in dataclasses.asdict(old).items() if k not in ("relation_per_mode", "topo_attend_self")}
    path = save_checkpoint(tmp_path / "before_0_5.pt", _model(old), stored, {"cache": "in-test"})
    loaded = load_checkpoint(path, betop_model_factory)
    assert "relation_per_mode" not in loaded.model_config and "topo_attend_self" not in loaded.model_config
    cfg = loaded.model.config
    assert cfg.relation_per_mode is False and cfg.topo_attend_self is True and cfg.topo_top_k == 32
    fresh = betop_model_factory({})
    assert fresh.config.relation_per_mode is False  # an empty stored config is an old one
    assert ModelConfig().relation_per_mode is True and ModelConfig().topo_attend_self is False
