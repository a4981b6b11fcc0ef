"""Does bf16 pay on this CPU? fp32 against bf16 for the operators a forecast spends its time in.

The operators of :mod:`occtens.bench.ops` (a matmul, a linear under autocast, SDPA, the same
attention as matmuls, a 3x3 convolution): median seconds after a warm-up
(:func:`occtens.eval.latency.time_call`), GFLOP/s, and the bf16 / fp32 time ratio. Where the CPU
has no bf16 instructions (``occtens.precision.cpu_bf16_native``) the ratios are the cost of the
fallback.

    python benchmarks/bench_bf16_ops.py [--threads 2] [--repeats 5]
"""

from __future__ import annotations

import argparse
import sys

import torch

from occtens.bench.ops import time_bf16_cases
from occtens.precision import cpu_info, cpu_label


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if args.threads < 1 or args.repeats < 1:
        raise SystemExit("--threads and --repeats must be >= 1")
    torch.set_num_threads(args.threads)
    print(f"{cpu_label(cpu_info())}, {args.threads} threads, median of {args.repeats}")
    print(f"{'operator':40s} {'fp32 ms':>9s} {'GFLOP/s':>8s} {'bf16 ms':>9s} {'GFLOP/s':>8s} {'bf16/fp32':>9s}")
    for name, gflop, t32, t16 in time_bf16_cases(args.repeats):
        print(f"{name:40s} {1e3 * t32:9.2f} {gflop / t32:8.1f} {1e3 * t16:9.2f} {gflop / t16:8.1f} {t16 / t32:8.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
