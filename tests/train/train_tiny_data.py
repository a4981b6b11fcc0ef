"""A tiny occupancy dataset written in code for the tokenizer-stage tests.

Frames on the given grid (the tiny preset's 32 x 32 x 4 by default): ground (driveable surface)
at z = 0, a building block and a car that shifts with time, free elsewhere; labels written as
Occ3D ``labels.npz`` files and a scene index whose ego poses drive forward and turn a little, so
the motion tokenizer has motions to fit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occtens.data.index import Frame, Scene, SceneIndex
from occtens.grid import GridSpec
from occtens.io import atomic_save_npz


def _labels(grid: GridSpec, t: int, seed: int) -> np.ndarray:
    X, Y, Z = grid.shape
    rng = np.random.default_rng(seed)
    sem = np.full((X, Y, Z), grid.free_index, dtype=np.uint8)
    sem[:, :, 0] = 11  # driveable_surface
    sem[: X // 4, : Y // 4, :] = 15  # manmade block
    x0 = (4 + 2 * t + int(rng.integers(0, 3))) % (X - 4)
    sem[x0:x0 + 4, Y // 2:Y // 2 + 2, 1:3] = 4  # car
    sem[X - 3:, Y - 5:, 1:] = 16  # vegetation
    return sem


def make_tiny_index(root: Path, grid: GridSpec, train_scenes: int = 2, val_scenes: int = 1,
                    frames: int = 4) -> Path:
    """Write label files and ``root/index.json``; returns the index path."""
    root = Path(root)
    scenes, splits = [], {"train": [], "val": []}
    for si in range(train_scenes + val_scenes):
        name = f"scene-{si:04d}"
        fr = []
        yaw = 0.0
        pos = np.zeros(2)
        for t in range(frames):
            token = f"{name}-t{t}"
            rel = f"gts/{name}/{token}/labels.npz"
            sem = _labels(grid, t, seed=si * 100 + t)
            atomic_save_npz(root / rel, semantics=sem, mask_lidar=np.ones_like(sem), mask_camera=np.ones_like(sem))
            T = np.eye(4)
            T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
            T[:2, 3] = pos
            fr.append(Frame(token=token, timestamp=1_000_000 + 500_000 * t, label_path=rel, ego2global=T))
            step = 2.0 + 0.5 * si + 0.3 * t
            pos = pos + step * np.array([np.cos(yaw), np.sin(yaw)])
            yaw += 0.05 * (si + 1) * (-1) ** t
        scenes.append(Scene(name=name, frames=fr))
        splits["train" if si < train_scenes else "val"].append(name)
    index = SceneIndex(grid=grid, label_format="occ3d", root=str(root), scenes=scenes, splits=splits,
                       source={"test": "tests/train/train_tiny_data.py"})
    return index.save(root / "index.json")
