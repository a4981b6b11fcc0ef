"""scripts/gpu_check.sh: what can run without a GPU, so the prepared GPU check cannot rot.

Fast: the refusal without CUDA (shell and Python), the projection against hand-computed hours, and
the measuring functions on the CPU at the tiny preset. Slow: the whole ``--dry-run``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "gpu_check.sh"
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")


def _module():
    spec = importlib.util.spec_from_file_location("gpu_check", REPO / "scripts" / "gpu_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _env() -> dict[str, str]:
    return dict(os.environ, OMP_NUM_THREADS="1", OCCTENS_PYTHON=sys.executable)


@no_cuda
def test_without_cuda_the_shell_script_fails_clearly(tmp_path):
    p = subprocess.run(["bash", str(SCRIPT), "--out", str(tmp_path / "o")], env=_env(), capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and "sees CUDA" in p.stderr and "--dry-run" in p.stderr
    assert not (tmp_path / "o").exists()  # refused before anything ran


@no_cuda
def test_without_cuda_the_python_part_fails_clearly_and_says_so_in_the_json(tmp_path, capsys):
    assert _module().main(["--out", str(tmp_path)]) == 2
    assert "CUDA is not available" in capsys.readouterr().err
    res = json.loads((tmp_path / "gpu_check.json").read_text())
    assert "CUDA is not available" in res["error"] and res["sections"] == {}
    assert res["environment"]["cuda_available"] is False and res["environment"]["cpu_cores"] == os.cpu_count()


def test_projection_is_steps_times_the_step_at_the_per_gpu_batch():
    gc = _module()
    steps = {"tokenizer": [{"batch": 1, "seconds_per_step": 0.5}, {"batch": 2, "seconds_per_step": 0.9}],
             "world": [{"batch": 1, "error": "out of memory"}]}
    proj = gc.projection("paper", steps)
    # the paper recipe: global batch 8 on 8 GPUs = batch 1 per GPU, 100 000 steps
    assert proj["tokenizer"]["per_gpu_batch"] == 1 and proj["tokenizer"]["max_steps"] == 100_000
    assert proj["tokenizer"]["hours"] == pytest.approx(100_000 * 0.5 / 3600)
    assert proj["world"]["hours"] is None and "batch 1" in proj["world"]["why"]
    text = gc.summary_text({"mode": "cuda", "preset": "paper", "seconds": 1.0, "environment": {"gpu": "X"},
                            "sections": {"train_steps": steps, "projection": proj}, "errors": {"latency": "boom"}})
    assert "train tokenizer batch 2" in text and "train world batch 1: out of memory" in text
    assert f"projected tokenizer recipe on 8 GPUs: {100_000 * 0.5 / 3600:.1f} h" in text
    assert "section latency failed: boom" in text


def test_measurements_run_on_the_cpu_at_the_tiny_preset():
    gc = _module()
    cpu = torch.device("cpu")
    steps = gc.train_steps("tiny", cpu, [1, 2], 1, gc.Budget(120), precision="fp32")
    for stage in ("tokenizer", "world"):
        assert [r["batch"] for r in steps[stage]] == [1, 2]
        for r in steps[stage]:
            assert "error" not in r, r
            assert r["seconds_per_step"] > 0 and r["peak_memory_gib"] is None  # no CUDA memory on the CPU
    assert steps["tokenizer"][1]["frames_per_s"] == pytest.approx(2 / steps["tokenizer"][1]["seconds_per_step"])
    lat = gc.latency("tiny", cpu, ["fp32"], [1], 0, 1, gc.Budget(120))
    assert len(lat) == 1 and lat[0]["batch"] == 1 and lat[0]["device"] == "cpu"
    assert lat[0]["total_s"] > 0 and "ntp_ratio" in lat[0] and "gflop_by_op" not in lat[0]
    # a spent budget skips, and says so, instead of running past the limit
    assert gc.latency("tiny", cpu, ["fp32"], [1], 0, 1, gc.Budget(0))[0]["skipped"] == "time budget spent"
    assert gc.latency_compiled("tiny", cpu, ["fp32"], [1], 1, gc.Budget(0))[0]["skipped"] == "time budget spent"


def test_compile_regions_covers_the_blocks_the_generation_steps_call():
    """Regional torch.compile: the tokenizer's encoder and decoder and every block of the three stacks
    (a compiled model ``forward`` would miss the step methods the generation loop calls)."""
    from occtens.bench.latency import forecast_setup

    gc = _module()
    su = forecast_setup("tiny", batch=1)
    blocks = sum(len(getattr(su.model, n).blocks) for n in ("temporal", "spatial", "generation")
                 if getattr(su.model, n) is not None)
    assert gc.compile_regions(su.tok, su.model, "eager") == 2 + blocks
    assert all(b._compiled_call_impl is not None for b in su.model.generation.blocks)


@pytest.mark.slow
def test_dry_run_runs_every_section_in_under_two_minutes(tmp_path):
    t0 = time.monotonic()
    p = subprocess.run(["bash", str(SCRIPT), "--dry-run", "--out", str(tmp_path)], env=_env(), capture_output=True,
                       text=True, timeout=300)
    took = time.monotonic() - t0
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((tmp_path / "gpu_check.json").read_text())
    assert res["errors"] == {} and res["preset"] == "tiny"
    assert set(res["sections"]) == {"cuda_tests", "latency", "train_steps", "projection", "latency_compiled"}
    # every CUDA test is collected (and skips here): tokenizer, world model, bf16, cached generation,
    # NCCL, token cache, and the tokenizer loss's host-sync test
    assert res["sections"]["cuda_tests"]["failed"] == 0 and res["sections"]["cuda_tests"]["skipped"] >= 7
    # eager at each dtype and batch; torch.compile at each dtype (batch 1 only in the rehearsal: compiling is
    # the slow part on a CPU; the GPU run compiles at batch 1 and 8 like the eager rows)
    for name, settings in (("latency", {("fp32", 1), ("fp32", 2), ("bf16", 1), ("bf16", 2)}),
                           ("latency_compiled", {("fp32", 1), ("bf16", 1)})):
        assert {(r["dtype"], r["batch"]) for r in res["sections"][name]} == settings, name
        assert all("total_s" in r for r in res["sections"][name]), res["sections"][name]
    compiled = res["sections"]["latency_compiled"]
    assert all(r["compile_s"] > 0 and "speedup_vs_eager" in r and "backend='eager'" in r["compile"] for r in compiled)
    assert res["environment"]["cpu"] and res["environment"]["device"] == "cpu"
    text = (tmp_path / "summary.txt").read_text()
    assert "occtens GPU check" in text and "latency compiled bf16 batch 1: total" in text
    assert took < 120
