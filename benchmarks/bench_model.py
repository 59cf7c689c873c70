"""BeTopNet cost on CPU: parameters per component, forward latency, time per component.

Usage: python benchmarks/bench_model.py [--threads 2] [--runs 20] [--batch-sizes 1 32]
       [--polylines 64 256] [--agents 33] [--valid-polylines N] [--decoded-agents 8] [--train-step]

Latency is the median of ``--runs`` timed eval-mode forwards (inference mode, after warm-up) on
random batches that follow the feature spec, with the paper's planning sizes unless overridden.
``forward_ms`` times the training-style forward (every layer's outputs); ``planner_forward_ms``
times what a planner runs at batch 1 (``all_layers=False``), decoding every agent and then only
``--decoded-agents`` of them, the variants interleaved run by run so that they share the
machine's load; each is reported as wall time and as the main thread's CPU time.
``planner_compute_floor_ms_batch1`` divides the planner forward's FLOP by the machine's matmul
rate on the network's largest batch-1 product (``matmul_gflops``, same threads, same run): a
lower bound on that forward's latency here, whatever the implementation.
``planner_product_kernels_ms_batch1`` is the time the planner forward spends inside its matrix
product and attention kernels at their real shapes (profiler self time): small products run far
below the best rate, so this is the tighter floor for any implementation built on these kernels.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List

import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the spec-following random batches live with the tests

from model_fixtures import random_batch  # noqa: E402
from timing import interleaved_median_ms, median_ms  # noqa: E402

from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.training.losses import betop_loss  # noqa: E402


def parameter_counts(model: BeTopNet) -> Dict[str, int]:
    """:param model: the network.
    :return: parameters per component (decoder parts summed over layers)."""

    def count(modules: List[nn.Module]) -> int:
        return sum(p.numel() for m in modules for p in m.parameters())

    enc = model.encoder
    return {
        "encoder.agent_history": count([enc.agent_encoder]),
        "encoder.map_polylines": count([enc.map_encoder]),
        "encoder.pose_encoding": count([enc.pose_encoding]),
        "encoder.transformer": count(list(enc.layers) + [enc.norm]),
        "decoder.queries+relation_init": count([model.query_proj, model.relation_init]) + model.mode_queries.numel(),
        "decoder.topo_decoder": count([layer.topo_decoder for layer in model.layers]),
        "decoder.topo_head": count([layer.topo_head for layer in model.layers] + list(model.map_topo_heads)),
        "decoder.trans_decoder": count([layer.trans_decoder for layer in model.layers]),
        "heads.prediction": count([h.prediction for h in model.heads]),
        "heads.branched_planning": count([h.planning for h in model.heads]),
        "total": count([model]),
    }


def planner_forward_ms(model: BeTopNet, batch: Dict[str, torch.Tensor], decoded: List[int], runs: int) -> Dict[str, Dict[str, float]]:
    """Planner-style forward (``all_layers=False``): every agent decoded vs only the first k slots.

    :param model: eval-mode network.
    :param batch: one batch.
    :param decoded: the k values to time besides "all".
    :param runs: timed rounds.
    :return: "wall" / "main_thread_cpu" -> "all" / "k=<k>" / "encoder" -> median ms.
    """
    fns: Dict[str, Callable[[], object]] = {"all": lambda: model(batch, all_layers=False)}
    for k in decoded:
        fns[f"k={k}"] = lambda k=k: model(batch, all_layers=False, num_decoded_agents=k)
    fns["encoder"] = lambda: model.encoder(batch)
    with torch.inference_mode():
        return interleaved_median_ms(fns, runs)


def component_times(model: BeTopNet, batch: Dict[str, torch.Tensor], runs: int, **forward_kwargs: object) -> Dict[str, float]:
    """Median time per component and forward, via forward hooks.

    :param model: eval-mode network.
    :param batch: one batch.
    :param runs: forwards to time.
    :param forward_kwargs: passed to the forward (e.g. ``num_decoded_agents``).
    :return: component -> median ms summed over its calls in one forward.
    """
    parts = {
        "encoder.agent_history": [model.encoder.agent_encoder],
        "encoder.map_polylines": [model.encoder.map_encoder],
        "encoder.transformer": list(model.encoder.layers),
        "decoder.relation_init": [model.relation_init],
        "decoder.topo_decoder": [layer.topo_decoder for layer in model.layers],
        "decoder.topo_head": [layer.topo_head for layer in model.layers] + list(model.map_topo_heads),
        "decoder.topo_attention": [layer.trans_decoder.topo_attn for layer in model.layers],
        "decoder.map_attention": [layer.trans_decoder.map_attn for layer in model.layers],
        "decoder.trans_decoder(all)": [layer.trans_decoder for layer in model.layers],
        "heads": list(model.heads),
    }
    acc: Dict[str, float] = {}
    handles = []
    for name, modules in parts.items():
        for module in modules:

            def pre(_m, _i, name=name) -> None:
                acc[name] = acc.get(name, 0.0) - time.perf_counter()

            def post(_m, _i, _o, name=name) -> None:
                acc[name] += time.perf_counter()

            handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
    per_run: Dict[str, List[float]] = {name: [] for name in parts}
    with torch.inference_mode():
        model(batch, **forward_kwargs)
        for _ in range(runs):
            acc.clear()
            model(batch, **forward_kwargs)
            for name in parts:
                per_run[name].append(1e3 * acc.get(name, 0.0))
    for h in handles:
        h.remove()
    return {name: round(statistics.median(v), 2) for name, v in per_run.items()}


def forward_gflop(model: BeTopNet, batch: Dict[str, torch.Tensor], **forward_kwargs: object) -> float:
    """:param model: eval-mode network.
    :param batch: one batch.
    :param forward_kwargs: passed to the forward (e.g. ``all_layers=False``).
    :return: GFLOP of one forward (matmul-type ops, as torch's flop counter counts them)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        model(batch, **forward_kwargs)
    return counter.get_total_flops() / 1e9


# The kernels that do the network's products: matrix multiplies and fused attention.
PRODUCT_KERNELS = (
    "aten::addmm",
    "aten::mm",
    "aten::bmm",
    "aten::baddbmm",
    "aten::_scaled_dot_product_flash_attention_for_cpu",
    "aten::_scaled_dot_product_attention_math",
)


def product_kernel_ms(model: BeTopNet, batch: Dict[str, torch.Tensor], runs: int, warmup: int = 3, **forward_kwargs: object) -> float:
    """Time the forward spends inside its matrix-product and attention kernels, at their real
    shapes (torch.profiler self time, mean per forward): what the forward costs on this machine
    even with every other op and all Python overhead removed.

    :param model: eval-mode network.
    :param batch: one batch.
    :param runs: profiled forwards.
    :param warmup: unprofiled forwards first.
    :param forward_kwargs: passed to the forward.
    :return: ms per forward.
    """
    from torch.profiler import ProfilerActivity, profile

    with torch.inference_mode():
        for _ in range(warmup):
            model(batch, **forward_kwargs)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(runs):
                model(batch, **forward_kwargs)
    total_us = sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in PRODUCT_KERNELS)
    return total_us / 1e3 / runs


def matmul_gflops(rows: int, d_model: int, ffn_dim: int, runs: int) -> float:
    """The machine's matmul rate on the model's largest batch-1 product (the encoder's FFN input
    layer over every token), with the threads set: a best case for any layer of the network.

    :param rows: tokens (agents + polylines).
    :param d_model: D.
    :param ffn_dim: the FFN width.
    :param runs: timed repetitions.
    :return: GFLOP/s."""
    x, w, bias = torch.randn(rows, d_model), torch.randn(ffn_dim, d_model), torch.randn(ffn_dim)
    with torch.inference_mode():
        ms = median_ms(lambda: torch.nn.functional.linear(x, w, bias), max(runs, 50), warmup=10)[0]
    return 2.0 * rows * d_model * ffn_dim / (ms * 1e6)


def main() -> None:
    """Run the benchmark and print a JSON report."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 32])
    parser.add_argument("--polylines", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--agents", type=int, default=33)
    parser.add_argument(
        "--valid-polylines", type=int, default=None, help="valid polylines per sample (default: every slot; a planner's scene fills fewer)"
    )
    parser.add_argument("--ffn-dim", type=int, default=None, help="override ModelConfig.ffn_dim")
    parser.add_argument("--d-model", type=int, default=None, help="override ModelConfig.d_model")
    parser.add_argument(
        "--decoded-agents", type=int, nargs="*", default=[8], help="k values of num_decoded_agents timed against decoding every agent (batch 1)"
    )
    parser.add_argument("--train-step", action="store_true", help="also time forward+loss+backward")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    overrides = {}
    if args.ffn_dim is not None:
        overrides["ffn_dim"] = args.ffn_dim
    if args.d_model is not None:
        overrides["d_model"] = args.d_model
    config = ModelConfig(**overrides)
    model = BeTopNet(config).eval()
    report: Dict[str, object] = {
        "threads": args.threads,
        "runs": args.runs,
        "agents": args.agents,
        "valid_polylines": args.valid_polylines,
        "torch": torch.__version__,
        "config": {
            k: getattr(config, k)
            for k in ("d_model", "ffn_dim", "num_encoder_layers", "num_decoder_layers", "num_modes", "num_branches", "topo_top_k")
        },
        "parameters": parameter_counts(model),
        "forward_ms": {},
        "forward_gflop": {},
        "planner_forward_ms_batch1": {},
        "planner_forward_gflop_batch1": {},
        "matmul_gflops": {},
        "planner_compute_floor_ms_batch1": {},
        "planner_product_kernels_ms_batch1": {},
        "components_ms_batch1": {},
        "train_step_ms": {},
    }
    if hasattr(os, "getloadavg"):
        report["load_average_1min_before"] = round(os.getloadavg()[0], 2)
    for p in args.polylines:
        for b in args.batch_sizes:
            batch = random_batch(
                b,
                args.agents,
                p,
                seed=1,
                valid_agents=args.agents,
                valid_polylines=p if args.valid_polylines is None else min(args.valid_polylines, p),
            )
            with torch.inference_mode():
                ms = median_ms(lambda: model(batch), args.runs, warmup=3)[0]
            report["forward_ms"][f"B={b},P={p}"] = round(ms, 2)
            print(f"forward B={b} P={p}: {ms:.1f} ms", file=sys.stderr, flush=True)
            report["forward_gflop"][f"B={b},P={p}"] = round(forward_gflop(model, batch), 3)
            if args.train_step:
                model.train()

                def step() -> None:
                    model.zero_grad(set_to_none=True)
                    betop_loss(model(batch), batch)["total"].backward()

                ms = median_ms(step, max(3, args.runs // 5), warmup=1)[0]
                report["train_step_ms"][f"B={b},P={p}"] = round(ms, 1)
                print(f"train step B={b} P={p}: {ms:.0f} ms", file=sys.stderr, flush=True)
                model.eval()
        batch = random_batch(
            1, args.agents, p, seed=1, valid_agents=args.agents, valid_polylines=p if args.valid_polylines is None else min(args.valid_polylines, p)
        )
        planner = planner_forward_ms(model, batch, args.decoded_agents, args.runs)
        report["planner_forward_ms_batch1"][f"P={p}"] = planner
        print(
            f"planner forward B=1 P={p} (wall; main-thread CPU): "
            + ", ".join(f"{k} {v:.1f}; {planner['main_thread_cpu'][k]:.1f} ms" for k, v in planner["wall"].items()),
            file=sys.stderr,
            flush=True,
        )
        # Floor = FLOP / the best matmul rate: no implementation of this network runs faster here.
        gflop = {"all": forward_gflop(model, batch, all_layers=False)}
        for k in args.decoded_agents:
            gflop[f"k={k}"] = forward_gflop(model, batch, all_layers=False, num_decoded_agents=k)
        rate = matmul_gflops(args.agents + p, config.d_model, config.ffn_dim, args.runs)
        report["planner_forward_gflop_batch1"][f"P={p}"] = {k: round(v, 3) for k, v in gflop.items()}
        report["matmul_gflops"][f"P={p}"] = round(rate, 1)
        report["planner_compute_floor_ms_batch1"][f"P={p}"] = {k: round(1e3 * v / rate, 1) for k, v in gflop.items()}
        # A second floor, at the real shapes: the products' kernels alone, as this machine runs them.
        kernels = {"all": product_kernel_ms(model, batch, args.runs, all_layers=False)}
        for k in args.decoded_agents:
            kernels[f"k={k}"] = product_kernel_ms(model, batch, args.runs, all_layers=False, num_decoded_agents=k)
        report["planner_product_kernels_ms_batch1"][f"P={p}"] = {k: round(v, 1) for k, v in kernels.items()}
        report["components_ms_batch1"][f"P={p}"] = component_times(model, batch, args.runs)
        for k in args.decoded_agents:
            report["components_ms_batch1"][f"P={p},k={k}"] = component_times(model, batch, args.runs, all_layers=False, num_decoded_agents=k)
    if hasattr(os, "getloadavg"):
        report["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
