"""Real process deaths: SIGKILL mid-run and SIGTERM, then --resume, against an uninterrupted run.

The toy worker sleeps 10 ms per step so that the signal lands mid-run; all three runs are
subprocesses with the same environment, so the only difference is the interruption. SIGKILL
gives the process no chance to clean up (it may die inside a checkpoint save): the resumed run
continues from the last complete checkpoint. SIGTERM is a normal stop: finish the step,
write a final checkpoint, exit 0.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from occtens.train.checkpoint import latest_checkpoint, load_checkpoint

WORKER = Path(__file__).resolve().parent / "train_kill_worker.py"
REPO = Path(__file__).resolve().parents[2]
STEPS = 60


def _env():
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")


def _run(run_dir, *extra, timeout=120):
    return subprocess.run([sys.executable, str(WORKER), str(run_dir), str(STEPS), *extra], env=_env(),
                          capture_output=True, text=True, timeout=timeout)


def _start_and_signal(run_dir, sig, after_step, *extra, group=False):
    """Start the worker, send ``sig`` once it checkpointed ``after_step``: to it alone, or with ``group`` to its
    whole process group (its DataLoader workers too, as Ctrl-C in a terminal or Slurm's scancel does)."""
    proc = subprocess.Popen([sys.executable, str(WORKER), str(run_dir), str(STEPS), *extra], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=group)
    latest = Path(run_dir) / "checkpoints" / "latest"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if latest.is_file() and int(latest.read_text().strip().split("_")[1]) >= after_step:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the worker finished before it could be interrupted"
    if group:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    return proc.returncode, out, err


def _steps(run_dir):
    with open(Path(run_dir) / "metrics.csv") as f:
        return [(r["step"], r["split"]) for r in csv.DictReader(f)]


def _uninterrupted(tmp_path_factory, *extra):
    d = tmp_path_factory.mktemp("ref")
    p = _run(d, *extra)
    assert p.returncode == 0 and f"STOPPED max_steps {STEPS}" in p.stdout, p.stderr[-2000:]
    return load_file(d / "model.safetensors"), d


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return _uninterrupted(tmp_path_factory)


@pytest.fixture(scope="module")
def reference_accum(tmp_path_factory):
    return _uninterrupted(tmp_path_factory, "--grad-accum", "2")


def _assert_same(reference, run_dir):
    ref, ref_dir = reference
    got = load_file(Path(run_dir) / "model.safetensors")
    for k in ref:
        assert torch.equal(ref[k], got[k]), f"{k} differs from the uninterrupted run"
    a = load_checkpoint(latest_checkpoint(ref_dir / "checkpoints"))
    b = load_checkpoint(latest_checkpoint(Path(run_dir) / "checkpoints"))
    for pid, st in a["optimizer"]["state"].items():
        for k, v in st.items():
            assert torch.equal(v, b["optimizer"]["state"][pid][k])
    steps = _steps(run_dir)
    assert len(steps) == len(set(steps)), "metrics.csv has duplicated steps after the resume"
    ref_rows, rows = _train_losses(ref_dir), _train_losses(run_dir)
    # every step the uninterrupted run logged, with the same value (a SIGTERM stop adds its own row)
    assert set(ref_rows) <= set(rows) and len(rows) - len(ref_rows) <= 1
    assert all(rows[s] == ref_rows[s] for s in ref_rows)


def _train_losses(run_dir):
    with open(Path(run_dir) / "metrics.csv") as f:
        return {r["step"]: r["loss"] for r in csv.DictReader(f) if r["split"] == "train"}


@pytest.mark.slow
def test_sigkill_then_resume_is_bit_exact(reference, tmp_path):
    rc, _, _ = _start_and_signal(tmp_path, signal.SIGKILL, after_step=14)
    assert rc == -signal.SIGKILL
    killed_at = load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))["step"]
    assert 14 <= killed_at < STEPS and not (tmp_path / "model.safetensors").exists()
    p = _run(tmp_path, "--resume")
    assert p.returncode == 0 and f"STOPPED max_steps {STEPS}" in p.stdout, p.stderr[-2000:]
    _assert_same(reference, tmp_path)


@pytest.mark.slow
def test_sigterm_is_a_clean_resumable_stop(reference, tmp_path):
    rc, out, err = _start_and_signal(tmp_path, signal.SIGTERM, after_step=7)
    assert rc == 0, err[-2000:]
    assert "STOPPED signal" in out
    stopped = int(out.split("STOPPED signal")[1].split()[0])
    # the stop wrote a final checkpoint at the step it stopped on, and exported the model
    assert load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))["step"] == stopped < STEPS
    assert (tmp_path / "model.safetensors").exists()
    p = _run(tmp_path, "--resume")
    assert p.returncode == 0 and f"STOPPED max_steps {STEPS}" in p.stdout, p.stderr[-2000:]
    _assert_same(reference, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_to_the_process_group_with_loader_workers_is_a_clean_stop(tmp_path, sig):
    """Ctrl-C in a terminal (SIGINT) and Slurm's scancel (SIGTERM) signal every process of the job, the
    DataLoader workers too: the run still finishes its step, checkpoints it and exports the model (before
    the workers ignored them, a killed worker made the main process raise instead)."""
    rc, out, err = _start_and_signal(tmp_path, sig, 7, "--workers", "1", group=True)
    assert rc == 0, err[-2000:]
    assert "STOPPED signal" in out and "killed by signal" not in err
    stopped = int(out.split("STOPPED signal")[1].split()[0])
    assert load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))["step"] == stopped < STEPS
    assert (tmp_path / "model.safetensors").exists()


@pytest.mark.slow
def test_sigkill_with_gradient_accumulation_then_resume_is_bit_exact(reference_accum, tmp_path):
    """Batch 4 as 2 micro-batches of 2 (dropout on, a mask per micro-batch): the checkpoint's position
    counts micro-batches and its RNG state sits between steps, so the resumed run is the uninterrupted one."""
    rc, _, _ = _start_and_signal(tmp_path, signal.SIGKILL, 14, "--grad-accum", "2")
    assert rc == -signal.SIGKILL
    state = load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))
    assert 14 <= state["step"] < STEPS and state["train_config"]["grad_accum"] == 2
    p = _run(tmp_path, "--resume", "--grad-accum", "2")
    assert p.returncode == 0 and f"STOPPED max_steps {STEPS}" in p.stdout, p.stderr[-2000:]
    _assert_same(reference_accum, tmp_path)
