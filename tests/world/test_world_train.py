"""`occtens train world`: the CLI end to end, exact resume (also after kill -9), 2-process gloo = 1 process,
the run folder's tokenizer record, and the loss pieces on hand-made cases."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from occtens.cli import main
from occtens.pretrained import CheckpointError
from occtens.presets import get_preset
from occtens.train.world_stage import progressive_scales, world_loss
from occtens.world import load_world
from occtens.world.config import WorldRecipe
from occtens.world.data import TokenWindows
from occtens.world.model import WorldBatch, WorldLogits
from occtens.world.prior import fit_pose_autoregression

REPO = Path(__file__).resolve().parents[2]


def _env():
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")


def _cmd(index, tok, out, *extra):
    return [sys.executable, "-m", "occtens.cli", "train", "world", "--preset", "tiny", "--data", str(index),
            "--tokenizer", str(tok), "--out", str(out), "--no-progress", "--no-tensorboard", *extra]


def _train_rows(run_dir):
    with open(Path(run_dir) / "metrics.csv") as f:
        return [r for r in csv.DictReader(f) if r["split"] == "train"]


def test_cli_trains_and_exports_a_loadable_model(tiny_runs, tmp_path, capsys):
    index, tok = tiny_runs
    out = tmp_path / "world"
    assert main(["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(tok), "--out",
                 str(out), "--no-progress", "--no-tensorboard"]) == 0
    assert "trained world to step 4" in capsys.readouterr().out
    model, tokenizer, motion = load_world(out)
    assert model.cfg.scales == tuple(tokenizer.cfg.scales) and model.cfg.motion_bins == tuple(motion.cfg.num_bins)
    assert not any(p.requires_grad for p in tokenizer.parameters())
    rows = _train_rows(out)
    assert {"acc_s1", "acc_s3", "acc_pose", "acc_pose_dtheta", "loss_occ", "loss_pose"} <= set(rows[-1])
    assert (out / "tokens" / "train" / "manifest.json").is_file() and (out / "tokenizer" / "config.json").is_file()


def test_resume_continues_exactly(tiny_runs, tmp_path):
    index, tok = tiny_runs
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(tok), "--out", str(a),
                 "--max-steps", "6", "--no-progress", "--no-tensorboard"]) == 0
    assert main(["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(tok), "--out", str(b),
                 "--max-steps", "6", "--no-progress", "--no-tensorboard", "--max-minutes", "0.000001"]) == 0
    assert len(_train_rows(b)) < len(_train_rows(a))
    assert main(["train", "world", "--data", str(index), "--tokenizer", str(tok), "--out", str(b), "--resume",
                 "--max-minutes", "60", "--no-progress", "--no-tensorboard"]) == 0
    wa, wb = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert [r["loss"] for r in _train_rows(a)] == [r["loss"] for r in _train_rows(b)]


@pytest.mark.slow
def test_kill_9_then_resume_equals_an_uninterrupted_run(tiny_runs, tmp_path):
    index, tok = tiny_runs
    extra = ["--max-steps", "150", "--set", "world_train.ckpt_every=10", "--set", "world_train.val_every=0"]
    ref = subprocess.run(_cmd(index, tok, tmp_path / "ref", *extra), env=_env(), capture_output=True, text=True,
                         timeout=600)
    assert ref.returncode == 0, ref.stderr[-2000:]
    run = tmp_path / "killed"
    proc = subprocess.Popen(_cmd(index, tok, run, *extra), env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    latest = run / "checkpoints" / "latest"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if latest.is_file() and int(latest.read_text().strip().split("_")[1]) >= 30:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert not (run / "model.safetensors").exists()
    res = subprocess.run(_cmd(index, tok, run, "--resume", "--max-steps", "150"), env=_env(), capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    wa, wb = load_file(tmp_path / "ref" / "model.safetensors"), load_file(run / "model.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.slow
def test_two_gloo_processes_follow_one_process(tiny_runs, tmp_path):
    index, tok = tiny_runs
    one = subprocess.run(_cmd(index, tok, tmp_path / "one", "--batch-size", "2"), env=_env(), capture_output=True,
                         text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          *_cmd(index, tok, tmp_path / "two", "--batch-size", "2")[1:]], env=_env(),
                         capture_output=True, text=True, timeout=600)
    assert two.returncode == 0, two.stderr[-3000:]
    wa, wb = load_file(tmp_path / "one" / "model.safetensors"), load_file(tmp_path / "two" / "model.safetensors")
    for k in wa:
        assert torch.allclose(wa[k], wb[k], atol=1e-5, rtol=1e-4), k


def test_another_tokenizer_is_refused(tiny_runs, tmp_path):
    index, tok = tiny_runs
    out = tmp_path / "world"
    assert main(["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(tok), "--out", str(out),
                 "--no-progress", "--no-tensorboard"]) == 0
    other = tmp_path / "tok2"
    assert main(["train", "tokenizer", "--preset", "tiny", "--data", str(index), "--out", str(other),
                 "--no-progress", "--no-tensorboard", "--set", "tokenizer_train.seed=7"]) == 0
    with pytest.raises(CheckpointError, match="not the one"):
        load_world(out, tokenizer_dir=other)
    # resuming the run with another tokenizer is refused before anything is written
    assert main(["train", "world", "--data", str(index), "--tokenizer", str(other), "--out", str(out), "--resume",
                 "--no-progress"]) == 1


def test_a_world_run_or_shipped_folder_gives_its_tokenizer(tiny_runs, tmp_path):
    """``--tokenizer`` naming a world run (the layout of shipped weights such as weights/cpu)
    trains on the tokenizer copy and motion tokenizer inside it: the same tokenizer checksum, the
    same motion tokenizer and the same token caches as naming the tokenizer run itself."""
    import json

    index, tok = tiny_runs
    first, second = tmp_path / "first", tmp_path / "second"
    for out, src in ((first, tok), (second, first)):
        assert main(["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(src), "--out",
                     str(out), "--no-progress", "--no-tensorboard"]) == 0
    rec = [json.loads((d / "run.json").read_text())["tokenizer"] for d in (first, second)]
    assert rec[1]["weights_sha256"] == rec[0]["weights_sha256"]
    assert rec[1]["source"] == str((first / "tokenizer").resolve())
    assert (second / "motion_tokenizer.json").read_bytes() == (tok / "motion_tokenizer.json").read_bytes()
    for split in ("train", "val"):
        a, b = (sorted((d / "tokens" / split / "scenes").iterdir()) for d in (first, second))
        assert [p.name for p in a] == [p.name for p in b] and a
        assert all(x.read_bytes() == y.read_bytes() for x, y in zip(a, b))
    load_world(second)


def test_progressive_scales_schedule():
    assert [progressive_scales(s, 3, 6) for s in range(8)] == [1, 1, 2, 2, 3, 3, 3, 3]
    assert progressive_scales(0, 4, 0) == 4


def test_world_loss_hand_computed():
    """Uniform logits: CE = log V per occupancy token; the pose CE is the sum of its three
    components (log 5 + log 4 + log 3) on valid frames only; accuracies count argmax hits."""
    import math
    from dataclasses import replace

    cfg = replace(get_preset("tiny").world, motion_bins=(5, 4, 3))
    B, T, L, V = 1, 2, cfg.occ_tokens_per_frame, cfg.codebook_size
    occ_logits = torch.zeros(B, T, L, V)
    occ_logits[..., 0] = 1e-6  # argmax 0 everywhere
    pose_logits = [torch.zeros(B, T, v) for v in cfg.motion_bins]
    batch = WorldBatch(occ=torch.zeros(B, T, L, dtype=torch.long), pose=torch.zeros(B, T, 3, dtype=torch.long),
                       pose_valid=torch.tensor([[False, True]]))
    batch.occ[0, 1, :] = 1  # frame 1 wrong everywhere
    loss, m = world_loss(WorldLogits((occ_logits, pose_logits)), batch, cfg, WorldRecipe(window=2))
    assert math.isclose(float(m["loss_occ"]), math.log(V), rel_tol=1e-5)
    s, n = m["loss_pose"]
    assert float(n) == 1 and math.isclose(float(s), math.log(60), rel_tol=1e-5)
    assert math.isclose(float(loss), math.log(V) + math.log(60) / 2, rel_tol=1e-5)  # pose: mean over all 2 frames
    assert float(m["acc_s1"]) == 0.5 and float(m["acc_pose"][0]) == 1.0


def test_pose_autoregression_is_fitted_once_and_kept_by_resume(tiny_runs, tmp_path):
    """A ``ego_priors.motion_prior_order`` 2 run fits its pose prior to the train cache's motions before the
    first step (what ``fit_pose_autoregression`` gives on them, not the constant-velocity start),
    saves it with the weights, and a resumed run keeps it (same weights as an uninterrupted run)."""
    index, tok = tiny_runs
    ar = ["--set", "world.ego_priors.motion_prior=true", "--set", "world.ego_priors.pose_head=gaussian",
          "--set", "world.ego_priors.motion_prior_order=2", "--max-steps", "4"]
    a, b = tmp_path / "a", tmp_path / "b"
    base = ["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(tok), "--no-progress",
            "--no-tensorboard"]
    assert main([*base, "--out", str(a), *ar]) == 0
    model, _, _ = load_world(a)
    ds = TokenWindows(a / "tokens" / "train", window=4, lags=2)
    want, rep = fit_pose_autoregression(ds.scene_motions(), 2)
    assert rep["rows"] > 0 and not np.allclose(want[:3], np.eye(3))
    assert torch.allclose(model.pose_ar, torch.from_numpy(want).float(), atol=1e-5)
    item = ds[1]  # lag j of frame t is frame t - j of the scene, the scene's first frame before its start
    pose, _ = ds.scene_motions()[ds.windows[1][0]]
    t0 = ds.windows[1][1]
    for t in range(4):
        for j in (1, 2):
            assert item["pose_lags"][t, j - 1].tolist() == pose[max(t0 + t - j, 0)].tolist()
    assert main([*base, "--out", str(b), *ar, "--max-minutes", "0.000001"]) == 0
    assert main(["train", "world", "--data", str(index), "--tokenizer", str(tok), "--out", str(b), "--resume",
                 "--max-minutes", "60", "--no-progress", "--no-tensorboard"]) == 0
    wa, wb = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    assert "pose_ar" in wa and all(torch.equal(wa[k], wb[k]) for k in wa)
