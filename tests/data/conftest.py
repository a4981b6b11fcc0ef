"""Fixtures for the data-layer tests: tiny Occ3D layouts written in code."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from occtens.data.poses import pose_matrix
from occtens.grid import GridSpec, OCC3D_NUSCENES
from occtens.io import atomic_save_npz

# a tiny grid with the Occ3D class list, so layouts are fast to write and read
TINY = GridSpec(
    name="tiny-occ3d",
    shape=(8, 6, 2),
    voxel_size=(0.4, 0.4, 0.4),
    range_min=(-1.6, -1.2, -1.0),
    class_names=OCC3D_NUSCENES.class_names,
    free_index=17,
    palette=OCC3D_NUSCENES.palette,
)


def yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _rand(rng, n: int, shape) -> np.ndarray:
    """Random uint8 labels; blocky (8 x 8 columns) on big grids so compressing them stays fast."""
    if int(np.prod(shape)) <= 10_000:
        return rng.integers(0, n, size=shape, dtype=np.uint8)
    X, Y, Z = shape
    coarse = rng.integers(0, n, size=(-(-X // 8), -(-Y // 8), Z), dtype=np.uint8)
    return np.ascontiguousarray(coarse.repeat(8, 0).repeat(8, 1)[:X, :Y])


def write_occ3d_layout(
    root: Path,
    scenes: dict[str, int],
    grid: GridSpec = TINY,
    val: tuple[str, ...] = (),
    seed: int = 0,
    agents: bool = False,
) -> dict:
    """Write ROOT/annotations.json + gts/ with random labels and a curving ego path.

    Returns {"poses": {scene: (T, 4, 4)}, "labels": {scene: (T, X, Y, Z)}, "tokens": {scene: [...]}}.
    """
    rng = np.random.default_rng(seed)
    infos: dict = {}
    truth: dict = {"poses": {}, "labels": {}, "tokens": {}, "agents": {}}
    agents_json: dict = {"format": "occtens-agents", "version": 1, "frame": "global", "scenes": {}}
    for si, (name, T) in enumerate(scenes.items()):
        infos[name] = {}
        poses, labs, toks = [], [], []
        x, y, yaw = 100.0 * si, -50.0, 0.3 * si
        agents_json["scenes"][name] = {}
        for t in range(T):
            tok = f"{name}-tok{t:03d}"
            v, w = 4.0 + 0.5 * math.sin(t), 0.08 * math.cos(0.7 * t)
            x, y, yaw = x + v * math.cos(yaw), y + v * math.sin(yaw), yaw + w
            q = yaw_quat(yaw)
            P = pose_matrix([x, y, 0.0], q)
            lab = _rand(rng, grid.num_classes, grid.shape)
            ml = _rand(rng, 2, grid.shape)
            mc = _rand(rng, 2, grid.shape)
            gt = f"gts/{name}/{tok}/labels.npz"
            atomic_save_npz(root / gt, semantics=lab, mask_lidar=ml, mask_camera=mc)
            infos[name][tok] = {
                "timestamp": 1_000_000_000 + si * 100_000_000 + t * 500_000,
                "ego_pose": {"translation": [x, y, 0.0], "rotation": q},
                "gt_path": gt,
                "prev": "",
                "next": "",
                "camera_sensor": {},
            }
            boxes = [
                {"label": int(4 + k), "center": [x + 5.0 + k, y - 2.0 * k, 0.8], "size": [4.5, 1.9, 1.6],
                 "yaw": float(yaw + 0.4 * k)}
                for k in range(t % 3)
            ]
            agents_json["scenes"][name][tok] = boxes
            poses.append(P)
            labs.append(lab)
            toks.append(tok)
        truth["poses"][name] = np.stack(poses)
        truth["labels"][name] = np.stack(labs)
        truth["tokens"][name] = toks
        truth["agents"][name] = agents_json["scenes"][name]
    ann = {
        "train_split": [n for n in scenes if n not in val],
        "val_split": list(val),
        "scene_infos": infos,
    }
    (root / "annotations.json").write_text(json.dumps(ann))
    if agents:
        (root / "agents.json").write_text(json.dumps(agents_json))
    return truth


@pytest.fixture
def tiny_layout(tmp_path: Path):
    """Three scenes (12, 11 and 5 frames), scene-b in val, with agents.json."""
    root = tmp_path / "occ3d"
    truth = write_occ3d_layout(root, {"scene-a": 12, "scene-b": 11, "scene-c": 5}, val=("scene-b",), agents=True)
    return root, truth
