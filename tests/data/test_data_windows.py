"""OccWindows / OccFrames on a small Occ3D layout written by the test."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from occtens.data.poses import future_trajectory
from occtens.data.readers.occ3d import read_occ3d
from occtens.data.windows import OccFrames, OccWindows, collate_frames, collate_windows

from .conftest import TINY  # noqa: E402  (same folder, importlib mode resolves the package)


def _index(root):
    return read_occ3d(root, grid=TINY)


def test_window_counts_with_stride(tiny_layout):
    root, _ = tiny_layout
    idx = _index(root)
    # scene-a 12 frames, scene-b 11, scene-c 5 (too short for 4 + 6 = 10)
    w = OccWindows(idx, None, history=4, future=6, stride=1)
    assert len(w) == (12 - 10 + 1) + (11 - 10 + 1)
    w2 = OccWindows(idx, "train", history=2, future=2, stride=3)
    # train = scene-a (starts 0,3,6 for T=4 in 12 frames: 0..8) and scene-c (5 frames: start 0)
    assert [(w2.scenes[s].name, st) for s, st in w2.windows] == [
        ("scene-a", 0), ("scene-a", 3), ("scene-a", 6), ("scene-c", 0)
    ]
    first = OccWindows(idx, None, history=2, future=2, starts="first")
    assert [st for _, st in first.windows] == [0, 0, 0]
    with pytest.raises(ValueError, match="stride"):
        OccWindows(idx, None, stride=0)


def test_window_content_matches_written_layout(tiny_layout):
    root, truth = tiny_layout
    idx = _index(root)
    H, F = 3, 4
    w = OccWindows(idx, "val", history=H, future=F, stride=2, load_masks=True)
    assert len(w) == 3  # scene-b: 11 frames, T = 7, starts 0, 2, 4
    item = w[1]
    assert item["scene"] == "scene-b" and item["start"] == 2
    P = truth["poses"]["scene-b"][2 : 2 + H + F]
    np.testing.assert_array_equal(item["labels"], truth["labels"]["scene-b"][2:9])
    assert item["labels"].dtype == np.uint8 and item["labels"].shape == (7, *TINY.shape)
    assert item["mask_camera"].shape == (7, *TINY.shape)
    assert item["tokens"] == truth["tokens"]["scene-b"][2:9]
    # rel_motion: frame t's pose in frame t-1's ego frame, computed here from the written poses
    Pall = truth["poses"]["scene-b"]
    for t in range(7):
        g = 2 + t
        M = np.linalg.inv(Pall[g - 1]) @ Pall[g]
        expect = [M[0, 3], M[1, 3], math.atan2(M[1, 0], M[0, 0])]
        np.testing.assert_allclose(item["rel_motion"][t], expect, atol=1e-5)
    assert item["rel_motion_valid"].all()
    np.testing.assert_allclose(item["traj"], future_trajectory(P, H - 1, F), atol=1e-5)
    # and independently: the future positions in frame H-1's ego frame
    ref = np.linalg.inv(P[H - 1])
    for k in range(F):
        np.testing.assert_allclose(item["traj"][k], (ref @ P[H + k])[:2, 3], atol=1e-4)
    assert item["traj"].dtype == np.float32 and item["traj_valid"].all()
    np.testing.assert_allclose(item["ego2global"], P)
    # the first window of a scene has no previous frame
    w0 = w[0]
    assert not w0["rel_motion_valid"][0] and np.all(w0["rel_motion"][0] == 0) and w0["rel_motion_valid"][1:].all()


def test_agents_in_last_history_frame(tiny_layout):
    root, truth = tiny_layout
    idx = _index(root)
    H, F = 2, 2
    w = OccWindows(idx, "train", history=H, future=F)
    item = w[0]  # scene-a, start 0
    Pref = truth["poses"]["scene-a"][H - 1]
    for t in range(H + F):
        boxes = truth["agents"]["scene-a"][truth["tokens"]["scene-a"][t]]
        arr = item["agents"][t]
        assert arr.shape == (len(boxes), 8) and arr.dtype == np.float32
        for b, row in zip(boxes, arr):
            c = np.linalg.inv(Pref) @ np.array([*b["center"], 1.0])
            np.testing.assert_allclose(row[:3], c[:3], atol=1e-3)
            np.testing.assert_allclose(row[3:6], b["size"], atol=1e-6)
            yaw_ref = math.atan2(Pref[1, 0], Pref[0, 0])
            dyaw = (row[6] - (b["yaw"] - yaw_ref) + math.pi) % (2 * math.pi) - math.pi
            assert abs(dyaw) < 1e-5
            assert row[7] == b["label"]


def test_no_agents_gives_none(tmp_path):
    from .conftest import write_occ3d_layout

    write_occ3d_layout(tmp_path, {"s": 4}, agents=False)
    w = OccWindows(read_occ3d(tmp_path, grid=TINY), None, history=2, future=2)
    assert w[0]["agents"] is None


def test_collate_and_dataloader_workers(tiny_layout):
    root, truth = tiny_layout
    idx = _index(root)
    w = OccWindows(idx, None, history=2, future=3, cache=True)
    batch = collate_windows([w[0], w[1]])
    assert batch["labels"].shape == (2, 5, *TINY.shape) and batch["labels"].dtype == torch.uint8
    assert batch["rel_motion"].dtype == torch.float32 and batch["traj"].shape == (2, 3, 2)
    assert batch["ego2global"].dtype == torch.float64
    assert isinstance(batch["agents"], list) and isinstance(batch["tokens"][0], list)
    assert batch["start"].tolist() == [0, 1] and batch["history"] == 2
    # the dataset pickles (spawned workers) without its cache, and workers give the same data
    w[0]
    assert len(w._src._cache.items) > 0
    w2 = pickle.loads(pickle.dumps(w))
    assert len(w2._src._cache.items) == 0
    dl = DataLoader(w, batch_size=3, num_workers=2, collate_fn=collate_windows)
    got = torch.cat([b["labels"] for b in dl])
    assert got.shape[0] == len(w)
    for i in range(len(w)):
        np.testing.assert_array_equal(got[i].numpy(), w[i]["labels"])


def test_cache_returns_same_and_bounded(tiny_layout):
    root, _ = tiny_layout
    idx = _index(root)
    w = OccWindows(idx, None, history=2, future=2, cache=3)
    a = w[0]["labels"].copy()
    for i in range(len(w)):
        w[i]
    assert len(w._src._cache.items) <= 3
    np.testing.assert_array_equal(w[0]["labels"], a)


def test_frames_dataset(tiny_layout):
    root, truth = tiny_layout
    idx = _index(root)
    fr = OccFrames(idx, "val")
    assert len(fr) == 11
    it = fr[4]
    assert it["scene"] == "scene-b" and it["token"] == truth["tokens"]["scene-b"][4]
    np.testing.assert_array_equal(it["labels"], truth["labels"]["scene-b"][4])
    b = collate_frames([fr[0], fr[1]])
    assert b["labels"].shape == (2, *TINY.shape)
    assert "mask_camera" in OccFrames(idx, "val", load_masks=True)[0]


def test_window_error_names_file(tiny_layout):
    root, truth = tiny_layout
    idx = _index(root)
    w = OccWindows(idx, "val", history=2, future=2)
    victim = root / "gts" / "scene-b" / truth["tokens"]["scene-b"][1] / "labels.npz"
    victim.write_bytes(b"broken")
    with pytest.raises(ValueError, match=str(victim)):
        w[0]


def test_window_meta_reads_no_labels(tiny_layout):
    root, _ = tiny_layout
    idx = _index(root)
    w = OccWindows(idx, None, history=2, future=3)
    full = w[4]
    for f in root.glob("gts/*/*/labels.npz"):
        f.unlink()
    meta = w.window_meta(4)
    assert "labels" not in meta
    for k, v in meta.items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(v, full[k])
        elif k != "agents":
            assert v == full[k]
    assert all(np.array_equal(a, b) for a, b in zip(meta["agents"], full["agents"]))
