"""Command line: ``betop <command> [hydra-style overrides]``.

Commands
  simulate   run a planner over synthetic scenarios under a challenge; prints a per-type table,
             writes per-scenario JSON + CSV and the aggregate
  render     simulate one scenario and draw it (PNG for one iteration, GIF for the run)
  scenarios  list scenario types and suites

Overrides follow Hydra's syntax against the YAML files in ``betop_planner/config`` (for example
``betop simulate planner=constant_velocity challenge=cls_r suite=mini workers=1``);
``betop <command> --cfg`` prints the composed config.
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from omegaconf import DictConfig, OmegaConf

CONFIG_MODULE = "betop_planner.config"


def compose(config_name: str, overrides: Sequence[str]) -> DictConfig:
    """Compose a command's config with Hydra, so overrides behave as in nuPlan's scripts.

    :param config_name: YAML file name under betop_planner/config without extension.
    :param overrides: Hydra overrides.
    :return: the resolved config.
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module=CONFIG_MODULE, version_base=None):
        cfg = hydra_compose(config_name=config_name, overrides=list(overrides))
    OmegaConf.resolve(cfg)
    return cfg


def scenario_specs(cfg: DictConfig) -> Tuple[str, List[Tuple[str, int]]]:
    """:param cfg: a config with `scenarios` or `suite`. :return: (label, [(type, seed), ...])."""
    from betop_planner.scenarios.suites import get_suite, parse_scenarios

    if cfg.get("scenarios"):
        return "custom", parse_scenarios(str(cfg.scenarios))
    return str(cfg.suite), get_suite(str(cfg.suite))


def planner_factory(cfg: DictConfig):
    """:param cfg: config with a `planner` node (name, params). :return: picklable zero-arg planner factory."""
    from betop_planner.planners.registry import build_planner

    params = OmegaConf.to_container(cfg.planner.get("params", {}), resolve=True) or {}
    return functools.partial(build_planner, str(cfg.planner.name), **params)


def controller_factory(name: str):
    """:param name: two_stage or perfect_tracking. :return: picklable zero-arg controller factory."""
    from betop_planner.common.controller import PerfectTrackingController, TwoStageController

    choices = {"two_stage": TwoStageController, "perfect_tracking": PerfectTrackingController}
    if name not in choices:
        raise ValueError(f"unknown controller '{name}'; choose one of {sorted(choices)}")
    return choices[name]


def format_table(rows: List[Dict[str, object]], columns: Sequence[str]) -> str:
    """Per-type means and an overall row of the given metric columns.

    :param rows: per-scenario result rows (need 'scenario_type').
    :param columns: metric keys to show.
    :return: a plain-text table.
    """
    import numpy as np

    by_type: Dict[str, List[Dict[str, object]]] = {}
    for r in rows:
        by_type.setdefault(str(r.get("scenario_type", "?")), []).append(r)
    header = ["type", "n", "failed"] + [c for c in columns]
    lines = []

    def summarise(name: str, group: List[Dict[str, object]]) -> List[str]:
        vals = []
        for c in columns:
            xs = [float(r[c]) for r in group if r.get(c) is not None and r.get(c) == r.get(c)]
            vals.append(f"{np.mean(xs):.3f}" if xs else "-")
        failed = sum(1 for r in group if r.get("failure") or r.get("error"))
        return [name, str(len(group)), str(failed)] + vals

    for t in sorted(by_type):
        lines.append(summarise(t, by_type[t]))
    lines.append(summarise("ALL", rows))
    widths = [max(len(header[i]), *(len(l[i]) for l in lines)) for i in range(len(header))]
    fmt = "  ".join("{:<%d}" % w for w in widths)
    out = [fmt.format(*header), fmt.format(*["-" * w for w in widths])]
    out += [fmt.format(*l) for l in lines[:-1]] + [fmt.format(*["-" * w for w in widths]), fmt.format(*lines[-1])]
    return "\n".join(out)


def cmd_simulate(overrides: Sequence[str]) -> int:
    """:param overrides: Hydra overrides for simulate.yaml. :return: exit code."""
    from betop_planner.metrics import aggregate, write_results
    from betop_planner.scenarios.generator import generate
    from betop_planner.sim.history import Challenge
    from betop_planner.sim.runner import run_scenarios

    cfg = compose("simulate", overrides)
    challenge = Challenge.parse(str(cfg.challenge))
    label, specs = scenario_specs(cfg)
    out_dir = Path(str(cfg.output_dir))
    print(f"betop simulate: planner={cfg.planner.name} challenge={challenge.value} scenarios={label} ({len(specs)}) -> {out_dir}")
    rows = run_scenarios(
        specs,
        planner_factory=planner_factory(cfg),
        challenge=challenge,
        out_dir=out_dir,
        workers=int(cfg.workers),
        resume=bool(cfg.resume),
        log_factory=generate,
        controller_factory=controller_factory(str(cfg.controller)),
        config=OmegaConf.to_container(cfg, resolve=True),
    )
    csv_path, json_path = write_results(rows, out_dir)
    summary = aggregate(rows)
    kind = "open_loop" if challenge == Challenge.OPEN_LOOP else "closed_loop"
    columns = [c for c in TABLE_COLUMNS[kind] if any(c in r for r in rows)]
    print(format_table(rows, columns + ["step_p50_ms"]))
    print(f"overall score {summary.get('score', float('nan')):.4f}; results: {csv_path} , {json_path}")
    return 0


TABLE_COLUMNS = {
    "closed_loop": [
        "score",
        "no_ego_at_fault_collisions",
        "drivable_area_compliance",
        "driving_direction_compliance",
        "ego_is_making_progress",
        "ego_progress_along_expert_route",
        "time_to_collision_within_bound",
        "speed_limit_compliance",
        "ego_is_comfortable",
    ],
    "open_loop": [
        "score",
        "planner_expert_average_l2_error_within_bound",
        "planner_expert_final_l2_error_within_bound",
        "planner_miss_rate_within_bound",
        "planner_expert_average_heading_error_within_bound",
        "planner_expert_final_heading_error_within_bound",
    ],
}


def cmd_render(overrides: Sequence[str]) -> int:
    """:param overrides: Hydra overrides for render.yaml. :return: exit code."""
    from betop_planner.scenarios.generator import generate
    from betop_planner.scenarios.suites import parse_scenarios
    from betop_planner.sim.engine import Simulator
    from betop_planner.sim.history import Challenge
    from betop_planner.viz.render import render_history_gif, render_scene

    cfg = compose("render", overrides)
    specs = parse_scenarios(str(cfg.scenario))
    if len(specs) != 1:
        raise ValueError(f"render takes exactly one scenario (type:seed), got {len(specs)} from '{cfg.scenario}'")
    log = generate(*specs[0])
    sim = Simulator(controller=controller_factory(str(cfg.controller))())
    history = sim.run(log, planner_factory(cfg)(), Challenge.parse(str(cfg.challenge)))
    out = Path(str(cfg.output))
    out.parent.mkdir(parents=True, exist_ok=True)
    if cfg.iteration is None:
        render_history_gif(history, out, every=int(cfg.every))
    else:
        it = int(cfg.iteration)
        scene = log.scene_at(it, ego_history=None)
        plan = history.trajectories[min(it, len(history.trajectories) - 1)]
        render_scene(scene, plan=plan, path=out.with_suffix(".png"))
        out = out.with_suffix(".png")
    print(f"wrote {out}" + (f" (run failed: {history.failure})" if history.failure else ""))
    return 0


def cmd_scenarios(overrides: Sequence[str]) -> int:
    """:param overrides: unused. :return: exit code."""
    from betop_planner.scenarios.generator import SCENARIO_TYPES
    from betop_planner.scenarios.suites import SUITES, get_suite

    print("scenario types:")
    for name in SCENARIO_TYPES:
        print(f"  {name}")
    print("suites:")
    for name in SUITES:
        print(f"  {name:<8} {len(get_suite(name))} scenarios")
    return 0


COMMANDS = {"simulate": cmd_simulate, "render": cmd_render, "scenarios": cmd_scenarios}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``betop`` command.

    :param argv: arguments (defaults to sys.argv[1:]).
    :return: exit code.
    """
    parser = argparse.ArgumentParser(prog="betop", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", nargs="?", default="simulate", choices=sorted(COMMANDS))
    parser.add_argument("overrides", nargs="*", help="Hydra-style overrides, e.g. planner=idm suite=mini")
    parser.add_argument("--cfg", action="store_true", help="print the composed config and exit")
    args = parser.parse_args(argv)
    if args.cfg and args.command in ("simulate", "render"):
        print(OmegaConf.to_yaml(compose(args.command, args.overrides)))
        return 0
    try:
        return COMMANDS[args.command](args.overrides)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        print(f"betop {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
