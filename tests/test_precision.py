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
    models = [line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
              if line.startswith("model name")]
    assert precision.cpu_info() == {"cpu_model": models[0] if models else precision.platform.processor() or None,
                                    "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                                    "cpu_bf16_native": precision.cpu_bf16_native()}


def test_the_cpu_model_falls_back_where_there_is_no_proc_cpuinfo(monkeypatch):
    def missing(self):
        raise FileNotFoundError(self)
    monkeypatch.setattr(Path, "read_text", missing)
    monkeypatch.setattr(precision.platform, "processor", lambda: "arm")
    assert precision.cpu_model() == "arm"
    monkeypatch.setattr(precision.platform, "processor", lambda: "")
    assert precision.cpu_model() is None


def test_the_warning_is_for_a_cpu_without_native_bf16_only(monkeypatch):
    monkeypatch.setattr(precision, "cpu_bf16_native", lambda: False)
    msg = precision.bf16_slow_warning("cpu", "--dtype bf16")
    assert msg.startswith("--dtype bf16: ") and torch.backends.cpu.get_cpu_capability() in msg and "fp32" in msg
    assert precision.bf16_slow_warning("cuda:0", "--dtype bf16") is None  # GPUs are not this module's business
    monkeypatch.setattr(precision, "cpu_bf16_native", lambda: True)
    assert precision.bf16_slow_warning(torch.device("cpu"), "--dtype bf16") is None
