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


#: overrides whose value is a comma-separated list, not a Hydra sweep
LIST_VALUED_KEYS = ("scenarios", "scenario")


def quote_list_override(override: str) -> str:
    """Quote ``scenarios=a:1,b:2`` so Hydra reads one string rather than a multirun sweep.

    :param override: one command-line override.
    :return: the override, its value quoted when it is a list-valued key.
    """
    key, sep, value = override.partition("=")
    if sep and key.lstrip("+~") in LIST_VALUED_KEYS and value and value[0] not in "'\"":
        return f"{key}='{value}'"
    return override


def scenario_specs(cfg: DictConfig) -> Tuple[str, List[Tuple[str, int]]]:
    """:param cfg: a config with `scenarios` or `suite`. :return: (label, [(type, seed), ...])."""
    from betop_planner.scenarios.suites import parse_scenarios, suite

    if cfg.get("scenarios"):
        return "custom", parse_scenarios(str(cfg.scenarios))
    return str(cfg.suite), suite(str(cfg.suite))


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


def format_table(rows: List[Dict[str, object]], columns: Dict[str, str]) -> str:
    """Per-type means and an overall row of the given metric columns.

    :param rows: per-scenario result rows (need 'scenario_type').
    :param columns: metric key -> column header, in display order.
    :return: a plain-text table.
    """
    import numpy as np

    by_type: Dict[str, List[Dict[str, object]]] = {}
    for r in rows:
        by_type.setdefault(str(r.get("scenario_type", "?")), []).append(r)
    header = ["type", "n", "failed"] + list(columns.values())
    lines = []

    def summarise(name: str, group: List[Dict[str, object]]) -> List[str]:
        vals = []
        for c in columns:
            xs = [float(r[c]) for r in group if r.get(c) is not None and r.get(c) == r.get(c)]
            vals.append(f"{np.mean(xs):.3f}" if xs else "-")
        failed = sum(1 for r in group if r.get("status") not in (None, "ok"))
        return [name, str(len(group)), str(failed)] + vals

    for t in sorted(by_type):
        lines.append(summarise(t, by_type[t]))
    lines.append(summarise("ALL", rows))
    widths = [max(len(header[i]), *(len(l[i]) for l in lines)) for i in range(len(header))]
    fmt = "  ".join("{:<%d}" % w for w in widths)
    out = [fmt.format(*header), fmt.format(*["-" * w for w in widths])]
    out += [fmt.format(*l) for l in lines[:-1]] + [fmt.format(*["-" * w for w in widths]), fmt.format(*lines[-1])]
    return "\n".join(out)


#: runner row keys carried into the results files besides the metrics
KEPT_RUN_FIELDS = ("seed", "status", "failure", "error", "planner_fallbacks", "latency_p50_ms", "latency_p95_ms")


def flatten_rows(rows: List[Dict[str, object]]) -> List[Dict[str, object]]:
    """Runner rows -> flat metric rows; a scenario that errored scores 0 (it is counted, not dropped).

    :param rows: rows of :func:`betop_planner.sim.runner.run_scenarios` (metrics nested).
    :return: rows keyed as :mod:`betop_planner.metrics.report` expects, metric keys at top level.
    """
    flat = []
    for r in rows:
        out: Dict[str, object] = {
            "scenario": r["scenario_id"],
            "scenario_type": r["scenario_type"],
            "planner_name": r.get("planner"),
            "challenge": r.get("challenge"),
        }
        out.update({k: r.get(k) for k in KEPT_RUN_FIELDS})
        out.update(r.get("metrics") or {})
        if r.get("status") == "error":
            out["score"] = 0.0
        flat.append(out)
    return flat


def cmd_simulate(overrides: Sequence[str]) -> int:
    """:param overrides: Hydra overrides for simulate.yaml. :return: exit code."""
    from betop_planner.metrics import aggregate, write_results
    from betop_planner.sim.history import Challenge
    from betop_planner.sim.runner import run_scenarios

    cfg = compose("simulate", overrides)
    challenge = Challenge.parse(str(cfg.challenge))
    label, specs = scenario_specs(cfg)
    out_dir = Path(str(cfg.output_dir))
    print(
        f"betop simulate: planner={cfg.planner.name} challenge={challenge.value} "
        f"scenarios={label} ({len(specs)}) workers={cfg.workers} -> {out_dir}"
    )
    rows = run_scenarios(
        specs,
        planner_factory=planner_factory(cfg),
        challenge=challenge,
        out_dir=out_dir,
        workers=int(cfg.workers),
        resume=bool(cfg.resume),
        controller_factory=controller_factory(str(cfg.controller)),
        run_config=OmegaConf.to_container(cfg, resolve=True),
    )
    flat = flatten_rows(rows)
    csv_path, json_path = write_results(flat, out_dir)
    summary = aggregate(flat)
    kind = "open_loop" if challenge == Challenge.OPEN_LOOP else "closed_loop"
    columns = {k: v for k, v in TABLE_COLUMNS[kind].items() if any(k in r for r in flat)}
    print(format_table(flat, columns))
    print("  " + ", ".join(f"{v} = {k}" for k, v in columns.items() if k != v))
    fell_back = [r for r in flat if r.get("planner_fallbacks")]
    if fell_back:
        print(f"  {len(fell_back)} scenarios had planner fallbacks (brakes instead of plans), e.g. {fell_back[0]['scenario']}")
    errors = [r for r in flat if r.get("status") == "error"]
    for r in errors[:5]:
        print(f"  error in {r['scenario']}: {str(r.get('error', '')).strip().splitlines()[-1]}")
    print(f"overall score {summary['score']:.4f} over {len(flat)} scenarios; results: {csv_path} , {json_path}")
    return 0


#: table columns per challenge kind, with the short header each gets (nuPlan's metric names in files)
TABLE_COLUMNS = {
    "closed_loop": {
        "score": "score",
        "no_ego_at_fault_collisions": "NC",
        "drivable_area_compliance": "DAC",
        "driving_direction_compliance": "DDC",
        "ego_is_making_progress": "MP",
        "ego_progress_along_expert_route": "EP",
        "time_to_collision_within_bound": "TTC",
        "speed_limit_compliance": "SLC",
        "ego_is_comfortable": "C",
        "latency_p50_ms": "p50_ms",
    },
    "open_loop": {
        "score": "score",
        "planner_expert_average_l2_error_within_bound": "ADE",
        "planner_expert_final_l2_error_within_bound": "FDE",
        "planner_miss_rate_within_bound": "MR",
        "planner_expert_average_heading_error_within_bound": "AHE",
        "planner_expert_final_heading_error_within_bound": "FHE",
        "latency_p50_ms": "p50_ms",
    },
}


def cmd_render(overrides: Sequence[str]) -> int:
    """:param overrides: Hydra overrides for render.yaml. :return: exit code."""
    from betop_planner.scenarios.generator import generate
    from betop_planner.scenarios.suites import parse_scenarios
    from betop_planner.sim.engine import simulate
    from betop_planner.sim.history import Challenge
    from betop_planner.viz.render import render_history_gif, render_scene

    cfg = compose("render", overrides)
    specs = parse_scenarios(str(cfg.scenario))
    if len(specs) != 1:
        raise ValueError(f"render takes exactly one scenario (type:seed), got {len(specs)} from '{cfg.scenario}'")
    log = generate(*specs[0])
    challenge = Challenge.parse(str(cfg.challenge))
    history = simulate(log, planner_factory(cfg)(), challenge, controller=controller_factory(str(cfg.controller))())
    out = Path(str(cfg.output))
    out.parent.mkdir(parents=True, exist_ok=True)
    if cfg.iteration is None:
        render_history_gif(history, out, every=int(cfg.every))
    else:
        it = int(cfg.iteration)
        scene = history.scene_at(it)
        plan = history.trajectories[min(it, len(history.trajectories) - 1)]
        render_scene(scene, plan=plan, path=out.with_suffix(".png"))
        out = out.with_suffix(".png")
    print(f"wrote {out}" + (f" (run failed: {history.failure})" if history.failure else ""))
    return 0


def cmd_scenarios(overrides: Sequence[str]) -> int:
    """:param overrides: unused. :return: exit code."""
    from betop_planner.scenarios.catalog import SCENARIO_TYPES
    from betop_planner.scenarios.suites import SUITES, suite

    print("scenario types:")
    for name in SCENARIO_TYPES:
        print(f"  {name}")
    print("suites:")
    for name in SUITES:
        print(f"  {name:<8} {len(suite(name))} scenarios")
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
    args = parser.parse_intermixed_args(argv)
    args.overrides = [quote_list_override(o) for o in args.overrides]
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
