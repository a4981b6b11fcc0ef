"""occtens.precision: whether bf16 pays on this CPU, checked against the kernel's own list of CPU flags."""

from __future__ import annotations

import platform
from pathlib import Path

import pytest
import torch

from occtens import precision


@pytest.mark.skipif(platform.machine() != "x86_64" or not Path("/proc/cpuinfo").exists(), reason="x86 Linux only")
def test_native_bf16_matches_the_cpu_flags_linux_reports():
    flags = set()
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            flags |= set(line.split(":", 1)[1].split())
    assert precision.cpu_bf16_native() == bool({"avx512_bf16", "amx_tile"} & flags)
    assert precision.cpu_info() == {"cpu_capability": torch.backends.cpu.get_cpu_capability(),
                                    "cpu_bf16_native": precision.cpu_bf16_native()}


def test_the_warning_is_for_a_cpu_without_native_bf16_only(monkeypatch):
    monkeypatch.setattr(precision, "cpu_bf16_native", lambda: False)
    msg = precision.bf16_slow_warning("cpu", "--dtype bf16")
    assert msg.startswith("--dtype bf16: ") and torch.backends.cpu.get_cpu_capability() in msg and "fp32" in msg
    assert precision.bf16_slow_warning("cuda:0", "--dtype bf16") is None  # GPUs are not this module's business
    monkeypatch.setattr(precision, "cpu_bf16_native", lambda: True)
    assert precision.bf16_slow_warning(torch.device("cpu"), "--dtype bf16") is None


def test_the_bf16_ops_benchmark_prints_every_operator(capsys):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_bf16_ops.py"
    spec = importlib.util.spec_from_file_location("bench_bf16_ops", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--threads", "1", "--repeats", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    info = precision.cpu_info()
    native = "yes" if info["cpu_bf16_native"] else "no"
    assert lines[0].startswith(f"CPU {info['cpu_capability']}, native bf16 {native}, 1 threads")
    rows = lines[2:]
    assert [r.split("  ")[0] for r in rows] == list(mod.cases())
    for r in rows:  # fp32 ms, GFLOP/s, bf16 ms, GFLOP/s, ratio: the ratio is the two times' quotient
        t32, _, t16, _, ratio = r.split()[-5:]
        assert float(ratio.rstrip("x")) == pytest.approx(float(t16) / float(t32), rel=0.05, abs=0.06)
    g = torch.Generator().manual_seed(1)  # the hand-made attention it times is SDPA's, to float32 rounding
    q, k, v = (torch.randn(2, 3, n, 8, generator=g) for n in (5, 7, 7))
    sdpa = torch.nn.functional.scaled_dot_product_attention(q, k, v)
    torch.testing.assert_close(mod.explicit_attention(q, k, v), sdpa)
