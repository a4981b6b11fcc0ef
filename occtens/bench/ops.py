"""The operators a forecast spends its time in, fp32 against bf16 (``benchmarks/bench_bf16_ops.py``).

A matmul, a linear under autocast (the world model's projections at the paper's width), SDPA
(stack 1's finest-scale block against ten frames of keys), the same attention as two matmuls and a
softmax (:func:`explicit_attention`: whether a hand-made attention could beat SDPA's CPU kernel, e.g.
through the bf16 matmul) and a 3x3 convolution (the tokenizer's). Where the CPU has no bf16
instructions (:func:`occtens.precision.cpu_bf16_native`) the ratios are the cost of the fallback.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F

from occtens.eval.latency import time_call

__all__ = ["explicit_attention", "bf16_cases", "time_bf16_cases"]


def explicit_attention(q_BhLd: torch.Tensor, k_BhSd: torch.Tensor, v_BhSd: torch.Tensor) -> torch.Tensor:
    """softmax(q k^T / sqrt(d)) v as two matmuls and a softmax: SDPA's result without its fused kernel."""
    scores_BhLS = (q_BhLd * q_BhLd.shape[-1] ** -0.5) @ k_BhSd.transpose(-1, -2)
    return torch.softmax(scores_BhLS, dim=-1) @ v_BhSd


def bf16_cases() -> dict[str, tuple[float, Callable[[bool], Callable[[], object]]]]:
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


def time_bf16_cases(repeats: int) -> list[tuple[str, float, float, float]]:
    """``(name, GFLOP, fp32 s, bf16 s)`` per :func:`bf16_cases` entry: medians of ``repeats`` after one warm-up."""
    return [(name, gflop, time_call(make(False), repeats), time_call(make(True), repeats))
            for name, (gflop, make) in bf16_cases().items()]
