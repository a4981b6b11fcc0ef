"""Fixtures for the evaluation tests: a tiny grid and tiny scene indexes written in code.

The tiny world is a static 2D class map in the global frame, rendered into each frame's ego grid
by an independent numpy nearest-neighbour lookup (not the warp under test). Poses move by whole
voxels and quarter turns, so an exact warp reproduces the next frame exactly (except where the
view uncovers unseen ground, which the renderer fills from the same world map).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from occtens.data.index import AgentBox, Frame, Scene, SceneIndex
from occtens.grid import GridSpec

TINY = GridSpec(
    name="tiny-test",
    shape=(20, 20, 2),
    voxel_size=(0.4, 0.4, 0.4),
    range_min=(-4.0, -4.0, -0.4),
    class_names=("car", "road", "building", "tree", "free"),
    free_index=4,
    palette=((0, 0, 255), (128, 128, 128), (200, 200, 200), (0, 160, 0), (255, 255, 255)),
    static_classes=(1, 2, 3),
)


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = x, y
    return T


def world_map(seed: int, size: int = 120) -> np.ndarray:
    """(size, size, 2) global class map, cell (i, j) covers [i*0.4 - 24, ...) in x, same in y."""
    rng = np.random.default_rng(seed)
    w = np.full((size, size, 2), TINY.free_index, dtype=np.uint8)
    w[:, :, 0] = rng.choice([1, 1, 1, 2, 3, 4, 4], size=(size, size)).astype(np.uint8)
    blocks = rng.random((size, size)) < 0.2
    w[:, :, 1][blocks] = rng.choice([0, 2, 3], size=int(blocks.sum())).astype(np.uint8)
    return w


WORLD_ORIGIN = -24.0


def render(world: np.ndarray, T_ego2global: np.ndarray) -> np.ndarray:
    """Independent nearest-neighbour render of ``world`` into the ego grid at pose T."""
    X, Y, Z = TINY.shape
    xs = TINY.voxel_centers(0)
    ys = TINY.voxel_centers(1)
    px, py = np.meshgrid(xs, ys, indexing="ij")
    gx = T_ego2global[0, 0] * px + T_ego2global[0, 1] * py + T_ego2global[0, 3]
    gy = T_ego2global[1, 0] * px + T_ego2global[1, 1] * py + T_ego2global[1, 3]
    ix = np.floor((gx - WORLD_ORIGIN) / 0.4).astype(int)
    iy = np.floor((gy - WORLD_ORIGIN) / 0.4).astype(int)
    assert ix.min() >= 0 and iy.min() >= 0 and ix.max() < world.shape[0] and iy.max() < world.shape[1]
    return world[ix, iy]


def build_index(root: Path, scenes: dict[str, list[np.ndarray]], seed: int = 0, agents: bool = False,
                val: list[str] | None = None, with_masks: bool = True) -> Path:
    """Write a tiny occ3d-format index: one world per scene, frames rendered at the given poses."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed + 1000)
    out_scenes = []
    for si, (name, poses) in enumerate(scenes.items()):
        world = world_map(seed + si)
        frames = []
        for t, T in enumerate(poses):
            lab = render(world, T)
            rel = f"gts/{name}/tok{t:03d}/labels.npz"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            cam = (rng.random(lab.shape) < 0.7).astype(np.uint8)
            np.savez_compressed(root / rel, semantics=lab, mask_lidar=np.ones_like(lab), mask_camera=cam)
            boxes = None
            if agents:
                # one parked car 6 m to the left of frame 0's ego, in the global frame
                c = poses[0] @ np.array([0.0, 6.0, 0.0, 1.0])
                boxes = [AgentBox(label=0, center=(float(c[0]), float(c[1]), 0.5), size=(4.0, 1.8, 1.5), yaw=0.0)]
            frames.append(Frame(token=f"{name}-tok{t:03d}", timestamp=1_000_000 + 500_000 * t, label_path=rel,
                                ego2global=T, agents=boxes))
        out_scenes.append(Scene(name=name, frames=frames))
    names = list(scenes)
    idx = SceneIndex(grid=TINY, label_format="occ3d", root=str(root), scenes=out_scenes,
                     splits={"val": val if val is not None else names, "train": []})
    path = root / "index.json"
    idx.save(path)
    return path


def straight_poses(n: int, step_voxels: int = 2, x0: float = 0.0, y0: float = 0.0) -> list[np.ndarray]:
    return [pose(x0 + 0.4 * step_voxels * t, y0, 0.0) for t in range(n)]


def turning_poses(n: int) -> list[np.ndarray]:
    """Drives forward, turns left a quarter at frame 3, then forward along +y, with a pause."""
    out = []
    x, y, yaw = 0.0, 0.0, 0.0
    for t in range(n):
        out.append(pose(x, y, yaw))
        if t == 3:
            yaw += math.pi / 2
        elif t == 6:
            pass  # stand still one step
        else:
            x += 0.8 * math.cos(yaw)
            y += 0.8 * math.sin(yaw)
    return out


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: one intra-op thread avoids OpenMP stalls on the busy shared 2-core machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture()
def tiny_grid() -> GridSpec:
    return TINY


@pytest.fixture()
def tiny_index(tmp_path: Path) -> Path:
    """Two val scenes of 12 and 11 frames (straight drive; turn + pause), masks, one parked car."""
    return build_index(tmp_path / "tiny", {"s-straight": straight_poses(12), "s-turn": turning_poses(11)}, agents=True)


@pytest.fixture()
def tiny_builders():
    """The builder functions, for tests that need their own layouts."""
    return {"build_index": build_index, "pose": pose, "straight_poses": straight_poses,
            "turning_poses": turning_poses, "render": render, "world_map": world_map}
