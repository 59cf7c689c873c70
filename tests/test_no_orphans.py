"""kill -9 of a run with a process pool leaves no worker (and no resource tracker) behind: the job
runner's (:mod:`betop_planner.common.jobs`), through each of its callers and alone."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")

HEADER = """
import os, sys, time
sys.path.insert(0, {tests!r})


class Sleepy:
    def __call__(self, *args):
        open(os.path.join({flags!r}, str(os.getpid())), "w").close()
        time.sleep(120)

"""
SCRIPTS = {
    # `betop simulate ... workers=2`: the scenario runner's spawn pool
    "runner": HEADER
    + textwrap.dedent(
        """
        import sim_fixtures as sf
        from betop_planner.sim.runner import SimulationRun, run_scenarios

        if __name__ == "__main__":
            run = SimulationRun(sf.make_planner, "cls_nr", {out!r}, workers=2, log_factory=Sleepy(), score_fn=sf.score, progress=False)
            run_scenarios([("a", 1), ("a", 2)], run)
        """
    ),
    # `betop cache ... data.build.workers=2`: the cache builder's pool
    "cache": HEADER
    + textwrap.dedent(
        """
        from betop_planner.training.cache import CacheConfig, build_cache

        if __name__ == "__main__":
            from pathlib import Path
            build_cache(Path({out!r}), [("a", 1), ("a", 2)], Sleepy(), Sleepy(), CacheConfig(scenarios_per_shard=1), workers=2)
        """
    ),
    # `python -m betop_planner.nuplan.plugin.pdm_score ... workers=2`: the nuPlan PDM-score table's pool
    "pdm_score": HEADER
    + textwrap.dedent(
        """
        from betop_planner.nuplan.plugin.pdm_score import score_scenarios


        class SleepyScenario:
            \"\"\"A scenario whose log name, read first by a worker that scores it, only waits (the parent reads its token).\"\"\"

            def __init__(self, token):
                self.token = token

            @property
            def log_name(self):
                return Sleepy()()


        if __name__ == "__main__":
            score_scenarios([SleepyScenario("a"), SleepyScenario("b")], "constant_velocity", {{}}, "v1.1", workers=2)
        """
    ),
    # the job runner itself, which the three above run on
    "jobs": HEADER
    + textwrap.dedent(
        """
        from betop_planner.common.jobs import JobOptions, run_jobs


        def sleepy_worker():
            return Sleepy()


        if __name__ == "__main__":
            run_jobs(sleepy_worker, [1, 2], JobOptions(workers=2))
        """
    ),
}


def _children(pid: int):
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited; only its entry waits to be reaped


@pytest.mark.parametrize("kind", [pytest.param(k, marks=pytest.mark.nuplan) if k == "pdm_score" else k for k in sorted(SCRIPTS)])
def test_pool_workers_and_resource_tracker_exit_when_the_parent_is_killed(tmp_path, kind):
    if kind == "cache" and importlib.util.find_spec("torch") is None:
        pytest.skip("the cache builder needs torch")
    if kind == "pdm_score" and importlib.util.find_spec("nuplan") is None:
        pytest.skip("the nuPlan PDM-score table needs the nuPlan devkit (see docs/nuplan.md)")
    flags = tmp_path / "flags"
    flags.mkdir()
    script = tmp_path / "run.py"
    script.write_text(SCRIPTS[kind].format(tests=str(Path(__file__).parent), flags=str(flags), out=str(tmp_path / "out")))
    parent = subprocess.Popen([sys.executable, str(script)])
    try:
        deadline = time.time() + 60
        while len(list(flags.iterdir())) < 2 and time.time() < deadline:
            time.sleep(0.2)
        assert len(list(flags.iterdir())) == 2, "the workers did not start"
        children = _children(parent.pid)
        workers = [int(p.name) for p in flags.iterdir()]
        assert set(workers) <= set(children)
    finally:
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
    deadline = time.time() + 15
    while any(_alive(c) for c in children) and time.time() < deadline:
        time.sleep(0.2)
    left = [c for c in children if _alive(c)]
    for pid in left:  # do not leave them to the next test either
        os.kill(pid, signal.SIGKILL)
    assert not left, f"processes outlived their parent: {left}"
