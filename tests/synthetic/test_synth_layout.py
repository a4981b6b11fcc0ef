"""The synthetic world writes exactly contract 1's layout, deterministically."""

from __future__ import annotations

import hashlib
import re
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from synth_helpers import load_json, load_labels  # noqa: E402

from occtens.cli import main  # noqa: E402
from occtens.data.synthetic import SynthConfig, generate_dataset, npz_bytes  # noqa: E402


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_layout_dtypes_shapes(tiny_synth):
    root, summary = tiny_synth
    ann = load_json(root / "annotations.json")
    assert set(ann) == {"train_split", "val_split", "scene_infos"}
    assert len(ann["train_split"]) == 1 and len(ann["val_split"]) == 1
    assert set(ann["scene_infos"]) == set(ann["train_split"]) | set(ann["val_split"])
    agents = load_json(root / "agents.json")
    assert agents["format"] == "occtens-agents" and agents["version"] == 1 and agents["frame"] == "global"
    for scene, frames in ann["scene_infos"].items():
        toks = list(frames)
        assert len(toks) == 5
        ts = [frames[t]["timestamp"] for t in toks]
        assert all(isinstance(t, int) for t in ts)
        assert np.all(np.diff(ts) == 500_000), "2 Hz keyframes in time order"
        for i, tok in enumerate(toks):
            info = frames[tok]
            assert re.fullmatch(r"[0-9a-f]{32}", tok)
            assert info["gt_path"] == f"gts/{scene}/{tok}/labels.npz"
            assert info["prev"] == (toks[i - 1] if i else "") and info["next"] == (toks[i + 1] if i < 4 else "")
            assert info["camera_sensor"] == {}
            t, r = info["ego_pose"]["translation"], info["ego_pose"]["rotation"]
            assert len(t) == 3 and t[2] == 0.0
            assert len(r) == 4 and r[1] == 0.0 and r[2] == 0.0
            assert abs(np.linalg.norm(r) - 1.0) < 1e-6
            lab = load_labels(root, info)
            assert set(lab) == {"semantics", "mask_lidar", "mask_camera"}
            for k, a in lab.items():
                assert a.shape == (200, 200, 16) and a.dtype == np.uint8, k
            assert lab["semantics"].max() <= 17
            assert set(np.unique(lab["mask_lidar"])) <= {0, 1} and set(np.unique(lab["mask_camera"])) <= {0, 1}
            # the perception copy is a full layout of the same frames with the same masks
            plab = load_labels(root / "perception", info)
            assert np.array_equal(plab["mask_camera"], lab["mask_camera"])
            assert plab["semantics"].shape == (200, 200, 16) and plab["semantics"].dtype == np.uint8
            boxes = agents["scenes"][scene][tok]
            for b in boxes:
                assert 0 <= b["label"] < 17 and len(b["center"]) == 3 and len(b["size"]) == 3
                assert all(s > 0 for s in b["size"])
    assert load_json(root / "perception" / "annotations.json") == ann
    assert summary.frames == 10


def test_perception_copy_is_noisy_but_close(tiny_synth):
    root, _ = tiny_synth
    ann = load_json(root / "annotations.json")
    scene = ann["train_split"][0]
    tok, info = list(ann["scene_infos"][scene].items())[2]
    gt = load_labels(root, info)["semantics"]
    noisy = load_labels(root / "perception", info)["semantics"]
    occ_gt, occ_n = gt != 17, noisy != 17
    changed = (gt != noisy).mean()
    assert 0.002 < changed < 0.2, changed
    iou = (occ_gt & occ_n).sum() / (occ_gt | occ_n).sum()
    assert 0.4 < iou < 0.98, iou
    # errors grow with range: occupied voxels near the ego keep their label more often than far
    # ones (over occupied voxels: far away most of the grid is unlabelled air, which agrees)
    r = np.hypot(*np.meshgrid(np.arange(200) - 99.5, np.arange(200) - 99.5, indexing="ij")) * 0.4
    near, far = (r < 15)[..., None] & occ_gt, ((r > 30) & (r < 40))[..., None] & occ_gt
    assert near.sum() > 500 and far.sum() > 500, (near.sum(), far.sum())
    assert (gt == noisy)[near].mean() > (gt == noisy)[far].mean() + 0.05


def test_same_seed_is_byte_identical_and_workers_do_not_matter(tmp_path):
    cfg = SynthConfig(train_scenes=1, val_scenes=1, frames=2, seed=11, perception_noise=True)
    generate_dataset(tmp_path / "a", cfg)
    generate_dataset(tmp_path / "b", SynthConfig(**{**cfg.to_dict(), "workers": 2}))
    da, db = _tree_digest(tmp_path / "a"), _tree_digest(tmp_path / "b")
    assert len(da) == 2 + 2 * 2 + 2 + 2 * 2  # (ann + agents + 4 npz) x (gt, perception)
    assert da == db
    generate_dataset(tmp_path / "c", SynthConfig(**{**cfg.to_dict(), "seed": 12}))
    dc = _tree_digest(tmp_path / "c")
    assert not (set(da.values()) & set(dc.values())), "another seed shares no file"


def test_npz_bytes_deterministic_and_loadable(tmp_path):
    a = np.arange(200 * 200 * 16, dtype=np.uint8).reshape(200, 200, 16) % 18
    b1 = npz_bytes({"semantics": a, "mask_lidar": a % 2}, 1)
    b2 = npz_bytes({"semantics": a.copy(), "mask_lidar": a % 2}, 1)
    assert b1 == b2
    p = tmp_path / "x.npz"
    p.write_bytes(b1)
    with np.load(p) as d:
        assert np.array_equal(d["semantics"], a) and np.array_equal(d["mask_lidar"], a % 2)
    p.write_bytes(npz_bytes({"semantics": a}, 0))  # stored, uncompressed
    with np.load(p) as d:
        assert np.array_equal(d["semantics"], a)


def test_cli_synth(tmp_path, capsys):
    rc = main(["synth", "--out", str(tmp_path / "d"), "--train-scenes", "1", "--val-scenes", "0", "--frames", "2", "--seed", "5", "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "frames/s" in out and "classes present" in out
    assert len(list((tmp_path / "d" / "gts").rglob("labels.npz"))) == 2
    assert not (tmp_path / "d" / "perception").exists()


def test_cli_synth_styles(tmp_path):
    """--style clean labels the whole world, the default lidar style only what the sweeps hit."""
    occupied = {}
    for style in ("lidar", "clean"):
        root = tmp_path / style
        args = ["synth", "--out", str(root), "--train-scenes", "1", "--val-scenes", "0", "--frames", "2", "--quiet"]
        assert main(args + ["--style", style, "--lidar-sweeps", "2"]) == 0
        ann = load_json(root / "annotations.json")
        info = next(iter(next(iter(ann["scene_infos"].values())).values()))
        occupied[style] = (load_labels(root, info)["semantics"] != 17).mean()
    assert occupied["lidar"] < 0.6 * occupied["clean"], occupied


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--frames", "0"], "frames"),
        (["--train-scenes", "-1"], "train_scenes"),
        (["--train-scenes", "0", "--val-scenes", "0"], "nothing to generate"),
        (["--compress-level", "12"], "compress_level"),
        (["--lidar-sweeps", "0"], "lidar_sweeps"),
    ],
)
def test_cli_synth_bad_arguments(tmp_path, capsys, args, msg):
    assert main(["synth", "--out", str(tmp_path / "d"), "--quiet", *args]) == 1
    err = capsys.readouterr().err
    assert msg in err and "error" in err


def test_cli_synth_refuses_a_file_as_output(tmp_path, capsys):
    f = tmp_path / "not_a_dir"
    f.write_text("x")
    assert main(["synth", "--out", str(f), "--quiet", "--frames", "1"]) == 1
    assert "not a folder" in capsys.readouterr().err
