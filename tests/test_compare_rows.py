"""benchmarks/compare_rows.py: two results folders are the same run only when every compared field agrees."""

from __future__ import annotations

import json

from benchmark_modules import load_benchmark

compare = load_benchmark("compare_rows")


def _write(folder, rows):
    folder.mkdir()
    for row in rows:
        (folder / f"{row['scenario_id'].replace('/', '__')}.json").write_text(json.dumps(row))
    (folder / "metrics_summary.json").write_text("{}")


def _row(sid, score, sources=("network_top1", "centreline")):
    return {
        "scenario_id": sid,
        "status": "ok",
        "failure": None,
        "error": None,
        "num_planner_calls": len(sources),
        "metrics": {"score": score, "drivable_area_compliance": 1.0},
        "plan_source_steps": list(sources),
        "wall_s": 1.0 + score,  # timings differ between runs and are not compared
    }


def test_identical_rows_pass_and_any_changed_field_fails(tmp_path, capsys):
    _write(tmp_path / "a", [_row("cut_in/1", 0.9), _row("zipper_merge/1", 0.5)])
    same = [_row("cut_in/1", 0.9), _row("zipper_merge/1", 0.5)]
    same[0]["wall_s"] = 99.0
    _write(tmp_path / "b", same)
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    assert "2 scenarios, 4 planner steps: identical" in capsys.readouterr().out
    _write(tmp_path / "c", [_row("cut_in/1", 0.9 + 1e-12), _row("zipper_merge/1", 0.5)])
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "c")]) == 1
    assert "cut_in/1: metrics differs" in capsys.readouterr().out
    _write(tmp_path / "d", [_row("cut_in/1", 0.9), _row("zipper_merge/1", 0.5, ("network_top1", "braked"))])
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "d")]) == 1
    assert "zipper_merge/1: plan_source_steps differs" in capsys.readouterr().out
    _write(tmp_path / "e", [_row("cut_in/1", 0.9)])
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "e")]) == 1
    assert "zipper_merge/1: only in the first folder" in capsys.readouterr().out
