"""Time the batched closed-loop forecast PDM runs: 15 proposals x 40 steps of LQR + bicycle.

Run: ``python benchmarks/bench_rollout.py [--runs 50] [--proposals 15] [--steps 40]``.
Pins BLAS to one thread so the figure is a one-core figure, prints the median of the batched
call and of a loop over proposals (one rollout each) as the baseline.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402

import numpy as np  # noqa: E402
from timing import median_ms  # noqa: E402

from betop_planner.common.state import DT, EgoIndex  # noqa: E402
from betop_planner.control.controller import rollout_lqr_bicycle  # noqa: E402


def make_proposals(num: int, steps: int, seed: int = 0) -> np.ndarray:
    """PDM-like proposals: lateral offsets of a curving centreline at several target speeds.

    :param num: number of proposals.
    :param steps: number of steps (the references hold steps + 1 poses).
    :param seed: seed of the random offsets.
    :return: [num, steps + 1, 3] rear-axle poses at DT.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(steps + 1) * DT
    out = np.zeros((num, steps + 1, 3))
    for b in range(num):
        speed = rng.uniform(4.0, 14.0) + 0.5 * np.sin(t)
        heading = 0.02 * rng.normal() + np.cumsum(np.full_like(t, rng.uniform(-0.02, 0.02)))
        out[b, :, 2] = heading
        out[b, 1:, 0] = np.cumsum(DT * speed[:-1] * np.cos(heading[:-1]))
        out[b, 1:, 1] = np.cumsum(DT * speed[:-1] * np.sin(heading[:-1])) + rng.uniform(-1.0, 1.0)
    return out


def main() -> None:
    """Parse arguments, time both variants, print the figures."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--proposals", type=int, default=15)
    parser.add_argument("--steps", type=int, default=40)
    args = parser.parse_args()
    if args.runs < 20:
        parser.error("--runs must be >= 20 for a stable median")

    references = make_proposals(args.proposals, args.steps)
    starts = np.zeros((args.proposals, EgoIndex.SIZE))
    starts[:, EgoIndex.VX] = 8.0
    starts[:, EgoIndex.HEADING] = 0.01

    # the rollout is bound by per-call numpy overhead; this calibration shows how loaded the core is
    # (under 1 us for an add of two 15-vectors on an idle core of the development machine)
    tiny = np.zeros(args.proposals)
    overhead_us = 1e3 * median_ms(lambda: [tiny + tiny for _ in range(1000)], args.runs)[1] / 1000.0
    batched = median_ms(lambda: rollout_lqr_bicycle(starts, references, DT, args.steps), args.runs)
    looped = median_ms(
        lambda: [rollout_lqr_bicycle(starts[b : b + 1], references[b : b + 1], DT, args.steps) for b in range(args.proposals)],
        args.runs,
    )
    print(f"rollout_lqr_bicycle: {args.proposals} proposals x {args.steps} steps, median of {args.runs} runs, 1 BLAS thread")
    print(f"  numpy call overhead: {overhead_us:.2f} us per small add (cpu)")
    print(f"  batched:             wall {batched[0]:8.2f} ms   cpu {batched[1]:8.2f} ms")
    print(f"  loop over proposals: wall {looped[0]:8.2f} ms   cpu {looped[1]:8.2f} ms   ({looped[1] / batched[1]:.1f}x the batched call, cpu)")


if __name__ == "__main__":
    main()
