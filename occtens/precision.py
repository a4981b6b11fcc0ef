"""Whether bf16 pays on this CPU: :func:`cpu_bf16_native`, :func:`cpu_info`, :func:`bf16_slow_warning`.

bf16 autocast on a CPU pays only where the CPU has bf16 instructions: AVX512-BF16 or AMX on x86
(the development machine's: there bf16 matmuls ran 4-8x faster than float32), the bf16 extension
on Arm. AVX-512 without them emulates bf16 at a few times float32's cost; AVX2 falls back to
reference loops: on a two-core AMD EPYC (AVX2, torch 2.13) a 512^3 bf16 matmul ran at 1.2 GFLOP/s
against 80 in float32, a bf16-autocast linear 13x and a 3x3 convolution 78x slower than float32
(``benchmarks/bench_bf16_ops.py``). The trainer and ``occtens bench latency`` say so before such a run (and the JSON records it) instead of leaving
the user with a run that is hours slower for no visible reason. CUDA is not checked here: every
GPU the paper preset targets has bf16.
"""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Any

import torch

__all__ = ["cpu_bf16_native", "cpu_model", "cpu_info", "cpu_label", "bf16_slow_warning"]


def cpu_bf16_native() -> bool:
    """True where this CPU has bf16 instructions (module docstring), as PyTorch's cpuinfo reads them."""
    cpu = torch.cpu
    if any(getattr(cpu, f, lambda: False)() for f in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")):
        return True
    if platform.machine().lower() in ("aarch64", "arm64"):  # oneDNN's check there is the bf16 extension
        try:
            return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):  # a build without oneDNN
            return False
    return False


def cpu_model() -> str | None:
    """The CPU's model name as Linux reports it (``/proc/cpuinfo``'s "model name", e.g. "AMD EPYC"), else
    :func:`platform.processor`'s, else None: latency figures from two machines compare only when a reader
    can tell they are one kind of CPU, and the vector capability alone does not say that."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:  # not Linux
        pass
    return platform.processor() or None


def cpu_info() -> dict[str, Any]:
    """The CPU facts a latency figure depends on: its model name, PyTorch's vector capability and native bf16."""
    return {"cpu_model": cpu_model(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cpu_bf16_native": cpu_bf16_native()}


def cpu_label(info: dict[str, Any]) -> str:
    """":func:`cpu_info`'s facts as benchmarks print them: "CPU AVX2, native bf16 no"."""
    return f"CPU {info['cpu_capability']}, native bf16 {'yes' if info['cpu_bf16_native'] else 'no'}"


def bf16_slow_warning(device: torch.device | str, what: str) -> str | None:
    """The warning for ``what`` (e.g. "--precision bf16") in bf16 on ``device``, or None where bf16 is fine."""
    if torch.device(device).type != "cpu" or cpu_bf16_native():
        return None
    return (f"{what}: this CPU has no native bf16 (PyTorch capability {torch.backends.cpu.get_cpu_capability()}, "
            "no AVX512-BF16 / AMX), so bf16 matmuls and convolutions run emulated or in fallback loops, "
            "from a few to tens of times slower than float32; use fp32 here")
