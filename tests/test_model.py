"""BeTopNet model: shapes, padding invariance, empty inputs, topology-guided attention, errors."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from model_fixtures import pad_batch, random_batch

from betop_planner.model import BeTopNet, InputError, ModelConfig, ModelConfigError
from betop_planner.model.decoder import TopoAttention, TopoDecoder, feedback_steps, relative_attributes
from betop_planner.model.encoder import PointNetEncoder, masked_max, pack_valid_tokens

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


def _model(config: ModelConfig = SMALL, seed: int = 0) -> BeTopNet:
    torch.manual_seed(seed)
    return BeTopNet(config).eval()


@pytest.mark.parametrize("batch_size", [1, 8])
def test_output_shapes_paper_config(batch_size: int) -> None:
    cfg = ModelConfig()
    model = _model(cfg)
    a, p = 7, 10
    batch = random_batch(batch_size, a, p, seed=batch_size)
    with torch.no_grad():
        out = model(batch, all_layers=True)
    b, m, mj, t, tb = batch_size, cfg.num_modes, cfg.num_branches, cfg.num_future, cfg.branch_steps
    expected = {
        "agent_traj": (b, a, m, t, 6),
        "agent_logits": (b, a, m),
        "topo_agent_logits": (b, a, m, a),
        "topo_map_logits": (b, a, m, p),
        "topo_index": (b, a, m, min(cfg.topo_top_k, a)),
        "trunk": (b, m, tb, 6),
        "branch": (b, m, mj, t - tb, 6),
        "plan": (b, m * mj, t, 6),
        "trunk_logits": (b, m),
        "branch_logits": (b, m, mj),
        "plan_log_probs": (b, m * mj),
    }
    assert len(out["layers"]) == cfg.num_decoder_layers
    for layer in out["layers"] + [out]:
        for key, shape in expected.items():
            assert tuple(layer[key].shape) == shape, key
            assert torch.isfinite(layer[key]).all(), key
    # Plan m*MJ + j = trunk m followed by branch (m, j); plan probabilities are normalised.
    plan = out["plan"].reshape(b, m, mj, t, 6)
    assert torch.equal(plan[:, :, :, :tb], out["trunk"].unsqueeze(2).expand(-1, -1, mj, -1, -1))
    assert torch.equal(plan[:, :, :, tb:], out["branch"])
    assert torch.allclose(out["plan_log_probs"].logsumexp(-1), torch.zeros(b), atol=1e-5)
    # GMM bounds.
    assert (out["plan"][..., 4].abs() < 1.0).all()


def test_padding_changes_no_output() -> None:
    model = _model(SMALL)
    batch = random_batch(3, 6, 8, seed=1)
    padded = pad_batch(batch, extra_agents=5, extra_polylines=7)
    with torch.no_grad():
        ref = model(batch, all_layers=True)
        out = model(padded, all_layers=True)
    a, p = 6, 8
    av, mv = ref["agent_valid"], ref["map_valid"]
    for r, o in zip(ref["layers"], out["layers"]):
        for key in ("plan", "plan_log_probs", "trunk", "branch"):
            torch.testing.assert_close(o[key], r[key], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(o["agent_traj"][:, :a][av], r["agent_traj"][av], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(o["agent_logits"][:, :a][av], r["agent_logits"][av], atol=1e-5, rtol=1e-5)
        pair = av[:, :, None, None] & av[:, None, None, :]
        torch.testing.assert_close(
            o["topo_agent_logits"][:, :a, :, :a].masked_select(pair),
            r["topo_agent_logits"].masked_select(pair),
            atol=1e-5,
            rtol=1e-5,
        )
        amap = av[:, :, None, None] & mv[:, None, None, :]
        torch.testing.assert_close(
            o["topo_map_logits"][:, :a, :, :p].masked_select(amap),
            r["topo_map_logits"].masked_select(amap),
            atol=1e-5,
            rtol=1e-5,
        )


def test_padded_slots_carry_no_information() -> None:
    """Garbage in padded slots (and in masked history steps) must not leak into valid outputs."""
    model = _model(SMALL)
    batch = random_batch(2, 6, 8, seed=2, valid_agents=4, valid_polylines=5)
    noisy = {k: v.clone() for k, v in batch.items()}
    noisy["agent_history"][~batch["agent_history_mask"]] = float("nan")
    noisy["map_points"][~batch["map_points_mask"]] = float("nan")
    with torch.no_grad():
        ref, out = model(batch), model(noisy)
    torch.testing.assert_close(out["plan"], ref["plan"], atol=1e-5, rtol=1e-5)


def test_empty_map_and_ego_only() -> None:
    model = _model(SMALL)
    for a, p in ((1, 0), (1, 4), (5, 0)):
        batch = random_batch(2, a, p, seed=3)
        with torch.no_grad():
            out = model(batch)
        assert out["topo_map_logits"].shape[-1] == p
        assert torch.isfinite(out["plan"]).all() and torch.isfinite(out["agent_traj"]).all()
    # A sample with no valid polyline next to one with polylines.
    batch = random_batch(2, 4, 6, seed=4)
    batch["map_mask"][1] = False
    with torch.no_grad():
        out = model(batch)
    assert torch.isfinite(out["plan"]).all()


def test_inference_skips_only_unread_intermediate_outputs() -> None:
    model = _model(SMALL)
    batch = random_batch(2, 5, 6, seed=5)
    with torch.no_grad():
        lean, full = model(batch, all_layers=False), model(batch)
    assert set(lean["layers"][0]) == {"topo_agent_logits", "topo_index"}
    for key in ("plan", "plan_log_probs", "agent_traj", "topo_map_logits"):
        torch.testing.assert_close(lean[key], full[key])


def test_fed_back_points_equal_the_decoded_trajectory() -> None:
    """The lean feedback path gives the same points as decoding the whole trajectory."""
    model = _model(dataclasses.replace(SMALL, num_future=30, branch_steps=10))
    head = model.heads[0].prediction
    torch.manual_seed(3)
    queries = torch.randn(2, 3, SMALL.num_modes, SMALL.d_model)
    pose = torch.randn(2, 3, 4)
    steps = feedback_steps(30)
    assert steps.tolist() == [2, 5, 8, 11, 14, 17, 20, 23, 26, 29]
    for prior in (None, torch.randn(2, 3, 2)):
        with torch.no_grad():
            full = head.trajectories(queries, pose, prior)[..., steps, 0:2] - pose[:, :, None, None, 0:2]
            lean = head.mean_displacements(queries, steps, prior)
        torch.testing.assert_close(lean, full, atol=1e-5, rtol=1e-5)
        assert full.abs().max() > 1e-2  # not a comparison of zeros


def test_velocity_prior_turns_zero_outputs_into_constant_velocity() -> None:
    """With the prior on and the heads' step outputs zeroed, every mean trajectory (agents, trunks,
    branches) is the constant-velocity rollout of the present velocity; the fed-back points agree."""
    from betop_planner.common.state import DT

    cfg = dataclasses.replace(SMALL, velocity_prior=True)
    model = _model(cfg)
    with torch.no_grad():
        for heads in model.heads:
            for last in (heads.prediction.traj[-1], heads.planning.trunk[-1], heads.planning.branch[-1]):
                last.weight.zero_()
                last.bias.zero_()
    batch = random_batch(2, 5, 6, seed=7)
    with torch.no_grad():
        out = model(batch)
    present = batch["agent_history"][:, :, -1]  # [B, A, 8]
    valid = batch["agent_history_mask"][:, :, -1] & batch["agent_mask"]  # [B, A]
    t = torch.arange(1, cfg.num_future + 1, dtype=torch.float32)[:, None]  # [T, 1]
    cv = present[:, :, None, 0:2] + t * present[:, :, None, 4:6] * DT  # [B, A, T, 2]
    assert present[..., 4:6].abs().max() > 0.1  # the rollout moves
    got = out["agent_traj"][..., 0:2]  # [B, A, M, T, 2]
    for m in range(cfg.num_modes):
        torch.testing.assert_close(got[:, :, m][valid], cv[valid], atol=1e-4, rtol=1e-4)
    plans = out["plan"][..., 0:2]  # [B, 36, T, 2]
    torch.testing.assert_close(plans, cv[:, 0:1].expand_as(plans), atol=1e-4, rtol=1e-4)
    with torch.no_grad():
        lean = model(batch, all_layers=False)
    torch.testing.assert_close(lean["plan"], out["plan"])
    # Off (the default and the shipped model), zeroed outputs stay at the present position.
    plain = _model(SMALL)
    plain.load_state_dict(model.state_dict())
    with torch.no_grad():
        still = plain(batch)["plan"][..., 0:2]
    torch.testing.assert_close(still, present[:, None, None, 0, 0:2].expand_as(still), atol=1e-5, rtol=1e-5)


def test_topology_guided_attention_is_local() -> None:
    """A query's context depends on the top-K agents of its own topology row and on nothing else."""
    torch.manual_seed(0)
    cfg = ModelConfig(d_model=16, num_heads=2, topo_top_k=2, dropout=0.0)
    attn = TopoAttention(cfg).eval()
    b, a, m, d = 1, 5, 2, 16
    queries = torch.randn(b, a, m, d)
    tokens = torch.randn(b, a, d)
    relation = torch.randn(b, a, a, d)
    valid = torch.ones(b, a, dtype=torch.bool)
    logits = torch.zeros(b, a, m, a)
    logits[0, 0, 0] = torch.tensor([0.0, 5.0, 4.0, -3.0, -4.0])  # query (0, 0) attends to agents 1, 2
    logits[0, 0, 1] = torch.tensor([0.0, -5.0, -4.0, 3.0, 4.0])  # query (0, 1) attends to agents 3, 4
    with torch.no_grad():
        ref, index = attn(queries, tokens, relation, logits, valid)
        assert set(index[0, 0, 0].tolist()) == {1, 2} and set(index[0, 0, 1].tolist()) == {3, 4}
        changed = tokens.clone()
        changed[0, 3] += 10.0
        out, _ = attn(queries, changed, relation, logits, valid)
    torch.testing.assert_close(out[0, 0, 0], ref[0, 0, 0])
    assert (out[0, 0, 1] - ref[0, 0, 1]).abs().max() > 1e-3
    # An invalid agent is never attended, even with the highest logit; K clips to A.
    valid[0, 1] = False
    with torch.no_grad():
        _, index = attn(queries, tokens, relation, logits, valid)
    assert 1 not in index[0, 0, 0].tolist()
    cfg_big_k = ModelConfig(d_model=16, num_heads=2, topo_top_k=32, dropout=0.0)
    _, index = TopoAttention(cfg_big_k)(queries, tokens, relation, logits, valid)
    assert index.shape[-1] == a


def test_relative_attributes_known_case_and_invariance() -> None:
    pose = torch.tensor([[[0.0, 0.0, 1.0, 0.0], [10.0, 0.0, 0.0, 1.0]]])  # j east of i, facing north
    rel = relative_attributes(pose)
    expected = torch.tensor([10.0 / 50.0, 0.0, math.log1p(10.0), 0.0, 1.0, 1.0, 0.0])
    torch.testing.assert_close(rel[0, 0, 1], expected, atol=1e-5, rtol=1e-5)
    # j faces north, so i (10 m west of j) lies 10 m to j's left (+y) and faces -90 deg relative.
    torch.testing.assert_close(rel[0, 1, 0, :2], torch.tensor([0.0, 10.0 / 50.0]), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(rel[0, 1, 0, 3:5], torch.tensor([0.0, -1.0]), atol=1e-5, rtol=1e-5)
    # Rigid motion of the whole scene changes nothing.
    g = torch.Generator().manual_seed(0)
    xy = torch.randn(1, 6, 2, generator=g) * 20
    h = torch.rand(1, 6, generator=g) * 6.28
    theta, shift = 0.7, torch.tensor([3.0, -8.0])
    c, s = math.cos(theta), math.sin(theta)
    xy2 = torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1) + shift
    make = lambda p, hh: torch.cat([p, hh.cos().unsqueeze(-1), hh.sin().unsqueeze(-1)], -1)  # noqa: E731
    torch.testing.assert_close(relative_attributes(make(xy2, h + theta)), relative_attributes(make(xy, h)), atol=1e-4, rtol=1e-4)


def test_pointnet_masking_and_permutation() -> None:
    torch.manual_seed(0)
    net = PointNetEncoder(3, 8, 8).eval()
    points = torch.randn(3, 5, 3)
    mask = torch.tensor([[1, 1, 1, 0, 0], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    out = net(points, mask)
    assert torch.equal(out[1], torch.zeros(8))
    perm = torch.tensor([2, 0, 1, 4, 3])
    out_perm = net(points[:, perm], mask[:, perm])
    torch.testing.assert_close(out_perm, out)
    changed = points.clone()
    changed[0, 3:] = 100.0
    torch.testing.assert_close(net(changed, mask)[0], out[0])
    values = torch.tensor([[[1.0], [5.0], [3.0]]])
    assert masked_max(values, torch.tensor([[True, False, True]]), dim=1).item() == 3.0


def test_pack_valid_tokens() -> None:
    mask = torch.tensor([[False, True, False, True], [True, False, False, False]])
    index, valid = pack_valid_tokens(mask)
    assert index.shape == (2, 2)
    assert index[0].tolist() == [1, 3] and index[1, 0].item() == 0
    assert valid.tolist() == [[True, True], [True, False]]


def test_bad_inputs_raise_clear_errors() -> None:
    model = _model(SMALL)
    batch = random_batch(1, 3, 2)
    missing = {k: v for k, v in batch.items() if k != "map_type"}
    with pytest.raises(InputError, match="map_type"):
        model(missing)
    wrong = dict(batch, agent_history=batch["agent_history"][..., :5])
    with pytest.raises(InputError, match="agent_history"):
        model(wrong)
    bad_mask = dict(batch, map_mask=batch["map_mask"].float())
    with pytest.raises(InputError, match="map_mask"):
        model(bad_mask)
    shape = dict(batch, map_speed_limit=batch["map_speed_limit"][:, :1])
    with pytest.raises(InputError, match="map_speed_limit"):
        model(shape)
    no_ego = {k: v.clone() for k, v in batch.items()}
    no_ego["agent_history_mask"][0, 0, -1] = False
    with pytest.raises(InputError, match="ego"):
        model(no_ego)


def test_config_validation() -> None:
    with pytest.raises(ModelConfigError, match="num_heads"):
        ModelConfig(d_model=100, num_heads=8)
    with pytest.raises(ModelConfigError, match="branch_steps"):
        ModelConfig(branch_steps=80)
    with pytest.raises(ModelConfigError, match="topo_top_k"):
        ModelConfig(topo_top_k=0)
    with pytest.raises(ModelConfigError, match="mode_query_init_std"):
        ModelConfig(mode_query_init_std=0.0)
    assert ModelConfig().num_plans == 36


# ------------------------------------------------------------------------------------- subset decoding
PER_AGENT_KEYS = ("agent_traj", "agent_logits", "topo_agent_logits", "topo_map_logits", "topo_index")
EGO_KEYS = ("trunk", "branch", "plan", "trunk_logits", "branch_logits", "plan_log_probs")


def test_decoding_every_agent_is_the_full_forward_exactly() -> None:
    model = _model(SMALL)
    a = 7
    batch = random_batch(2, a, 6, seed=11)
    with torch.no_grad():
        full = model(batch, all_layers=False)
        for k in (a, a + 5):  # a request beyond A clips to A
            same = model(batch, all_layers=False, num_decoded_agents=k)
            assert same["decoded_agents"] == full["decoded_agents"] == a
            for key in PER_AGENT_KEYS + EGO_KEYS:
                assert torch.equal(same[key], full[key]), key


@pytest.mark.parametrize("all_layers", [False, True])
def test_subset_decoding_gives_the_decoded_agents_the_full_outputs(all_layers: bool) -> None:
    """Decoder rows are independent: the first k agents (and ego's plans) match the full decode."""
    model = _model(SMALL)
    b, a, p, k = 2, 7, 6, 3
    batch = random_batch(b, a, p, seed=12)
    with torch.no_grad():
        full = model(batch, all_layers=all_layers)
        sub = model(batch, all_layers=all_layers, num_decoded_agents=k)
    cfg = SMALL
    m, t = cfg.num_modes, cfg.num_future
    expected = {
        "agent_traj": (b, k, m, t, 6),
        "agent_logits": (b, k, m),
        "topo_agent_logits": (b, k, m, a),
        "topo_map_logits": (b, k, m, p),
        "topo_index": (b, k, m, min(cfg.topo_top_k, a)),
    }
    assert sub["decoded_agents"] == k
    assert tuple(sub["agent_valid"].shape) == (b, a)  # every agent is still described
    for layer_sub, layer_full in zip(sub["layers"] + [sub], full["layers"] + [full]):
        for key, shape in expected.items():
            if key not in layer_sub:
                continue  # lean intermediate layers skip the map topology
            assert tuple(layer_sub[key].shape) == shape, key
            if layer_sub[key].is_floating_point():
                assert torch.isfinite(layer_sub[key]).all(), key
                torch.testing.assert_close(layer_sub[key], layer_full[key][:, :k], atol=1e-5, rtol=1e-5)
            else:
                assert torch.equal(layer_sub[key], layer_full[key][:, :k]), key
    for key in EGO_KEYS:
        torch.testing.assert_close(sub[key], full[key], atol=1e-5, rtol=1e-5)
    # Ego alone: the plans still come out (the decoded row is slot 0).
    with torch.no_grad():
        ego_only = model(batch, all_layers=False, num_decoded_agents=1)
    assert ego_only["agent_traj"].shape[1] == 1
    torch.testing.assert_close(ego_only["plan"], full["plan"], atol=1e-5, rtol=1e-5)


def test_undecoded_agents_still_shape_the_decoded_outputs() -> None:
    """An undecoded agent is still a token, a key and a topology column: moving it changes the decoded rows."""
    model = _model(SMALL)
    batch = random_batch(1, 6, 4, seed=13, valid_agents=6)
    moved = {key: v.clone() for key, v in batch.items()}
    moved["agent_history"][0, 5, :, 0:2] += 3.0  # slot 5 is not decoded with k = 2
    with torch.no_grad():
        ref = model(batch, all_layers=False, num_decoded_agents=2)
        out = model(moved, all_layers=False, num_decoded_agents=2)
    assert (out["agent_traj"] - ref["agent_traj"]).abs().max() > 1e-4
    assert (out["topo_agent_logits"][..., 5] - ref["topo_agent_logits"][..., 5]).abs().max() > 1e-4


@pytest.mark.parametrize("bad", [0, -2, 2.5, True])
def test_bad_num_decoded_agents_raises(bad) -> None:
    model = _model(SMALL)
    with pytest.raises(InputError, match="num_decoded_agents"):
        model(random_batch(1, 3, 2), all_layers=False, num_decoded_agents=bad)


def test_pointnet_split_stage2_equals_the_concatenated_linear() -> None:
    """stage2 applied to cat([h, pooled]) per point, written out from the module's own weights."""
    torch.manual_seed(1)
    net = PointNetEncoder(3, 8, 12).eval()
    points = torch.randn(4, 5, 3)
    mask = torch.rand(4, 5) > 0.3
    mask[1] = False  # one empty set
    mask[2, 0] = True
    with torch.no_grad():
        out = net(points, mask)
        expected = torch.zeros(4, 12)
        for s in range(4):
            valid = points[s][mask[s]]
            if len(valid) == 0:
                continue
            h = net.stage1(valid)  # [n, 8]
            h2 = net.stage2(torch.cat([h, h.amax(0, keepdim=True).expand_as(h)], -1))  # [n, 12]
            expected[s] = net.post(h2.amax(0).clamp(min=0.0))
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)


def test_initial_mode_queries_start_apart() -> None:
    """Q_A^0 of one agent must differ across modes by more than the agent's own token moves them:
    started nearly equal, winner-take-all trains one mode and the others collapse onto it."""
    model = _model()
    batch = random_batch(4, num_agents=5, num_polylines=6)
    with torch.no_grad():
        tokens = model.encoder(batch)["agent_tokens"]
        queries = model.initial_queries(tokens, 3)  # [B, Aq, M, D]
    assert queries.shape == (4, 3, SMALL.num_modes, SMALL.d_model)
    across_modes = (queries - queries.mean(2, keepdim=True)).norm(dim=-1).mean()
    across_agents = (queries - queries.mean(1, keepdim=True))[:, 1:].norm(dim=-1).mean()  # same mode, other agents
    assert across_modes > across_agents
    # the pre-0.3.0 init (kept for reproducing the first shipped model) starts the modes together
    old = BeTopNet(dataclasses.replace(SMALL, mode_query_init_std=0.02)).eval()
    with torch.no_grad():
        q_old = old.initial_queries(old.encoder(batch)["agent_tokens"], 3)
    assert (q_old - q_old.mean(2, keepdim=True)).norm(dim=-1).mean() < (q_old - q_old.mean(1, keepdim=True))[:, 1:].norm(dim=-1).mean()
    # slot 0 takes the ego's embeddings, the other slots the agents'
    token_part = model.query_proj(tokens[:, :3]).unsqueeze(2)
    assert torch.allclose(queries[:, 0] - token_part[:, 0], model.mode_queries[0].expand(4, -1, -1), atol=1e-5)
    assert torch.allclose(queries[:, 2] - token_part[:, 2], model.mode_queries[1].expand(4, -1, -1), atol=1e-5)


def _perturb_route_layers(model: BeTopNet, seed: int = 1) -> None:
    """Give the zero-started route projections weights, so the route context reaches the queries."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in model.route_layers:
            layer.out.weight.copy_(torch.randn(layer.out.weight.shape, generator=gen) * 0.5)


def test_route_attention_starts_as_the_model_without_it() -> None:
    """A route-attending model holding a plain model's weights gives that model's outputs exactly
    (the projections start at zero); trained weights move ego's plans only, and only through the route."""
    plain = _model()
    routed = _model(dataclasses.replace(SMALL, route_attention=True))
    state = routed.state_dict()
    state.update(plain.state_dict())
    routed.load_state_dict(state)
    assert routed.warm_start_additions() == ["route_layers."] and plain.warm_start_additions() == []
    batch = random_batch(3, seed=4)
    batch["map_on_route"][:, :4] = True
    with torch.no_grad():
        base, same = plain(batch), routed(batch)
        assert torch.equal(base["plan"], same["plan"]) and torch.equal(base["agent_traj"], same["agent_traj"])
        _perturb_route_layers(routed)
        moved = routed(batch)
        assert (moved["plan"] - base["plan"]).abs().max() > 1e-3  # ego's plans follow the route context
        # the other agents' rows never see it (row-independent decoder)
        assert torch.allclose(moved["agent_traj"][:, 1:], base["agent_traj"][:, 1:], atol=1e-6)
        off_route = dict(batch, map_on_route=torch.zeros_like(batch["map_on_route"]))
        rerouted = routed(dict(batch, map_on_route=batch["map_on_route"].roll(3, dims=1)))
        assert (rerouted["plan"] - moved["plan"]).abs().max() > 1e-4  # another route, other plans
        assert torch.isfinite(routed(off_route)["plan"]).all()  # no route: the null token alone


@pytest.mark.parametrize("first_layer", [True, False])
def test_topo_decoder_in_place_sums_are_the_written_formula_bit_for_bit(first_layer: bool) -> None:
    # Q_R^l = LN(Q_R + out((src + tgt) + Q_R)), summed into reused buffers: the same floats as
    # the formula written out of place, and gradients still flow through both sums
    torch.manual_seed(3)
    cfg = ModelConfig(d_model=32, num_heads=4, ffn_dim=64, dropout=0.0)
    layer = TopoDecoder(cfg)
    queries = torch.randn(2, 3, cfg.num_modes, cfg.d_model, requires_grad=True)
    relation = torch.randn(*((2, 3, 5, cfg.d_model) if first_layer else (2, 3, cfg.num_modes, 5, cfg.d_model)), requires_grad=True)
    tokens = torch.randn(2, 5, cfg.d_model)
    got = layer(queries, relation, tokens)
    rel = relation.unsqueeze(2) if first_layer else relation
    hidden = layer.src(queries).unsqueeze(3) + layer.tgt(tokens)[:, None, None] + rel
    want = layer.norm(rel + layer.out(hidden))
    assert torch.equal(got, want)
    got.square().sum().backward()
    assert relation.grad is not None and queries.grad is not None and relation.grad.abs().sum() > 0
