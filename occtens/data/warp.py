"""Batched rigid warps of occupancy grids in the BEV plane (torch, nearest neighbour).

Why beside and not in ``occtens.data.poses``: poses.py is the numpy reference for single poses
(contract 3); the baselines, the controllability metric and the world model's warp prior need the
same SE(2) algebra on *batches* of tensors and a grid resampler, so this module holds only the
batched tensor counterparts (``se2_from_motion`` builds what ``poses.motion_to_matrix`` builds,
tested against it) plus the resampler. It sits in the data layer because the token cache (below
the world model and the evaluation) warps frames too.

Conventions: a motion (dx, dy, dtheta) is frame t's pose in frame t-1's ego frame (contract 3),
i.e. the 3x3 matrix ``M`` maps coordinates in frame t to coordinates in frame t-1. To render the
grid as seen from frame t out of a grid in frame s, every voxel centre p of frame t is mapped to
q = T p with T = pose of frame t in frame s, and the source label at the voxel containing q is
copied; centres that land outside the source grid become free. z is untouched (ego poses are
planar, docs/architecture.md: Conventions), so dynamic classes simply move with the static world.
"""

from __future__ import annotations

import torch

from occtens.grid import GridSpec

__all__ = ["se2_from_motion", "se2_from_poses", "se2_power", "warp_labels", "traj_from_se2"]


def se2_from_motion(motion_N3: torch.Tensor) -> torch.Tensor:
    """(..., 3) (dx, dy, dtheta) -> (..., 3, 3) float64 homogeneous matrices (frame t -> frame t-1)."""
    m = motion_N3.to(torch.float64)
    c, s = torch.cos(m[..., 2]), torch.sin(m[..., 2])
    out = torch.zeros(*m.shape[:-1], 3, 3, dtype=torch.float64, device=m.device)
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 0, 2] = m[..., 0]
    out[..., 1, 2] = m[..., 1]
    out[..., 2, 2] = 1.0
    return out


def se2_from_poses(ego2global_ref_44: torch.Tensor, ego2global_44: torch.Tensor) -> torch.Tensor:
    """Pose of frames ``ego2global`` in the ego frame of ``ego2global_ref``, reduced to SE(2).

    Shapes broadcast: ``(..., 4, 4)`` each -> ``(..., 3, 3)`` float64. The yaw is read from the
    rotation's x axis projected on the ground plane, the translation's z is dropped.
    """
    ref = ego2global_ref_44.to(torch.float64)
    cur = ego2global_44.to(torch.float64)
    rel = torch.linalg.solve(ref, cur)  # ref^-1 @ cur
    yaw = torch.atan2(rel[..., 1, 0], rel[..., 0, 0])
    motion = torch.stack([rel[..., 0, 3], rel[..., 1, 3], yaw], dim=-1)
    return se2_from_motion(motion)


def se2_power(step_33: torch.Tensor, n: int) -> torch.Tensor:
    """(..., 3, 3) -> (..., n, 3, 3): step^1 .. step^n (repeating one rigid motion n times)."""
    outs = []
    cur = step_33.to(torch.float64)
    acc = cur
    for _ in range(n):
        outs.append(acc)
        acc = acc @ cur
    return torch.stack(outs, dim=-3)


def traj_from_se2(T_NF33: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) poses -> (..., 2) positions (float32)."""
    return T_NF33[..., :2, 2].to(torch.float32)


def warp_labels(
    src_BXYZ: torch.Tensor, T_BF33: torch.Tensor, grid: GridSpec
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render ``src`` as seen from F target poses: returns (labels (B, F, X, Y, Z) uint8, valid (B, F, X, Y)).

    ``T_BF33[b, f]`` is target frame f's pose in the source grid's ego frame. ``valid`` marks the
    BEV cells whose source lies inside the grid (the others are filled with free).
    """
    if src_BXYZ.dim() != 4:
        raise ValueError(f"warp_labels: src must be (B, X, Y, Z), got {tuple(src_BXYZ.shape)}")
    B, X, Y, Z = src_BXYZ.shape
    if (X, Y, Z) != tuple(grid.shape):
        raise ValueError(f"warp_labels: src grid {(X, Y, Z)} does not match {grid.name} {grid.shape}")
    if T_BF33.dim() != 4 or T_BF33.shape[0] != B or T_BF33.shape[-2:] != (3, 3):
        raise ValueError(f"warp_labels: T must be (B, F, 3, 3), got {tuple(T_BF33.shape)}")
    dev = src_BXYZ.device
    T = T_BF33.to(device=dev, dtype=torch.float64)
    vx, vy = float(grid.voxel_size[0]), float(grid.voxel_size[1])
    x0, y0 = float(grid.range_min[0]), float(grid.range_min[1])
    xs = x0 + (torch.arange(X, dtype=torch.float64, device=dev) + 0.5) * vx  # (X,)
    ys = y0 + (torch.arange(Y, dtype=torch.float64, device=dev) + 0.5) * vy  # (Y,)
    r00, r01, tx = T[..., 0, 0, None, None], T[..., 0, 1, None, None], T[..., 0, 2, None, None]  # (B, F, 1, 1)
    r10, r11, ty = T[..., 1, 0, None, None], T[..., 1, 1, None, None], T[..., 1, 2, None, None]
    px = xs.view(1, 1, X, 1)
    py = ys.view(1, 1, 1, Y)
    qx = r00 * px + r01 * py + tx  # (B, F, X, Y)
    qy = r10 * px + r11 * py + ty
    ix = torch.floor((qx - x0) / vx).to(torch.int64)
    iy = torch.floor((qy - y0) / vy).to(torch.int64)
    valid = (ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y)
    ix.clamp_(0, X - 1)
    iy.clamp_(0, Y - 1)
    b = torch.arange(B, device=dev).view(B, 1, 1, 1)
    out = src_BXYZ[b, ix, iy]  # (B, F, X, Y, Z)
    out[~valid] = grid.free_index
    return out, valid
