"""``benchmarks/bench_bf16_ops.py``: one row per operator of :mod:`occtens.bench.ops`, ratios that are the
two times' quotient, and a hand-made attention equal to SDPA's."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from occtens import precision
from occtens.bench.ops import bf16_cases, explicit_attention

REPO = Path(__file__).resolve().parents[2]


def test_the_bf16_ops_benchmark_prints_every_operator():
    """Run as its README line runs it: a fresh interpreter on the script, the installed package imported."""
    p = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_bf16_ops.py"), "--threads", "1",
                        "--repeats", "1"], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.splitlines()
    info = precision.cpu_info()
    native = "yes" if info["cpu_bf16_native"] else "no"
    assert lines[0].startswith(f"CPU {info['cpu_capability']}, native bf16 {native}, 1 threads")
    rows = lines[2:]
    assert [r.split("  ")[0] for r in rows] == list(bf16_cases())
    for r in rows:  # fp32 ms, GFLOP/s, bf16 ms, GFLOP/s, ratio: the ratio is the two times' quotient
        t32, _, t16, _, ratio = r.split()[-5:]
        assert float(ratio.rstrip("x")) == pytest.approx(float(t16) / float(t32), rel=0.05, abs=0.06)


def test_the_hand_made_attention_is_sdpa():
    g = torch.Generator().manual_seed(1)  # the hand-made attention it times is SDPA's, to float32 rounding
    q, k, v = (torch.randn(2, 3, n, 8, generator=g) for n in (5, 7, 7))
    sdpa = torch.nn.functional.scaled_dot_product_attention(q, k, v)
    torch.testing.assert_close(explicit_attention(q, k, v), sdpa)
