"""Sharded feature cache: round trip, determinism, resumability, failures, bad input; dataset, sampler, augmentation."""

from __future__ import annotations

import json
import multiprocessing
import zipfile
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
import pytest
from training_fixtures import FUT, A, DyingBuilder, FakeBuilder, fake_log_factory

from betop_planner.common.geometry import to_global_poses, to_local_poses
from betop_planner.features.spec import FeatureSpec
from betop_planner.training.cache import (
    MANIFEST_NAME,
    CacheConfig,
    CacheConfigError,
    CacheCorruptError,
    CacheEmptyError,
    CacheError,
    CacheReader,
    CacheVersionError,
    build_cache,
)
from betop_planner.training.dataset import (
    ShardedDataset,
    ShardGroupedSampler,
    StatePerturbation,
    perturb_ego_state,
    split_shards,
    stack_collate,
)

SCENARIOS = [("cut_in", s) for s in range(5)] + [("merge", s) for s in range(5, 9)]
CONFIG = CacheConfig(sample_every=7, scenarios_per_shard=2, builder_id="tests.FakeBuilder")
ITERATIONS = list(range(0, 30, 7))  # FakeLog has 30 iterations


def _build(root: Path, builder=FakeBuilder(), workers: int = 1, scenarios=SCENARIOS, config=CONFIG, **kw):
    return build_cache(root, scenarios, fake_log_factory, builder, config, workers=workers, **kw)


def _all_samples(root: Path):
    reader = CacheReader(root)
    ds = ShardedDataset(reader)
    return [ds.sample_id(i) for i in range(len(ds))], [ds[i] for i in range(len(ds))]


def _assert_same(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
        assert a[k].dtype == b[k].dtype


def test_round_trip_is_exact_and_ordered(tmp_path):
    manifest = _build(tmp_path)
    assert manifest["complete"] and manifest["num_shards"] == 5
    assert manifest["num_samples"] == len(SCENARIOS) * len(ITERATIONS)
    assert [e["num_samples"] for e in manifest["shards"]] == [10, 10, 10, 10, 5]
    ids, samples = _all_samples(tmp_path)
    expected_ids = [(f"{t}/{s:04d}", i) for t, s in SCENARIOS for i in ITERATIONS]
    assert ids == expected_ids
    builder = FakeBuilder()
    for (sid, it), sample in zip(ids, samples):
        seed = int(sid.split("/")[1])
        _assert_same(sample, builder(fake_log_factory("x", seed), it))


def test_shards_are_smaller_than_one_npz_per_sample(tmp_path):
    manifest = _build(tmp_path / "c", scenarios=[("a", s) for s in range(8)], config=CacheConfig(1, scenarios_per_shard=8))
    per_sample = 0
    builder = FakeBuilder()
    for s in range(2):
        for i in range(30):
            path = tmp_path / f"s{s}_{i}.npz"
            np.savez_compressed(path, **builder(fake_log_factory("a", s), i))
            per_sample += path.stat().st_size
    per_sample *= 4  # 2 of the 8 scenarios were written one file per sample
    assert manifest["shards"][0]["bytes"] < 0.5 * per_sample


def test_lzma_codec_round_trips(tmp_path):
    scenarios = SCENARIOS[:2]
    _build(tmp_path / "d", scenarios=scenarios)
    _build(tmp_path / "l", scenarios=scenarios, config=CacheConfig(7, scenarios_per_shard=2, codec="lzma"))
    with zipfile.ZipFile(tmp_path / "l" / "shard_00000.npz") as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_LZMA}
    for a, b in zip(_all_samples(tmp_path / "d")[1], _all_samples(tmp_path / "l")[1]):
        _assert_same(a, b)
    with pytest.raises(CacheError, match="codec must be one of"):
        CacheConfig(codec="zstd")


def test_worker_count_does_not_change_the_cache(tmp_path):
    one = _build(tmp_path / "one", workers=1)
    two = _build(tmp_path / "two", workers=2)
    assert one["config_hash"] == two["config_hash"]
    assert [e["sha256"] for e in one["shards"]] == [e["sha256"] for e in two["shards"]]


def test_failures_are_counted_with_reasons(tmp_path):
    scenarios = [("cut_in", 0), ("broken", 1), ("cut_in", 2)]
    manifest = _build(tmp_path, builder=FakeBuilder(fail_iterations=(14,)), scenarios=scenarios)
    reasons = [f for e in manifest["shards"] for f in e["failures"]]
    assert manifest["num_failed"] == 3 == len(reasons)
    assert {"scenario": "broken/1", "iteration": None, "reason": "ValueError: cannot generate scenario broken/1"} in reasons
    assert {"scenario": "cut_in/0000", "iteration": 14, "reason": "RuntimeError: no lane near ego at iteration 14"} in reasons
    assert manifest["num_samples"] == 2 * (len(ITERATIONS) - 1)
    assert CacheReader(tmp_path).num_samples == manifest["num_samples"]


def _run_in_child(root: Path, builder, workers: int = 1) -> int:
    proc = multiprocessing.get_context("fork").Process(target=_build, args=(root, builder, workers))
    proc.start()
    proc.join(60)
    return proc.exitcode


def test_interrupted_build_resumes_to_identical_cache(tmp_path):
    reference = _build(tmp_path / "ref")
    root = tmp_path / "cut"
    assert _run_in_child(root, DyingBuilder(limit=27)) == 17  # dies inside shard 2
    partial = json.loads((root / MANIFEST_NAME).read_text())
    assert not partial["complete"] and [e["index"] for e in partial["shards"]] == [0, 1]
    with pytest.raises(CacheError, match="incomplete"):
        CacheReader(root)
    # debris of a killed writer: a temp file and an unlisted, truncated shard are never trusted
    (root / "shard_00002.npz.999.tmp").write_bytes(b"half")
    (root / "shard_00002.npz").write_bytes(b"PK\x03\x04 truncated")
    resumed = _build(root)
    assert resumed["shards"] == reference["shards"]
    assert not list(root.glob("*.tmp"))
    ref_ids, ref_samples = _all_samples(tmp_path / "ref")
    ids, samples = _all_samples(root)
    assert ids == ref_ids
    for a, b in zip(samples, ref_samples):
        _assert_same(a, b)


def test_worker_death_in_pool_is_resumable(tmp_path):
    with pytest.raises(BrokenProcessPool):
        _build(tmp_path, DyingBuilder(limit=8), workers=2)  # each task counts afresh: shards of 10 die
    resumed = _build(tmp_path, workers=2)
    assert resumed["complete"] and resumed["shards"] == _build(tmp_path / "ref")["shards"]


def test_corrupt_shard_is_named_and_rebuilt(tmp_path):
    _build(tmp_path)
    shard = tmp_path / "shard_00003.npz"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    reader = CacheReader(tmp_path)  # opening reads only the manifest
    reader.load_shard(0)
    with pytest.raises(CacheCorruptError, match="shard_00003.npz is corrupt: sha256"):
        reader.load_shard(3)
    _build(tmp_path)  # resume detects the mismatch and rebuilds that shard only
    CacheReader(tmp_path).load_shard(3)


def test_open_does_not_touch_shards(tmp_path):
    _build(tmp_path)
    for shard in tmp_path.glob("shard_*.npz"):
        shard.unlink()
    reader = CacheReader(tmp_path)
    assert reader.num_samples == len(SCENARIOS) * len(ITERATIONS)
    with pytest.raises(CacheCorruptError, match="shard_00000.npz listed in the manifest cannot be read"):
        reader.load_shard(0)


def test_bad_caches_are_clear_errors(tmp_path):
    with pytest.raises(CacheError, match="manifest.json does not exist"):
        CacheReader(tmp_path / "nothing")
    _build(tmp_path / "c")
    with pytest.raises(CacheVersionError, match="built for feature spec 'betop-features-v1'.*expects 'betop-features-v9'"):
        CacheReader(tmp_path / "c", expected_spec_version="betop-features-v9")
    # names what the CLI really has (data.cache_dir), not a keyword argument no command exposes
    with pytest.raises(CacheConfigError, match=r"config hash.*data\.cache_dir") as raised:
        _build(tmp_path / "c", config=CacheConfig(sample_every=5, scenarios_per_shard=2))
    assert "overwrite=True" not in str(raised.value)
    assert _build(tmp_path / "c", config=CacheConfig(sample_every=5, scenarios_per_shard=2), overwrite=True)["complete"]
    _build(tmp_path / "e", builder=FakeBuilder(fail_iterations=tuple(ITERATIONS)), scenarios=SCENARIOS[:2])
    with pytest.raises(CacheEmptyError, match="holds no samples .*no lane near ego"):
        CacheReader(tmp_path / "e")
    (tmp_path / "j").mkdir()
    (tmp_path / "j" / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(CacheCorruptError, match="manifest .*manifest.json cannot be read"):
        CacheReader(tmp_path / "j")
    with pytest.raises(CacheError, match="scenarios_per_shard"):
        CacheConfig(scenarios_per_shard=0)
    with pytest.raises(CacheEmptyError, match="scenario list is empty"):
        _build(tmp_path / "z", scenarios=[])


def test_manifest_records_spec_and_schema(tmp_path):
    spec = FeatureSpec(num_agents=A)
    manifest = build_cache(tmp_path, SCENARIOS[:2], fake_log_factory, FakeBuilder(), CONFIG, spec)
    assert manifest["feature_spec"]["num_agents"] == A
    assert manifest["schema"]["agent_future"] == {"shape": [A, FUT, 3], "dtype": "<f4"}
    assert manifest["schema"]["speed_scale"]["shape"] == []


# --------------------------------------------------------------------------------------------
# Dataset and sampler
# --------------------------------------------------------------------------------------------


def test_sampler_is_deterministic_per_seed_and_epoch_and_shard_local():
    sizes = [5, 3, 7, 2, 4, 6]
    starts = np.concatenate([[0], np.cumsum(sizes)])
    sampler = ShardGroupedSampler(sizes, seed=3, window_shards=2, with_epoch=False)
    e0, e0_again, e1 = sampler.order(0), sampler.order(0), sampler.order(1)
    np.testing.assert_array_equal(e0, e0_again)
    assert not np.array_equal(e0, e1)
    assert sorted(e0.tolist()) == list(range(sum(sizes)))
    assert not np.array_equal(ShardGroupedSampler(sizes, seed=4, window_shards=2).order(0), e0)
    shard_of = np.searchsorted(starts, e0, side="right") - 1
    pos, windows = 0, 0
    while pos < len(e0):  # the order is a sequence of windows, each holding exactly 2 whole shards
        window = set()
        j = pos
        while len(window) < 2:
            window.add(int(shard_of[j]))
            j += 1
        n = sum(sizes[w] for w in window)
        assert set(shard_of[pos : pos + n].tolist()) == window
        pos, windows = pos + n, windows + 1
    assert windows == 3
    sampler.set_epoch(1)
    keyed = ShardGroupedSampler(sizes, seed=3, window_shards=2, with_epoch=True)
    keyed.set_epoch(1)
    assert list(keyed) == [(1, int(i)) for i in e1]
    assert list(ShardGroupedSampler(sizes, shuffle=False, with_epoch=False)) == list(range(sum(sizes)))


def test_dataset_keeps_few_shards_and_collates(tmp_path):
    _build(tmp_path)
    ds = ShardedDataset(CacheReader(tmp_path), shards=[4, 1], max_shards_in_memory=1)
    assert len(ds) == 5 + 10
    assert ds.sample_id(0) == ("merge/0008", 0) and ds.sample_id(5) == ("cut_in/0002", 0)
    batch = stack_collate([ds[i] for i in range(6)])
    assert tuple(batch["agent_history"].shape) == (6, A, 3, 8) and tuple(batch["speed_scale"].shape) == (6,)
    assert len(ds._loaded) == 1
    with pytest.raises(IndexError):
        ds[15]
    train, val = split_shards(10, 0.2, seed=1)
    assert len(val) == 2 and sorted(train + val) == list(range(10))
    with pytest.raises(ValueError, match="cannot split 1 shard"):
        split_shards(1, 0.1)


# --------------------------------------------------------------------------------------------
# State perturbation
# --------------------------------------------------------------------------------------------


def _sample():
    return FakeBuilder()(fake_log_factory("a", 2), 7)


def test_zero_perturbation_is_identity_up_to_speed():
    s = _sample()
    out = perturb_ego_state(s, np.zeros(3), 0.0, 10)
    for k in s:
        np.testing.assert_allclose(out[k], s[k], atol=1e-6)


def test_perturbation_moves_the_frame_consistently():
    s = _sample()
    offset = np.array([0.8, -0.4, 0.1])
    out = perturb_ego_state(s, offset, 0.5, blend_steps=4)
    # ego stays at the origin of the new frame, its speed changed by dv
    np.testing.assert_allclose(out["agent_history"][0, -1, :6], [0, 0, 1, 0, s["agent_history"][0, -1, 4] + 0.5, 0], atol=1e-6)
    # other agents' futures are the same world poses seen from the perturbed frame
    valid = s["agent_future_mask"][1]
    back = to_global_poses(out["agent_future"][1:2, valid].astype(np.float64), offset)[0]
    np.testing.assert_allclose(back[:, :2], s["agent_future"][1, valid, :2], atol=1e-5)
    # ego's target: after the blend it is the expert's, before it starts near the perturbed pose
    expert = to_global_poses(out["agent_future"][0:1, 4:].astype(np.float64), offset)[0]
    np.testing.assert_allclose(expert[:, :2], s["agent_future"][0, 4:, :2], atol=1e-5)
    first = out["agent_future"][0, 0]
    unblended = perturb_ego_state(s, offset, 0.5, blend_steps=1)["agent_future"][0, 0]
    assert np.linalg.norm(first[:2]) < np.linalg.norm(unblended[:2])
    # padding stays zero, masks untouched, world pose of the frame moved
    np.testing.assert_array_equal(out["agent_history"][~s["agent_history_mask"]], 0)
    np.testing.assert_array_equal(out["map_points"][~s["map_points_mask"]], 0)
    np.testing.assert_allclose(out["ego_pose"], to_global_poses(offset[None], s["ego_pose"])[0])


def test_perturbation_probability_and_bounds():
    s = _sample()
    never = StatePerturbation(probability=0.0)
    assert never(s, np.random.default_rng(0)) is s
    always = StatePerturbation(probability=1.0, max_longitudinal=0.3, max_lateral=0.2, max_heading=0.05, max_speed=0.0)
    bounds = np.array([0.3, 0.2, 0.05])
    for seed in range(5):
        out = always(s, np.random.default_rng(seed))
        offset = to_local_poses(out["ego_pose"][None], s["ego_pose"])[0]  # perturbed pose in the old frame
        assert np.all(np.abs(offset) <= bounds + 1e-9) and np.abs(offset).sum() > 0
    with pytest.raises(ValueError, match="probability"):
        StatePerturbation(probability=1.5)


class _ShapeShiftingBuilder(FakeBuilder):
    """Returns a different agent_future shape at iteration 14 (a builder bug the cache must catch)."""

    def __call__(self, log, iteration):
        sample = super().__call__(log, iteration)
        if iteration == 14:
            sample["agent_future"] = sample["agent_future"][:, :4]
        return sample


def test_schema_change_within_a_shard_is_a_named_failure(tmp_path):
    manifest = _build(tmp_path, builder=_ShapeShiftingBuilder(), scenarios=SCENARIOS[:1])
    (failure,) = manifest["shards"][0]["failures"]
    assert failure["iteration"] == 14 and "agent_future: {'shape': [4, 8, 3]" in failure["reason"]
