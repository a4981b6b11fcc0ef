"""Ego poses, relative ego motion and planning trajectories, in float64 numpy.

Conventions (docs/architecture.md: Conventions):

- A pose ``T`` is a (4, 4) rigid transform **ego -> global** (row-major, ``p_global = T @ p_ego``).
- The relative motion of frame t is frame t's pose expressed in frame t-1's ego frame,
  ``M = inv(T_{t-1}) @ T_t``, reduced to ``(dx, dy, dtheta) = (M[0,3], M[1,3], atan2(M[1,0], M[0,0]))``.
  z, roll and pitch are dropped (nuScenes ego poses have z = 0). :func:`motion_to_matrix` is the
  inverse map, used by warps.
- A planning trajectory is the positions of frames t+1..t+F in frame t's ego frame (cumulative,
  not per-step), at the keyframe rate (0.5 s for nuScenes).

:func:`vad_ego_fut_trajs` reproduces the *different* convention of the VAD/OccWorld info pickles
(``gt_ego_fut_trajs``) so results on converted data can be compared with the literature; its
docstring pins that convention (tests reproduce the real fixture to < 1e-4 m).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = [
    "quaternion_to_matrix",
    "pose_matrix",
    "invert_pose",
    "yaw_of",
    "relative_motion",
    "relative_motions",
    "motion_to_matrix",
    "future_trajectory",
    "future_trajectory_masked",
    "vad_ego_fut_trajs",
]


def quaternion_to_matrix(rotation_wxyz: Sequence[float]) -> np.ndarray:
    """(w, x, y, z) quaternion (any norm, either sign) -> (3, 3) rotation matrix."""
    q = np.asarray(rotation_wxyz, dtype=np.float64).reshape(-1)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"rotation must be 4 finite numbers (w, x, y, z), got {rotation_wxyz!r}")
    n = float(np.linalg.norm(q))
    if n < 1e-12:
        raise ValueError(f"rotation quaternion {rotation_wxyz!r} has zero norm")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ],
        dtype=np.float64,
    )


def pose_matrix(translation: Sequence[float], rotation_wxyz: Sequence[float]) -> np.ndarray:
    """nuScenes-style (translation [x, y, z], rotation [w, x, y, z]) -> (4, 4) float64 transform."""
    t = np.asarray(translation, dtype=np.float64).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"translation must be 3 finite numbers, got {translation!r}")
    T = np.eye(4, dtype=np.float64)
    T[:3, :3] = quaternion_to_matrix(rotation_wxyz)
    T[:3, 3] = t
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) ``T`` (..., 4, 4), via R^T (exact and cheaper than inv)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def yaw_of(T: np.ndarray) -> np.ndarray | float:
    """Heading (rotation about +z) of transform(s) ``T`` (..., 4, 4): atan2(R[1,0], R[0,0])."""
    T = np.asarray(T, dtype=np.float64)
    y = np.arctan2(T[..., 1, 0], T[..., 0, 0])
    return float(y) if y.ndim == 0 else y


def relative_motion(T_prev: np.ndarray, T_cur: np.ndarray) -> tuple[float, float, float]:
    """Frame ``cur``'s pose in frame ``prev``'s ego frame as (dx, dy, dtheta) (metres, radians)."""
    M = invert_pose(T_prev) @ np.asarray(T_cur, dtype=np.float64)
    return float(M[0, 3]), float(M[1, 3]), float(math.atan2(M[1, 0], M[0, 0]))


def relative_motions(poses_T44: np.ndarray) -> np.ndarray:
    """(T, 4, 4) ego->global poses -> (T, 3) float64 (dx, dy, dtheta); row 0 is zeros."""
    P = np.asarray(poses_T44, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (T, 4, 4), got {P.shape}")
    out = np.zeros((P.shape[0], 3), dtype=np.float64)
    if P.shape[0] > 1:
        M = np.einsum("tij,tjk->tik", invert_pose(P[:-1]), P[1:])
        out[1:, 0] = M[:, 0, 3]
        out[1:, 1] = M[:, 1, 3]
        out[1:, 2] = np.arctan2(M[:, 1, 0], M[:, 0, 0])
    return out


def motion_to_matrix(dx: float, dy: float, dtheta: float) -> np.ndarray:
    """(dx, dy, dtheta) -> (4, 4) planar transform; ``relative_motion`` of (I, result) gives back the input."""
    c, s = math.cos(dtheta), math.sin(dtheta)
    T = np.eye(4, dtype=np.float64)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    T[0, 3], T[1, 3] = dx, dy
    return T


def future_trajectory(poses_T44: np.ndarray, t: int, F: int) -> np.ndarray:
    """(F, 2) float64 positions (x, y) of frames t+1..t+F in frame t's ego frame.

    Raises ValueError when the poses do not reach t+F (use :func:`future_trajectory_masked`).
    """
    P = np.asarray(poses_T44, dtype=np.float64)
    if F < 0 or not 0 <= t < len(P) or t + F > len(P) - 1:
        raise ValueError(f"future_trajectory: frame {t} + {F} future frames needs {t + F + 1} poses, have {len(P)}")
    rel = np.einsum("ij,tjk->tik", invert_pose(P[t]), P[t + 1 : t + 1 + F])
    return rel[:, :2, 3].copy()


def future_trajectory_masked(poses_T44: np.ndarray, t: int, F: int) -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`future_trajectory` near a scene's end: ((F, 2), valid (F,) bool); missing steps are 0."""
    P = np.asarray(poses_T44, dtype=np.float64)
    if not 0 <= t < len(P):
        raise ValueError(f"future_trajectory_masked: frame {t} out of range for {len(P)} poses")
    n = min(F, len(P) - 1 - t)
    traj = np.zeros((F, 2), dtype=np.float64)
    valid = np.zeros(F, dtype=bool)
    if n > 0:
        traj[:n] = future_trajectory(P, t, n)
        valid[:n] = True
    return traj, valid


def vad_ego_fut_trajs(
    ego2global_cur: np.ndarray,
    lidar2ego_cur: np.ndarray,
    fut_ego2global_K44: np.ndarray,
    fut_lidar2ego_K44: np.ndarray,
    F: int = 6,
) -> tuple[np.ndarray, np.ndarray]:
    """The VAD/OccWorld ``gt_ego_fut_trajs`` / ``gt_ego_fut_masks`` of one sample, from poses.

    Convention (found on, and pinned against, the real fixture ``nuscenes_mini_infos_val.pkl``):

    1. Each keyframe's **lidar** pose in the global frame, ``L_k = ego2global_k @ lidar2ego_k``
       (both from the info's ``*_translation`` / ``*_rotation (w, x, y, z)`` fields; this equals
       the info's ``pose_mat``).
    2. The positions of the future lidar origins in the **current lidar frame** (nuScenes LIDAR_TOP:
       x right, y forward, z up, which is why the first step reads ~(0.08, 4.25) for a car driving
       forward at 8.5 m/s): ``p_k = (inv(L_0) @ L_k)[:3, 3]``, with ``p_0 = 0``.
    3. **Per-step displacements** ``d_k = p_k - p_{k-1}`` for k = 1..F, keeping (x, y).
    4. Steps past the scene's end are masked (mask 0) and stored as zero displacement (VAD repeats
       the last position, so the difference is 0).

    ``fut_*_K44`` are the K <= F following keyframes of the same scene. Returns ((F, 2) float64,
    (F,) float64 mask in {0, 1}) like the pickle. Note this differs from :func:`future_trajectory`
    (ego frame, cumulative): the project's own trajectories use the ego frame.
    """
    L0 = np.asarray(ego2global_cur, dtype=np.float64) @ np.asarray(lidar2ego_cur, dtype=np.float64)
    Ek = np.asarray(fut_ego2global_K44, dtype=np.float64).reshape(-1, 4, 4)
    Lk = np.asarray(fut_lidar2ego_K44, dtype=np.float64).reshape(-1, 4, 4)
    if len(Ek) != len(Lk):
        raise ValueError(f"vad_ego_fut_trajs: {len(Ek)} future ego poses but {len(Lk)} lidar2ego transforms")
    K = min(len(Ek), F)
    pts = np.zeros((K + 1, 3), dtype=np.float64)
    if K:
        rel = np.einsum("ij,kjl->kil", invert_pose(L0), np.einsum("kij,kjl->kil", Ek[:K], Lk[:K]))
        pts[1:] = rel[:, :3, 3]
    traj = np.zeros((F, 2), dtype=np.float64)
    traj[:K] = (pts[1:] - pts[:-1])[:, :2]
    mask = np.zeros(F, dtype=np.float64)
    mask[:K] = 1.0
    return traj, mask
