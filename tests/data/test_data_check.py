"""check-data lists every problem in one run; the index/check-data CLI end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occtens.cli import main
from occtens.data.check import check_path
from occtens.data.index import IndexError_, SceneIndex
from occtens.data.readers import read_occ3d
from occtens.grid import OCC3D_NUSCENES
from occtens.io import atomic_save_npz, atomic_write_json

from .conftest import TINY, write_occ3d_layout


def _broken_tiny_dataset(tmp_path):
    """A tiny layout with one of every problem; returns (index json path, expected fragments)."""
    root = tmp_path / "ds"
    truth = write_occ3d_layout(root, {"s1": 12, "s2": 12, "s3": 4}, grid=TINY)
    idx = read_occ3d(root, grid=TINY)
    s1 = idx.scene("s1")
    f = [idx.label_file(fr) for fr in s1.frames]
    raw = f[1].read_bytes()
    f[1].write_bytes(raw[: len(raw) // 3])  # truncated
    good = {k: np.full(TINY.shape, 17, np.uint8) for k in ("semantics", "mask_lidar", "mask_camera")}
    atomic_save_npz(f[2], **{**good, "semantics": np.full((8, 6, 3), 17, np.uint8)})  # wrong shape
    atomic_save_npz(f[3], **{**good, "semantics": np.full(TINY.shape, 17, np.int32)})  # wrong dtype
    bad = good["semantics"].copy()
    bad[1, 2, 1] = 200
    atomic_save_npz(f[4], **{**good, "semantics": bad})  # class id 200
    f[5].unlink()  # missing label file
    f[6].write_bytes(b"PK\x03\x04 corrupt")  # corrupt npz
    s2 = idx.scene("s2")
    s2.frames[3].timestamp = s2.frames[2].timestamp  # duplicated
    s2.frames[6].timestamp = s2.frames[5].timestamp - 1000  # out of order
    for fr in s2.frames[9:]:
        fr.timestamp += 2_000_000  # a 2.5 s step: gap
    s1.frames[10].ego2global[0, 3] += 500.0  # a broken pose: 500 m jump
    s1.frames[11].token = s1.frames[0].token  # duplicated token
    path = tmp_path / "broken_index.json"
    atomic_write_json(path, idx.to_dict())  # bypass save()'s validation on purpose
    expected = [
        (str(f[1]), "not a valid npz"),
        (str(f[2]), "shape (8, 6, 3)"),
        (str(f[3]), "dtype int32"),
        (str(f[4]), "class id(s) 200"),
        (str(f[5]), "label file not found"),
        (str(f[6]), "npz"),
        ("s2 frame 3", "duplicated timestamp"),
        ("s2 frame 6", "broken time order"),
        ("s2 frame 9", "gap in time"),
        ("s3", "too short (4 frames"),
        ("s1 frame 10", "ego jumps"),
        ("s1-tok000", "frame tokens used more than once"),
    ]
    return path, expected, truth


def test_check_data_lists_every_problem(tmp_path):
    path, expected, _ = _broken_tiny_dataset(tmp_path)
    _, problems = check_path(path, progress=False)
    for where, what in expected:
        hits = [p for p in problems if where in p and what in p]
        assert hits, f"no problem mentions {where!r} + {what!r}; got:\n" + "\n".join(problems)
    # index-level problems name the index file
    assert all(str(path) in p for p in problems if "timestamp" in p or "too short" in p or "gap" in p)
    # the loader refuses the same index with a one-line error naming the file
    with pytest.raises(IndexError_, match=r"broken_index\.json: .*duplicated timestamp.*earlier"):
        SceneIndex.load(path)


def test_check_data_cli_exit_codes(tmp_path, capsys):
    path, expected, _ = _broken_tiny_dataset(tmp_path)
    out_json = tmp_path / "problems.json"
    assert main(["check-data", str(path), "--quiet", "--json", str(out_json)]) == 1
    out = capsys.readouterr()
    assert len(out.out.strip().splitlines()) == len(json.loads(out_json.read_text())["problems"]) >= len(expected)
    assert "problem(s)" in out.err
    # a clean dataset passes
    root = tmp_path / "clean"
    write_occ3d_layout(root, {"a": 10}, grid=TINY)
    idx = read_occ3d(root, grid=TINY)
    idx.save(tmp_path / "clean.json")
    assert main(["check-data", str(tmp_path / "clean.json"), "--quiet"]) == 0
    assert "OK" in capsys.readouterr().out
    assert main(["check-data", str(tmp_path / "clean.json"), "--quiet", "--min-frames", "11"]) == 1


def test_check_data_on_occ3d_root(tmp_path, capsys):
    root = tmp_path / "occ3d"
    write_occ3d_layout(root, {"sa": 3, "sb": 3}, grid=OCC3D_NUSCENES)
    ann = json.loads((root / "annotations.json").read_text())
    toks = list(ann["scene_infos"]["sb"])
    ann["scene_infos"]["sb"][toks[2]]["timestamp"] = ann["scene_infos"]["sb"][toks[0]]["timestamp"] - 1
    (root / "annotations.json").write_text(json.dumps(ann))
    victim = root / ann["scene_infos"]["sa"][list(ann["scene_infos"]["sa"])[1]]["gt_path"]
    lab = np.load(victim)
    atomic_save_npz(victim, semantics=lab["semantics"], mask_lidar=lab["mask_lidar"])  # no mask_camera
    assert main(["check-data", str(root), "--quiet", "--min-frames", "3"]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2, lines
    assert any("annotations.json" in l and "out of time order" in l for l in lines)
    assert any(str(victim) in l and "missing key 'mask_camera'" in l for l in lines)
    assert main(["check-data", str(tmp_path), "--quiet"]) == 1  # no annotations.json: one-line error
    assert "annotations.json" in capsys.readouterr().err


def test_index_cli_sources(nuscenes_fixtures, tmp_path, capsys):
    out = tmp_path / "i.json"
    pkl = nuscenes_fixtures / "nuscenes_mini_infos_val.pkl"
    assert main(["index", "--source", "occworld-pkl", "--pkl", str(pkl), "--data-root", str(tmp_path), "--out", str(out)]) == 0
    assert "2 scenes, 81 frames" in capsys.readouterr().out
    idx = SceneIndex.load(out)
    assert [len(s) for s in idx.scenes] == [40, 41]
    # every label file is missing here: check-data says so for all 81
    _, probs = check_path(out, progress=False)
    assert sum("label file not found" in p for p in probs) == 81

    root = tmp_path / "occ3d"
    write_occ3d_layout(root, {"x": 3}, grid=OCC3D_NUSCENES, agents=True)
    assert main(["index", "--source", "occ3d", "--root", str(root), "--out", str(tmp_path / "o.json")]) == 0
    o = SceneIndex.load(tmp_path / "o.json")
    assert o.num_frames == 3 and o.scenes[0].frames[1].agents is not None
    # missing source arguments: a one-line error, exit 1
    assert main(["index", "--source", "waymo", "--out", str(tmp_path / "w.json")]) == 1
    assert "--root" in capsys.readouterr().err
