"""The tokenizer stage on the tiny preset and a tiny generated dataset: CLI, outputs, resume, errors."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_tiny_data import make_tiny_index  # noqa: E402

from occtens.cli import main as occtens_main  # noqa: E402
from occtens.config import to_dict  # noqa: E402
from occtens.data.index import Frame, Scene, SceneIndex  # noqa: E402
from occtens.data.poses import relative_motions  # noqa: E402
from occtens.eval.cli import load_recon_model  # noqa: E402
from occtens.grid import get_grid  # noqa: E402
from occtens.presets import tiny  # noqa: E402
from occtens.tokenizer import load_tokenizer  # noqa: E402
from occtens.tokenizer.motion import MotionTokenizer  # noqa: E402
from occtens.train.checkpoint import CheckpointError, checkpoint_model, latest_checkpoint, load_checkpoint  # noqa: E402
from occtens.train.tokenizer_stage import TokenizerStage, load_recipe  # noqa: E402
from occtens.train.trainer import Trainer  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny_index(tmp_path_factory) -> Path:
    return make_tiny_index(tmp_path_factory.mktemp("tinydata"), tiny().tokenizer.grid_spec())


def _rows(run_dir):
    with open(Path(run_dir) / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_cli_trains_two_steps_and_exports(tiny_index, tmp_path, capsys):
    out = tmp_path / "run"
    rc = occtens_main(["train", "tokenizer", "--preset", "tiny", "--data", str(tiny_index), "--out", str(out),
                       "--max-steps", "2", "--no-progress", "--no-tensorboard"])
    assert rc == 0, capsys.readouterr().err
    assert "trained tokenizer to step 2 (stopped by max_steps)" in capsys.readouterr().out
    # the exported model: what load_tokenizer(RUN_DIR) reads, equal to the final checkpoint's weights
    tok = load_tokenizer(out, expected_config=tiny().tokenizer)
    ck = load_checkpoint(latest_checkpoint(out / "checkpoints"))
    assert ck["step"] == 2
    for k, v in tok.state_dict().items():
        assert torch.equal(v, ck["model"][k]), k
    labels = torch.from_numpy(np.load(Path(tiny_index).parent / "gts/scene-0000/scene-0000-t0/labels.npz")["semantics"])
    assert tok.decode_labels(tok.indices_to_fhat(tok.encode(labels[None]))).shape == (1, 32, 32, 4)
    # the motion tokenizer was fitted on the train split's motions: they all lie inside its ranges
    mt = MotionTokenizer.load(out / "motion_tokenizer.json")
    index = SceneIndex.load(tiny_index)
    m = np.concatenate([relative_motions(s.ego2global_array())[1:] for s in index.split_scenes("train")])
    assert np.all(m >= mt.range_min) and np.all(m <= mt.range_max)
    assert (out / "motion_tokenizer_report.json").is_file() and (out / "run.json").is_file()
    # logs: per-step train rows (loss parts, per-scale usage) and a val row with recon mIoU / IoU
    rows = _rows(out)
    train = [r for r in rows if r["split"] == "train"]
    val = [r for r in rows if r["split"] == "val"]
    assert [r["step"] for r in train] == ["1", "2"]
    for key in ("loss", "ce", "lovasz", "geo_scal", "sem_scal", "vq", "acc", "acc_occupied", "usage_s0", "usage_s2"):
        assert np.isfinite(float(train[-1][key])), key
    assert len(val) == 1 and val[0]["step"] == "2"
    assert 0.0 <= float(val[0]["miou"]) <= 100.0 and 0.0 <= float(val[0]["iou"]) <= 100.0
    assert 0.0 < float(val[0]["codebook_usage"]) <= 1.0


def _task(index_path, **recipe_kw):
    p = tiny()
    recipe = dataclasses.replace(p.tokenizer_recipe, **recipe_kw)
    return TokenizerStage(p.tokenizer, SceneIndex.load(index_path), recipe=recipe, motion_cfg=p.motion,
                         index_path=index_path), p


def test_resume_is_bit_exact_with_dead_code_restarts(tiny_index, tmp_path):
    """restart_every=3, stop at 2: the restart at step 3 needs the usage counts and residual bank of

    steps 1-2, which live outside the model's state_dict (stage state, saved per rank)."""
    stage, p = _task(tiny_index, restart_every=3)
    cfg = dataclasses.replace(p.tokenizer_train, max_steps=4, ckpt_every=100, val_every=0, log_every=1)
    Trainer(stage, cfg, tmp_path / "full", progress=False, tensorboard=False).fit()
    t1, _ = _task(tiny_index, restart_every=3)
    Trainer(t1, cfg, tmp_path / "split", progress=False, tensorboard=False).fit(stop_at_step=2)
    t2, _ = _task(tiny_index, restart_every=3)
    Trainer(t2, cfg, tmp_path / "split", progress=False, tensorboard=False, resume=True).fit()
    a, b = load_file(tmp_path / "full" / "model.safetensors"), load_file(tmp_path / "split" / "model.safetensors")
    for k in a:
        assert torch.equal(a[k], b[k]), k
    restarted = [float(r["codes_restarted"]) for r in _rows(tmp_path / "full") if r.get("codes_restarted")]
    assert len(restarted) == 1  # logged at the step-3 restart only
    assert max(restarted) > 0  # restarts did happen (a 64-code book on a tiny batch has dead codes)


def test_quantizer_warmup_schedule_is_logged_and_resumes_exactly(tiny_index, tmp_path):
    """quantizer_warmup=3: the decoder input's mix is 1/3, 2/3, 1, 1 over steps 1-4 (a function of the
    step alone), a run stopped at 2 and resumed equals the uninterrupted one, and the warm-up does
    change training (the weights differ from a run without it)."""
    from occtens.train.tokenizer_stage import quantizer_warmup_mix

    assert [quantizer_warmup_mix(s, 3) for s in range(5)] == [1 / 3, 2 / 3, 1.0, 1.0, 1.0]
    assert quantizer_warmup_mix(0, 0) == 1.0
    p = tiny()
    cfg = dataclasses.replace(p.tokenizer_train, max_steps=4, ckpt_every=100, val_every=0, log_every=1)
    runs = {}
    for name, warm in (("full", 3), ("plain", 0)):
        stage, _ = _task(tiny_index, quantizer_warmup=warm)
        Trainer(stage, cfg, tmp_path / name, progress=False, tensorboard=False).fit()
        runs[name] = load_file(tmp_path / name / "model.safetensors")
    mix = [float(r["quantizer_mix"]) for r in _rows(tmp_path / "full") if r["split"] == "train"]
    np.testing.assert_allclose(mix, [1 / 3, 2 / 3, 1.0, 1.0])
    assert "quantizer_mix" not in _rows(tmp_path / "plain")[0]
    t1, _ = _task(tiny_index, quantizer_warmup=3)
    Trainer(t1, cfg, tmp_path / "split", progress=False, tensorboard=False).fit(stop_at_step=2)
    t2, _ = _task(tiny_index, quantizer_warmup=3)
    Trainer(t2, cfg, tmp_path / "split", progress=False, tensorboard=False, resume=True).fit()
    b = load_file(tmp_path / "split" / "model.safetensors")
    for k in runs["full"]:
        assert torch.equal(runs["full"][k], b[k]), k
    assert any(not torch.equal(runs["full"][k], runs["plain"][k]) for k in runs["full"])


def test_random_bev_symmetry_draws_all_eight_and_keeps_columns():
    from occtens.train.tokenizer_stage import random_bev_symmetry

    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 18, (1, 5, 5, 3), generator=g, dtype=torch.uint8)
    square = [torch.rot90(x[0], k, (0, 1)) for k in range(4)]
    group = square + [torch.flip(v, (0,)) for v in square]  # the 8 symmetries, built independently
    seen = set()
    for _ in range(200):
        y = random_bev_symmetry(x, generator=g)[0]
        hits = [i for i, v in enumerate(group) if torch.equal(v, y)]
        assert hits, "not a symmetry of the square"
        seen.add(hits[0])
        assert y[2, 2].tolist() == x[0, 2, 2].tolist()  # the centre column stays put, heights untouched
    assert seen == set(range(8))


def test_resume_is_bit_exact_with_augmentation(tiny_index, tmp_path):
    stage, p = _task(tiny_index, augment=True)
    cfg = dataclasses.replace(p.tokenizer_train, max_steps=4, ckpt_every=100, val_every=0, log_every=1)
    Trainer(stage, cfg, tmp_path / "full", progress=False, tensorboard=False).fit()
    Trainer(_task(tiny_index, augment=True)[0], cfg, tmp_path / "split", progress=False, tensorboard=False).fit(stop_at_step=2)
    Trainer(_task(tiny_index, augment=True)[0], cfg, tmp_path / "split", progress=False, tensorboard=False,
            resume=True).fit()
    plain = Trainer(_task(tiny_index)[0], cfg, tmp_path / "plain", progress=False, tensorboard=False)
    plain.fit()
    a, b = load_file(tmp_path / "full" / "model.safetensors"), load_file(tmp_path / "split" / "model.safetensors")
    c = load_file(tmp_path / "plain" / "model.safetensors")
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert any(not torch.equal(a[k], c[k]) for k in a)  # the augmentation did change what was trained on


def _one() -> Scene:
    """A one-frame scene in no split (an index needs a scene; the splits stay empty)."""
    return Scene("s", [Frame("t", 0, "gts/s/t/labels.npz", np.eye(4))])


def test_grid_mismatch_is_a_clear_error(tmp_path):
    idx = SceneIndex(grid=get_grid("occ3d-nuscenes"), label_format="occ3d", root=str(tmp_path), scenes=[_one()],
                     splits={"train": [], "val": []})
    path = idx.save(tmp_path / "index.json")
    with pytest.raises(ValueError, match=r"index.json: data grid .* does not fit the tokenizer \(grid .*: shape \(200, 200, 16\)"):
        TokenizerStage(tiny().tokenizer, SceneIndex.load(path), index_path=path)


def test_eval_recon_reads_a_mid_run_checkpoint(tiny_index, tmp_path, capsys):
    """`occtens eval recon --checkpoint RUN/checkpoints/step_N` scores that checkpoint's weights: after
    2 steps it reports what the exported model (the same weights) reports; after a 3rd step the
    step-2 checkpoint, still kept, loads its own weights, not the newer ones."""
    out = tmp_path / "run"
    common = ["train", "tokenizer", "--preset", "tiny", "--data", str(tiny_index), "--out", str(out), "--no-progress",
              "--no-tensorboard"]
    assert occtens_main(common + ["--max-steps", "2"]) == 0
    step2 = latest_checkpoint(out / "checkpoints")

    def recon(ckpt, name):
        assert occtens_main(["eval", "recon", "--checkpoint", str(ckpt), "--data", str(tiny_index),
                             "--out", str(tmp_path / name), "--no-progress"]) == 0, capsys.readouterr().err
        rep = json.loads((tmp_path / name).read_text())
        assert rep["checkpoint"] == str(ckpt)
        return {k: rep[k] for k in ("miou", "iou", "per_class_iou", "pred_voxels", "codebook_usage")}

    assert recon(step2, "step2.json") == recon(out, "exported.json")
    assert occtens_main(common + ["--max-steps", "3", "--resume"]) == 0
    step3 = latest_checkpoint(out / "checkpoints")
    assert step3 != step2 and step2.is_dir()
    w2, w3 = (load_recon_model(p).state_dict() for p in (step2, step3))
    assert all(torch.equal(v, load_checkpoint(step2)["model"][k]) for k, v in w2.items())
    assert any(not torch.equal(v, w3[k]) for k, v in w2.items())
    # a checkpoint of another stage, or a damaged one, is refused naming the folder / file
    with pytest.raises(CheckpointError, match=f"{step2}: a checkpoint of the 'tokenizer' stage, not of 'world'"):
        checkpoint_model(step2, "world")
    state = step2 / "state.pt"
    state.write_bytes(state.read_bytes()[:-10])
    assert occtens_main(["eval", "recon", "--checkpoint", str(step2), "--data", str(tiny_index),
                         "--out", str(tmp_path / "bad.json"), "--no-progress"]) == 1
    assert f"{state}: " in capsys.readouterr().err and not (tmp_path / "bad.json").exists()


def test_empty_train_split_is_a_clear_cli_error(tmp_path, capsys):
    grid = tiny().tokenizer.grid_spec()
    path = SceneIndex(grid=grid, label_format="occ3d", root=str(tmp_path / "data"), scenes=[_one()],
                      splits={"train": [], "val": []}).save(tmp_path / "index.json")
    rc = occtens_main(["train", "tokenizer", "--preset", "tiny", "--data", str(path), "--out", str(tmp_path / "r"),
                       "--no-progress", "--no-tensorboard"])
    err = capsys.readouterr().err
    assert rc == 1 and "split 'train' of" in err and "is empty" in err


def test_missing_split_is_named(tiny_index, tmp_path, capsys):
    rc = occtens_main(["train", "tokenizer", "--preset", "tiny", "--data", str(tiny_index), "--out", str(tmp_path),
                       "--val-split", "test", "--no-progress"])
    assert rc == 1 and "has no split 'test'" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_under_torchrun_two_processes(tiny_index, tmp_path):
    """``torchrun -m occtens.cli train tokenizer`` on 2 gloo processes, then a resume to more steps."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    base = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m",
            "occtens.cli", "train", "tokenizer", "--preset", "tiny", "--data", str(tiny_index),
            "--out", str(tmp_path / "run"), "--no-progress"]
    p = subprocess.run(base + ["--max-steps", "2"], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    p = subprocess.run(base + ["--max-steps", "3", "--resume"], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    ck = load_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"))
    assert ck["step"] == 3 and ck["world_size"] == 2
    load_tokenizer(tmp_path / "run")
    steps = [(r["step"], r["split"]) for r in _rows(tmp_path / "run")]
    assert len(steps) == len(set(steps))


def test_cli_resume_reuses_the_runs_own_preset(tiny_index, tmp_path, capsys):
    """``--resume`` with no --preset/--config/--set continues under run.json's settings (only --max-steps new)."""
    out = str(tmp_path / "run")
    common = ["train", "tokenizer", "--data", str(tiny_index), "--out", out, "--no-progress", "--no-tensorboard"]
    assert occtens_main(common + ["--preset", "tiny", "--set", "tokenizer_train.lr=0.002",
                                  "--set", "tokenizer_recipe.restart_every=1", "--max-steps", "2"]) == 0
    assert occtens_main(common + ["--resume", "--max-steps", "3"]) == 0, capsys.readouterr().err
    ck = load_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"))
    assert ck["step"] == 3 and ck["train_config"]["lr"] == 0.002 and ck["model_config"] == to_dict(tiny().tokenizer)
    assert load_recipe(tmp_path / "run").restart_every == 1
    # run.json keeps every invocation as typed (main's argv, not the test runner's), the resumed one last
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert [inv["argv"][-1] for inv in record["invocations"]] == ["2", "3"]
    assert record["argv"] == common + ["--resume", "--max-steps", "3"]
    assert record["invocations"][0]["resumed_from"] is None and record["invocations"][1]["resumed_from"]
    # naming a different setting on resume is refused with the differing field
    assert occtens_main(common + ["--resume", "--preset", "tiny", "--max-steps", "4"]) == 1
    assert "lr: 0.002 -> 0.001" in capsys.readouterr().err
    # ... the training recipe too, though it is not part of the model's config
    assert occtens_main(common + ["--resume", "--preset", "tiny", "--set", "tokenizer_train.lr=0.002",
                                  "--set", "tokenizer_recipe.restart_every=2", "--max-steps", "4"]) == 1
    err = capsys.readouterr().err
    assert "tokenizer_recipe.json: cannot resume under a different tokenizer recipe (differs in ['restart_every'])" \
        in err


def test_class_balanced_weights_hand_computed():
    from occtens.tokenizer.losses import class_balanced_weights

    # counts 3, 1, 0 -> shares 0.75, 0.25; power 1: raw 4/3, 4, scaled by 1 / (0.75 * 4/3 + 0.25 * 4) = 1/2
    assert class_balanced_weights([3, 1, 0], 1.0) == pytest.approx((2 / 3, 2.0, 2.0))
    # power 0.5: raw 0.75^-0.5, 2; voxel mean 0.75^0.5 + 0.5
    m = 0.75 ** 0.5 + 0.5
    assert class_balanced_weights([3, 1, 0], 0.5) == pytest.approx((0.75 ** -0.5 / m, 2 / m, 2 / m))
    assert class_balanced_weights([5, 7], 0.0) == pytest.approx((1.0, 1.0))
    with pytest.raises(ValueError, match="positive total"):
        class_balanced_weights([0, 0], 0.5)


def test_class_balance_fits_weights_from_the_train_split_into_the_saved_recipe(tiny_index, tmp_path):
    from occtens.data.windows import OccFrames
    from occtens.tokenizer.losses import class_balanced_weights
    from occtens.train.tokenizer_stage import class_counts

    index = SceneIndex.load(tiny_index)
    frames = OccFrames(index, "train")
    direct = sum(np.bincount(np.asarray(frames[i]["labels"]).reshape(-1), minlength=18) for i in range(len(frames)))
    assert class_counts(frames, 18, max_frames=10**6).tolist() == direct.tolist()
    assert class_counts(frames, 18, max_frames=1).tolist() == np.bincount(
        np.asarray(frames[0]["labels"]).reshape(-1), minlength=18).tolist()

    p = tiny()
    loss = dataclasses.replace(p.tokenizer_recipe.loss, class_balance=0.5)
    recipe = dataclasses.replace(p.tokenizer_recipe, loss=loss)
    stage = TokenizerStage(p.tokenizer, index, recipe=recipe, motion_cfg=p.motion, index_path=tiny_index)
    expected = class_balanced_weights(class_counts(frames, 18), 0.5)
    assert stage.recipe.loss.class_weights == pytest.approx(expected)
    assert max(expected) > 1.0 > min(expected)  # rare classes up, free down
    tcfg = dataclasses.replace(p.tokenizer_train, max_steps=1, ckpt_every=100, val_every=0, log_every=1)
    Trainer(stage, tcfg, tmp_path / "run", progress=False, tensorboard=False).fit()
    saved = load_recipe(tmp_path / "run")
    assert saved.loss.class_weights == pytest.approx(expected) and saved == stage.recipe
    assert load_tokenizer(tmp_path / "run").cfg == p.tokenizer
