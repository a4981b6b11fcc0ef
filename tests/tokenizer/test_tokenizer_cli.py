"""`occtens tokenize` and `occtens eval recon` end to end on a tiny hand-built dataset."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from occtens.cli import main
from occtens.data.index import Frame, Scene, SceneIndex
from occtens.io import atomic_save_npz
from occtens.presets import tiny
from occtens.tokenizer import SceneTokenizer, save_tokenizer
from occtens.tokenizer.cache import TokenCacheError, load_scene_tokens, load_token_cache
from occtens.tokenizer.motion import MotionTokenizer


def pose(x, y, yaw):
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = [x, y]
    return T


def make_dataset(root, grid, scenes=(("s0", 3), ("s1", 2), ("v0", 2))):
    rng = np.random.default_rng(0)
    out = []
    for name, T in scenes:
        frames = []
        for t in range(T):
            sem = np.full(grid.shape, grid.free_index, dtype=np.uint8)
            sem[:, :, 0] = 11  # road
            sem[rng.integers(0, grid.shape[0]), :, 1:3] = 15  # a wall
            rel = f"gts/{name}/{t}/labels.npz"
            m = np.ones(grid.shape, dtype=np.uint8)
            atomic_save_npz(root / rel, semantics=sem, mask_lidar=m, mask_camera=m)
            frames.append(Frame(token=f"{name}-{t}", timestamp=t * 500_000, label_path=rel,
                                ego2global=pose(2.0 * t, 0.1 * t, 0.02 * t)))
        out.append(Scene(name=name, frames=frames))
    idx = SceneIndex(grid=grid, label_format="occ3d", root=str(root), scenes=out,
                     splits={"train": ["s0", "s1"], "val": ["v0"]})
    path = root / "index.json"
    idx.save(path)
    return path


@pytest.fixture()
def setup(tmp_path):
    cfg = tiny().tokenizer
    torch.manual_seed(0)
    model = SceneTokenizer(cfg)
    run = tmp_path / "run"
    save_tokenizer(run, model)
    data = make_dataset(tmp_path / "data", cfg.grid_spec())  # outputs go beside the data, never inside it
    return tmp_path, run, data, model.eval()


def test_tokenize_writes_a_cache_that_matches_encode(setup, capsys):
    tmp, run, data, model = setup
    out = tmp / "tokens"
    assert main(["tokenize", "--checkpoint", str(run), "--data", str(data), "--split", "train", "--out", str(out),
                 "--batch-size", "2", "--no-progress", "--motion-bins", "8,4,4"]) == 0
    assert "tokenized 5 frames of 2 scenes" in capsys.readouterr().out
    man = load_token_cache(out, model)
    assert [e["name"] for e in man["scenes"]] == ["s0", "s1"] and man["num_frames"] == 5
    assert man["index_dtype"] == "int16"
    assert (man["precision"], man["device"]) == ("float32", "cpu")
    index = SceneIndex.load(data)
    from occtens.data.labels import load_labels

    s0 = load_scene_tokens(out, man["scenes"][0], len(model.scales))
    labels = torch.stack([torch.from_numpy(load_labels(index.label_file(f), "occ3d", index.grid, masks=False).semantics)
                          for f in index.scene("s0").frames])
    want = model.encode(labels)
    for k in range(len(model.scales)):
        np.testing.assert_array_equal(s0["idx"][k], want[k].numpy())
    assert list(s0["frame_tokens"]) == ["s0-0", "s0-1", "s0-2"]
    assert s0["motion_valid"].tolist() == [False, True, True]
    np.testing.assert_allclose(s0["motion"][1], [2.0 * np.cos(0.0) + 0.1 * 0, 0.1, 0.02], atol=1e-5)
    mt_path = out / "motion_tokenizer.json"
    mt = MotionTokenizer.load(mt_path)
    np.testing.assert_array_equal(s0["motion_tokens"], mt.encode(s0["motion"].astype(np.float64)))
    # a cache checked against another tokenizer is refused
    other = SceneTokenizer(model.cfg)
    with pytest.raises(TokenCacheError, match="other weights"):
        load_token_cache(out, other)
    # a cache of the previous version (no precision recorded) is refused with what to do
    old = json.loads((out / "manifest.json").read_text())
    old["version"] = 1
    (out / "manifest.json").write_text(json.dumps(old))
    with pytest.raises(TokenCacheError, match=r"manifest.json: token cache version 1.*re-run `occtens tokenize`"):
        load_token_cache(out, model)
    # val tokenized with the train cache's motion tokenizer
    assert main(["tokenize", "--checkpoint", str(run), "--data", str(data), "--split", "val", "--out", str(tmp / "tv"),
                 "--motion", str(out / "motion_tokenizer.json"), "--no-progress"]) == 0
    assert json.loads((tmp / "tv" / "manifest.json").read_text())["num_frames"] == 2
    # a run folder's motion tokenizer is used unless --motion-bins asks for a new fit; a file of
    # the previous version (bins without a centre at zero) is refused with what to do
    (run / "motion_tokenizer.json").write_text(json.dumps({**json.loads(mt_path.read_text()), "version": 1}))
    args = ["tokenize", "--checkpoint", str(run), "--data", str(data), "--out", str(tmp / "t2"), "--no-progress"]
    capsys.readouterr()
    assert main(args) == 1
    assert re.search(r"run/motion_tokenizer.json: version 1, .*--motion-bins", capsys.readouterr().err)
    assert main(args + ["--motion-bins", "16,8,8"]) == 0
    assert MotionTokenizer.load(tmp / "t2" / "motion_tokenizer.json").num_bins == (16, 8, 8)
    assert main(args + ["--motion-bins", "16,8"]) == 1
    assert "--motion-bins '16,8': expected three integers" in capsys.readouterr().err


def test_eval_recon_writes_metrics(setup, capsys):
    tmp, run, data, model = setup
    out = tmp / "recon.json"
    assert main(["eval", "recon", "--checkpoint", str(run), "--data", str(data), "--out", str(out), "--no-progress"]) == 0
    rep = json.loads(out.read_text())
    assert {"miou", "iou", "per_class_iou", "codebook_usage"} <= set(rep)
    assert rep["num_frames"] == 2 and rep["split"] == "val"
    # independent recomputation of the occupied-vs-free IoU from the model's own reconstruction
    index = SceneIndex.load(data)
    from occtens.data.labels import load_labels

    gt = torch.stack([torch.from_numpy(load_labels(index.label_file(f), "occ3d", index.grid, masks=False).semantics)
                      for f in index.scene("v0").frames])
    pred = model.decode_labels(model.indices_to_fhat(model.encode(gt)))
    occ_p, occ_g = pred != 17, gt != 17
    want_iou = 100.0 * (occ_p & occ_g).sum().item() / max(1, (occ_p | occ_g).sum().item())
    assert rep["iou"] == pytest.approx(want_iou)
    assert len(rep["codebook_usage"]["usage"]) == len(model.scales)
    assert "miou=" in capsys.readouterr().out


def test_cli_errors_are_one_line(setup, capsys):
    tmp, run, data, model = setup
    # an empty split, a mismatched grid, a missing checkpoint
    idx = SceneIndex.load(data)
    idx.splits["empty"] = []
    idx.save(tmp / "index2.json")
    assert main(["eval", "recon", "--checkpoint", str(run), "--data", str(tmp / "index2.json"), "--split", "empty",
                 "--out", str(tmp / "r.json")]) == 1
    assert "no frames" in capsys.readouterr().err
    assert main(["tokenize", "--checkpoint", str(tmp / "nope"), "--data", str(data), "--out", str(tmp / "t")]) == 1
    assert "not found" in capsys.readouterr().err
    from occtens.presets import cpu

    run2 = tmp / "run_cpu"
    save_tokenizer(run2, SceneTokenizer(cpu().tokenizer))
    assert main(["eval", "recon", "--checkpoint", str(run2), "--data", str(data), "--out", str(tmp / "r.json")]) == 1
    assert "does not fit the tokenizer" in capsys.readouterr().err


def test_token_cache_bytes_do_not_depend_on_the_batch_size(setup):
    """A scene's file is the same bytes from batches of 1 and of 2 (which split s0's 3 frames), given
    as TokenizeOptions or by name: the options say how fast a cache is made, not what it holds."""
    from occtens.tokenizer.cache import TokenizeOptions, tokenize_split
    from occtens.tokenizer.config import MotionTokenizerConfig
    from occtens.tokenizer.motion import split_motions

    tmp, _, data, model = setup
    index = SceneIndex.load(data)
    motion = MotionTokenizer(MotionTokenizerConfig(num_bins=(8, 4, 4)))
    motion.fit(np.concatenate(split_motions(index, "train")))
    one = tokenize_split(model, index, "train", tmp / "b1", motion, TokenizeOptions(batch_size=1, priors=True))
    two = tokenize_split(model, index, "train", tmp / "b2", motion, batch_size=2, priors=True)
    assert one["scenes"] == two["scenes"] and [e["frames"] for e in one["scenes"]] == [3, 2]
    for e in one["scenes"]:
        assert (tmp / "b1" / e["file"]).read_bytes() == (tmp / "b2" / e["file"]).read_bytes()
    s0 = load_scene_tokens(tmp / "b1", one["scenes"][0], len(model.scales))
    assert {"prior", "idx", "motion_tokens"} <= set(s0)
