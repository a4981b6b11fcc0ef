"""Occ3D-Waymo at 2 Hz end to end, on the real ``occ3d-waymo`` grid: the documented commands run as written.

A one-scene Occ3D-Waymo-layout folder (``validation/000/<FFF>_04.npz``, every 10 Hz frame labelled,
free stored as 23) with an mmdet3d v2 info pickle (``data_list``, ``ego2global``) goes through

    occtens index --source waymo --root validation --infos waymo_infos_val.pkl --keyframe-stride 5 --out waymo_val.json
    occtens check-data waymo_val.json
    occtens eval forecast --data waymo_val.json --predictor copy-last --camera-mask --out f.json

and every figure is checked against counts computed here with numpy from the arrays written: the
0.5 s step, the free class (23 in the files, 15 in the grid), the camera mask
``infov & final_voxel_state`` (a building inside ``final_voxel_state`` but outside ``infov`` is
not counted), and the keyframes themselves (the 10 Hz frames between them hold another class
everywhere, so a wrong stride or phase would change every figure).
"""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from occtens.cli import main
from occtens.data.index import SceneIndex
from occtens.grid import OCC3D_WAYMO

G = OCC3D_WAYMO
FREE, RAW_FREE = G.free_index, G.raw_free_index
VEHICLE, BUILDING, VEGETATION, ROAD = (G.class_names.index(n) for n in ("VEHICLE", "BUILDING", "VEGETATION", "ROAD"))
KEYFRAMES, STRIDE, H, F = 11, 5, 4, 6  # 51 frames at 10 Hz -> 11 keyframes at 2 Hz -> 2 windows of 4 + 6
X, Y, Z = G.shape
T0 = 1_550_000_000_000_000  # microseconds


def _keyframe(k: int) -> np.ndarray:
    """Keyframe k in project class ids: road at z = 0, a building, a vehicle moving 2 voxels per keyframe."""
    lab = np.full(G.shape, FREE, dtype=np.uint8)
    lab[:, :, 0] = ROAD
    lab[100:110, 20:40, 1:6] = BUILDING  # inside final_voxel_state, outside infov
    lab[60 + 2 * k:70 + 2 * k, 95:105, 1:3] = VEHICLE
    return lab


def _masks() -> tuple[np.ndarray, np.ndarray]:
    """(final_voxel_state, infov): camera-visible for x < 150, inside the cameras' view for y >= 50."""
    xs, ys = np.meshgrid(np.arange(X), np.arange(Y), indexing="ij")
    final = np.broadcast_to((xs < 150)[:, :, None], G.shape).astype(np.uint8)
    infov = np.broadcast_to((ys >= 50)[:, :, None], G.shape).copy()
    return final, infov


def _write_layout(root) -> dict:
    """The 10 Hz scene folder and its info pickle's contents (mmdet3d v2: a dict with ``data_list``)."""
    scene = root / "000"
    scene.mkdir(parents=True)
    final, infov = _masks()
    between = np.full(G.shape, VEGETATION, dtype=np.uint8)  # the 10 Hz frames no 2 Hz window may read
    infos = []
    for frame in range((KEYFRAMES - 1) * STRIDE + 1):
        lab = _keyframe(frame // STRIDE) if frame % STRIDE == 0 else between
        np.savez_compressed(scene / f"{frame:03d}_04.npz", voxel_label=np.where(lab == FREE, RAW_FREE, lab).astype(np.uint8),
                            origin_voxel_state=final, final_voxel_state=final, infov=infov)
        infos.append({"sample_idx": 1_000_000 + frame, "timestamp": T0 + 100_000 * frame,
                      "ego2global": np.eye(4).tolist()})  # a parked ego: copy-last is the exact reference
    return {"metainfo": {"dataset": "waymo", "info_version": "1.1"}, "data_list": infos}


def _expected(window_starts: list[int]) -> dict:
    """Counts from the arrays written: per future step, occupied IoU and VEHICLE IoU of copy-last under
    the camera mask, accumulated over the windows (as the metric accumulates its confusion matrix)."""
    final, infov = _masks()
    cam = (final & infov).astype(bool)
    out = {"iou": [], "vehicle": [], "counted": [], "final_only": []}
    for s in range(F):
        tp = fp = fn = vtp = vfp = vfn = 0
        counted = final_only = 0
        for start in window_starts:
            pred, gt = _keyframe(start + H - 1), _keyframe(start + H + s)
            p, g = pred[cam], gt[cam]
            tp += int(((p != FREE) & (g != FREE)).sum())
            fp += int(((p != FREE) & (g == FREE)).sum())
            fn += int(((p == FREE) & (g != FREE)).sum())
            vtp += int(((p == VEHICLE) & (g == VEHICLE)).sum())
            vfp += int(((p == VEHICLE) & (g != VEHICLE)).sum())
            vfn += int(((p != VEHICLE) & (g == VEHICLE)).sum())
            counted += int(cam.sum())
            final_only += int(final.sum())
        out["iou"].append(100.0 * tp / (tp + fp + fn))
        out["vehicle"].append(100.0 * vtp / (vtp + vfp + vfn))
        out["counted"].append(counted)
        out["final_only"].append(final_only)
    return out


def test_occ3d_waymo_at_2hz_indexes_checks_and_evaluates_as_documented(tmp_path, capsys):
    root = tmp_path / "validation"
    infos = tmp_path / "waymo_infos_val.pkl"
    infos.write_bytes(pickle.dumps(_write_layout(root)))
    index = tmp_path / "waymo_val.json"
    assert main(["index", "--source", "waymo", "--root", str(root), "--infos", str(infos), "--keyframe-stride",
                 str(STRIDE), "--out", str(index)]) == 0
    assert "keyframe stride 5" in capsys.readouterr().out
    idx = SceneIndex.load(index)
    assert idx.grid.name == "occ3d-waymo" and idx.label_format == "waymo" and idx.keyframe_stride == STRIDE
    assert idx.splits == {"val": ["000"]}
    assert [f.token for f in idx.scenes[0].frames] == [f"000/{STRIDE * k:03d}" for k in range(KEYFRAMES)]
    assert main(["check-data", str(index)]) == 0

    out = tmp_path / "f.json"
    assert main(["eval", "forecast", "--data", str(index), "--predictor", "copy-last", "--camera-mask",
                 "--no-progress", "--threads", "1", "--resamples", "0", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["num_windows"] == KEYFRAMES - (H + F) + 1 == 2
    assert rep["keyframe_stride"] == STRIDE and rep["frame_seconds"] == 0.5
    assert rep["step_seconds"] == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0] and rep["headline_steps"] == {"1s": 1, "2s": 3, "3s": 5}
    assert rep["camera_mask_rule"] == "infov & final_voxel_state" and rep["input"] == "ground truth"

    want = _expected([0, 1])
    # the camera mask is the conjunction: half of final_voxel_state's voxels are outside infov
    assert rep["voxels_counted"] == want["counted"] and all(c < f for c, f in zip(want["counted"], want["final_only"]))
    # the building lies in final_voxel_state only: not a single voxel of it is counted
    assert all(n == 0 for n in rep["gt_voxels"]["BUILDING"]) and rep["class_present"]["BUILDING"] == [False] * F
    # free (23 in the files) is the grid's free class: the road plane and the vehicle are the occupied voxels
    assert rep["iou"] == pytest.approx(want["iou"])
    assert rep["per_class_iou"]["VEHICLE"] == pytest.approx(want["vehicle"])
    assert rep["per_class_iou"]["ROAD"] == pytest.approx([100.0] * F)
    # no 10 Hz in-between frame (all VEGETATION) reached a window
    assert all(n == 0 for n in rep["gt_voxels"]["VEGETATION"])
    assert rep["iou_1s"] == pytest.approx(want["iou"][1]) and want["iou"][1] > want["iou"][3] > want["iou"][5]
    md = out.with_suffix(".md").read_text()
    assert "0.5 s per frame, keyframe stride 5, camera mask infov & final_voxel_state" in md
