"""Cache samples of the expert's recovery from a planner's closed-loop states (``data.build.recovery``)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from betop_planner.app.wiring import build_cache_from_config
from betop_planner.training.cache import open_cache
from betop_planner.training.recovery_samples import RecoveryConfig, RecoverySampleBuilder

SCENARIO = "unprotected_left_turn:10001"


def _cache(root, recovery=None):
    build = {"scenarios": SCENARIO, "sample_every": 60, "workers": 1}
    if recovery is not None:
        build["recovery"] = recovery
    manifest = build_cache_from_config({"data": {"cache_dir": str(root), "build": build}})
    reader = open_cache(root)
    samples = [reader.load_shard(s).sample(j) for s in range(reader.num_shards) for j in range(reader.load_shard(s).num_samples)]
    return manifest, samples


def test_recoveries_follow_the_planner_and_the_expert_takes_over(tmp_path):
    """At iteration 0 every planner is at the log's start, so the samples are the log's (to the mm); later,
    recoveries from log replay's tracked states (the LQR keeps it within ~1.6 m of the expert)
    stay within metres of the log's samples, those from IDM's (another speed profile here) move far; the
    config is part of the cache's identity."""
    plain_manifest, plain = _cache(tmp_path / "plain")
    replay_manifest, replay = _cache(tmp_path / "replay", {"planner": "log_replay", "challenge": "cls_i"})
    idm_manifest, idm = _cache(tmp_path / "idm", {"planner": "idm", "challenge": "cls_i"})
    assert len(plain) == len(replay) == len(idm) == 3
    assert len({plain_manifest["config_hash"], replay_manifest["config_hash"], idm_manifest["config_hash"]}) == 3

    def gaps(samples):  # [3] the largest gap of ego's target from the log sample's
        return [float(np.abs(a["agent_future"][0, :, :2] - b["agent_future"][0, :, :2]).max()) for a, b in zip(plain, samples)]

    replay_gaps, idm_gaps = gaps(replay), gaps(idm)
    assert replay_gaps[0] < 0.01 and idm_gaps[0] < 0.01  # the hand-back re-reads speed from the pose: mm
    # measured: log replay 1.5 and 2.6 m (its tracking error, seen from its own frame), IDM 57 and 11 m
    assert max(replay_gaps) < 4.0 < 10.0 < min(idm_gaps[1:])


def test_the_builder_pickles_without_its_planner_and_names_bad_options():
    builder = RecoverySampleBuilder(dict, RecoveryConfig(planner="idm"))  # any picklable base builder
    builder._planner, builder._run = object(), ("x", np.zeros(1))
    clone = pickle.loads(pickle.dumps(builder))
    assert clone.config == builder.config and clone._planner is None and clone._run is None
    with pytest.raises(ValueError, match=r"data.build.recovery has no option\(s\) \['planer'\]"):
        RecoveryConfig.from_node({"planer": "idm"})
    assert RecoveryConfig.from_node({"planner": "idm", "num_threads": "2"}).num_threads == 2
