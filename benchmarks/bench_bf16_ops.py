"""Does bf16 pay on this CPU? fp32 against bf16 for the operators a forecast spends its time in.

A matmul, a linear under autocast (the world model's projections at the paper's width), SDPA
(stack 1's finest-scale block against ten frames of keys), the same attention as two matmuls and a
softmax (:func:`explicit_attention`: whether a hand-made attention could beat SDPA's CPU kernel, e.g.
through the bf16 matmul) and a 3x3 convolution (the tokenizer's); median seconds after a warm-up, and
the bf16 / fp32 time ratio. Where the CPU has no bf16
instructions (``occtens.precision.cpu_bf16_native``) the ratios are the cost of the fallback.

    python benchmarks/bench_bf16_ops.py [--threads 2] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without `pip install -e .`

from occtens.precision import cpu_info, cpu_label  # noqa: E402


def median_s(fn: Callable[[], object], repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def explicit_attention(q_BhLd: torch.Tensor, k_BhSd: torch.Tensor, v_BhSd: torch.Tensor) -> torch.Tensor:
    """softmax(q k^T / sqrt(d)) v as two matmuls and a softmax: SDPA's result without its fused kernel."""
    scores_BhLS = (q_BhLd * q_BhLd.shape[-1] ** -0.5) @ k_BhSd.transpose(-1, -2)
    return torch.softmax(scores_BhLS, dim=-1) @ v_BhSd


def cases() -> dict[str, tuple[float, Callable[[bool], Callable[[], object]]]]:
    """name -> (GFLOP of one call, a function of ``bf16`` that returns the timed call)."""
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(512, 512, generator=g), torch.randn(512, 512, generator=g)
    x, lin = torch.randn(1, 1377, 128, generator=g), torch.nn.Linear(128, 512)
    q, kv = torch.randn(1, 4, 625, 32, generator=g), torch.randn(1, 4, 13770, 32, generator=g)
    img, conv = torch.randn(1, 64, 100, 100, generator=g), torch.nn.Conv2d(64, 64, 3, padding=1)

    def autocast(bf16: bool, fn: Callable[[], object]) -> Callable[[], object]:
        def run() -> object:
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                return fn()
        return run

    def mm(bf16: bool) -> Callable[[], object]:
        a2, b2 = (a.bfloat16(), b.bfloat16()) if bf16 else (a, b)
        return lambda: a2 @ b2

    def sdpa(bf16: bool) -> Callable[[], object]:
        q2, kv2 = (q.bfloat16(), kv.bfloat16()) if bf16 else (q, kv)
        return lambda: F.scaled_dot_product_attention(q2, kv2, kv2)

    def explicit(bf16: bool) -> Callable[[], object]:
        q2, kv2 = (q.bfloat16(), kv.bfloat16()) if bf16 else (q, kv)
        return lambda: explicit_attention(q2, kv2, kv2)

    return {
        "matmul 512^3": (2 * 512 ** 3 / 1e9, mm),
        "linear 1377x128->512 (autocast)": (2 * 1377 * 128 * 512 / 1e9, lambda bf16: autocast(bf16, lambda: lin(x))),
        "SDPA 625 x 13770, 4 heads of 32": (4 * 4 * 625 * 13770 * 32 / 1e9, sdpa),
        "the same attention as matmuls": (4 * 4 * 625 * 13770 * 32 / 1e9, explicit),
        "conv 3x3 64->64 at 100x100 (autocast)": (2 * 64 * 64 * 9 * 100 * 100 / 1e9,
                                                   lambda bf16: autocast(bf16, lambda: conv(img))),
    }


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
    for name, (gflop, make) in cases().items():
        t32, t16 = median_s(make(False), args.repeats), median_s(make(True), args.repeats)
        print(f"{name:40s} {1e3 * t32:9.2f} {gflop / t32:8.1f} {1e3 * t16:9.2f} {gflop / t16:8.1f} {t16 / t32:8.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
