"""2-process gloo DDP (torchrun) follows the single-process run on the same global batch.

Why equality is to a tight tolerance and not bit-exact: both runs update on the mean gradient of
the *same* 4 samples per step (the sampler gives rank r positions r, r+2, ... of the same seeded
permutation, so the two ranks' batches of 2 together are the single process's batch of 4), but
the single process sums 4 per-sample gradients in one reduction while DDP sums 2 on each rank and
then all-reduces and divides by 2: float addition is not associative, so the last bits differ
(~1e-8 here), and AdamW carries that round-off forward. Everything else (initial weights, data
order, learning rates, clipping) is identical by construction, which a tolerance of 1e-6 on the
weights after 5 steps checks (a wrong sampler, loss averaging or lr would differ at ~1e-2).
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_toy_stage import ToyStage  # noqa: E402

from occtens.train.config import TrainConfig  # noqa: E402
from occtens.train.trainer import Trainer, seed_everything  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).resolve().parent / "train_ddp_worker.py"


def _rows(run_dir):
    with open(Path(run_dir) / "metrics.csv") as f:
        return list(csv.DictReader(f))


def _torchrun(run_dir, steps, batch, *extra):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(WORKER),
         str(run_dir), str(steps), str(batch), *map(str, extra)],
        env=env, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]


def _cfg(steps, batch):
    """The worker's exact settings."""
    return TrainConfig(batch_size=batch, lr=1e-2, warmup_steps=1, max_steps=steps, log_every=1, val_every=0,
                       ckpt_every=1000, num_workers=0, grad_clip=1.0, device="cpu")


def _assert_follows_single_process(single_dir, ddp_dir, cfg):
    """Weights within 1e-6 of the single-process run (and moved far more), the same per-step train losses."""
    a, b = load_file(single_dir / "model.safetensors"), load_file(ddp_dir / "model.safetensors")
    seed_everything(cfg.seed)  # the trainer seeds this way before build_model: the initial weights
    init = ToyStage().build_model().state_dict()
    assert set(a) == set(b) == set(init)
    moved = 0.0
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=1e-6)
        moved = max(moved, (a[k] - init[k]).abs().max().item())
    assert moved > 1e-3  # training moved the weights far more than the tolerance
    # logged train losses and gradient norms per step agree (over the same 4 samples, reduced as sums / counts)
    for key in ("loss", "grad_norm"):
        ra = {r["step"]: float(r[key]) for r in _rows(single_dir) if r["split"] == "train"}
        rb = {r["step"]: float(r[key]) for r in _rows(ddp_dir) if r["split"] == "train"}
        assert set(ra) == set(rb) == {str(s) for s in range(1, cfg.max_steps + 1)}
        for s in ra:
            assert rb[s] == pytest.approx(ra[s], rel=1e-5), (key, s)


@pytest.fixture(scope="module")
def single_process_run(tmp_path_factory):
    """The reference: one process, the global batch of 4 in one pass, 5 steps (one epoch of 20 samples)."""
    cfg = _cfg(5, 4)
    run_dir = tmp_path_factory.mktemp("single")
    Trainer(ToyStage(n_train=20, n_val=7), cfg, run_dir, progress=False, tensorboard=False).fit()
    return run_dir, cfg


def test_two_process_ddp_equals_single_process(tmp_path, single_process_run):
    single, cfg = single_process_run
    _torchrun(tmp_path / "ddp", cfg.max_steps, cfg.batch_size)
    _assert_follows_single_process(single, tmp_path / "ddp", cfg)
    # validation: 7 samples shard 4 + 3 over the ranks; the sum / count reduction gives the same mse
    # as the single process (a mean of the two rank means would not)
    va = [float(r["mse"]) for r in _rows(single) if r["split"] == "val"]
    vb = [float(r["mse"]) for r in _rows(tmp_path / "ddp") if r["split"] == "val"]
    assert len(va) == len(vb) == 1 and vb[0] == pytest.approx(va[0], rel=1e-5)
    # the DDP checkpoint holds both ranks' RNG states
    st = load_checkpoint_of(tmp_path / "ddp")
    assert st["world_size"] == 2 and len(st["ranks"]) == 2
    assert not torch.equal(st["ranks"][0]["rng"]["torch"], st["ranks"][1]["rng"]["torch"])


def test_two_process_gradient_accumulation_equals_single_process(tmp_path, single_process_run):
    """Global batch 4 as 2 ranks x 2 micro-batches of 1: rank r's micro-batches j = 2i, 2i+1 of step i
    are positions 4i + r and 4i + 2 + r, together the single process's batch i; each loss divided by
    2 and DDP's average over 2 ranks make the update the mean gradient over those 4 samples (the
    logged gradient norm would double without the division)."""
    single, cfg = single_process_run
    _torchrun(tmp_path / "accum", cfg.max_steps, cfg.batch_size, "--grad-accum", 2)
    _assert_follows_single_process(single, tmp_path / "accum", cfg)
    st = load_checkpoint_of(tmp_path / "accum")
    # the position counts micro-batches: 5 steps x 2 = all 10 of each rank's epoch (10 samples each)
    assert st["train_config"]["grad_accum"] == 2 and (st["epoch"], st["batch_in_epoch"]) == (0, 10)


def load_checkpoint_of(run_dir):
    from occtens.train.checkpoint import latest_checkpoint, load_checkpoint

    return load_checkpoint(latest_checkpoint(Path(run_dir) / "checkpoints"))


@pytest.mark.slow
def test_two_process_checkpoint_resumes_in_one_process(tmp_path):
    """The data position counts global batches, so a 2-process run stopped at step 3 continues in
    one process on exactly the batches the single-process run sees (20 samples / 4 = 5 per epoch:
    steps 4-7 cross into epoch 1's reshuffled order)."""
    steps, batch = 7, 4
    _torchrun(tmp_path / "mixed", steps, batch, "--stop-at", 3)
    cfg = _cfg(steps, batch)
    with pytest.warns(UserWarning, match="resuming a 2-process checkpoint with 1 processes"):
        Trainer(ToyStage(n_train=20, n_val=7), cfg, tmp_path / "mixed", resume=True, progress=False,
                tensorboard=False).fit()
    Trainer(ToyStage(n_train=20, n_val=7), cfg, tmp_path / "single", progress=False, tensorboard=False).fit()
    a, b = load_file(tmp_path / "single" / "model.safetensors"), load_file(tmp_path / "mixed" / "model.safetensors")
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=1e-6)
