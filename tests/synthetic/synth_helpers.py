"""Independent geometry for the synthetic-world tests (written from the contract, not the generator)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from occtens.grid import OCC3D_NUSCENES as G


def load_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def scene_frames(root: Path, scene: str) -> list[tuple[str, dict]]:
    ann = load_json(root / "annotations.json")
    return list(ann["scene_infos"][scene].items())


def pose_xyyaw(info: dict) -> tuple[float, float, float]:
    """(x, y, yaw) of an annotations.json frame entry; rotation is (w, x, y, z) about z."""
    t = info["ego_pose"]["translation"]
    w, _, _, z = info["ego_pose"]["rotation"]
    return float(t[0]), float(t[1]), 2.0 * math.atan2(z, w)


def global_to_ego(x: np.ndarray, y: np.ndarray, pose: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    ex, ey, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = np.asarray(x) - ex, np.asarray(y) - ey
    return c * dx + s * dy, -s * dx + c * dy


def load_labels(root: Path, info: dict) -> dict[str, np.ndarray]:
    with np.load(root / info["gt_path"]) as d:
        return {k: d[k] for k in d.files}


def cell_centres() -> tuple[np.ndarray, np.ndarray]:
    return G.voxel_centers(0), G.voxel_centers(1)


def box_footprint(box: dict, pose: tuple[float, float, float]) -> np.ndarray:
    """(X, Y) bool: ego-grid columns whose centre lies inside the box's footprint."""
    cx, cy = global_to_ego(np.array(box["center"][0]), np.array(box["center"][1]), pose)
    yaw = box["yaw"] - pose[2]
    xc, yc = cell_centres()
    px = xc[:, None] - float(cx)
    py = yc[None, :] - float(cy)
    lx = math.cos(yaw) * px + math.sin(yaw) * py
    ly = -math.sin(yaw) * px + math.cos(yaw) * py
    L, W, _ = box["size"]
    return (np.abs(lx) <= L / 2) & (np.abs(ly) <= W / 2)
