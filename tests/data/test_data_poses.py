"""Pose maths: hand-computed cases and the VAD trajectory convention pinned on the real fixture."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occtens.data.poses import (
    future_trajectory,
    future_trajectory_masked,
    invert_pose,
    motion_to_matrix,
    pose_matrix,
    relative_motion,
    relative_motions,
    vad_ego_fut_trajs,
    yaw_of,
)
from occtens.data.safe_pickle import load_pickle


def _yaw_pose(x: float, y: float, yaw: float) -> np.ndarray:
    return pose_matrix([x, y, 0.0], [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])


def test_pose_matrix_yaw_and_sign_invariance():
    T = pose_matrix([1, 2, 3], [math.cos(0.25), 0, 0, math.sin(0.25)])  # yaw 0.5
    c, s = math.cos(0.5), math.sin(0.5)
    np.testing.assert_allclose(T[:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    # -q is the same rotation; a non-unit quaternion is normalised
    T2 = pose_matrix([1, 2, 3], [-2 * math.cos(0.25), 0, 0, -2 * math.sin(0.25)])
    np.testing.assert_allclose(T, T2, atol=1e-12)
    assert T.dtype == np.float64
    with pytest.raises(ValueError):
        pose_matrix([0, 0], [1, 0, 0, 0])
    with pytest.raises(ValueError):
        pose_matrix([0, 0, 0], [0, 0, 0, 0])


def test_relative_motion_hand_case():
    # ego heading +y (yaw 90 deg) at (1, 2) moves 3 m along +y and turns by 0.1 rad:
    # in the previous ego frame that is 3 m forward, 0 m left
    prev = _yaw_pose(1, 2, math.pi / 2)
    cur = _yaw_pose(1, 5, math.pi / 2 + 0.1)
    dx, dy, dth = relative_motion(prev, cur)
    assert dx == pytest.approx(3.0, abs=1e-12)
    assert dy == pytest.approx(0.0, abs=1e-12)
    assert dth == pytest.approx(0.1, abs=1e-12)
    # 2 m along global -x from heading +y is 2 m to the ego's left (+y)
    dx, dy, _ = relative_motion(prev, _yaw_pose(-1, 2, math.pi / 2))
    assert (dx, dy) == pytest.approx((0.0, 2.0), abs=1e-12)


def test_relative_motions_chain_back_to_poses():
    rng = np.random.default_rng(0)
    P = [_yaw_pose(10, -3, 2.0)]
    for _ in range(7):
        P.append(P[-1] @ motion_to_matrix(*rng.normal(size=3)))
    P = np.stack(P)
    rel = relative_motions(P)
    assert rel.shape == (8, 3) and np.all(rel[0] == 0)
    # rebuild the poses from the first one and the motions
    Q = [P[0]]
    for t in range(1, 8):
        Q.append(Q[-1] @ motion_to_matrix(*rel[t]))
    np.testing.assert_allclose(np.stack(Q), P, atol=1e-9)
    np.testing.assert_allclose(invert_pose(P) @ P, np.broadcast_to(np.eye(4), P.shape), atol=1e-12)
    assert yaw_of(motion_to_matrix(0, 0, 0.7)) == pytest.approx(0.7)


def test_future_trajectory_hand_case():
    # straight along global +y at 1 m/frame with heading +y: future positions are (k, 0)
    P = np.stack([_yaw_pose(5, k, math.pi / 2) for k in range(6)])
    np.testing.assert_allclose(future_trajectory(P, 1, 3), [[1, 0], [2, 0], [3, 0]], atol=1e-12)
    with pytest.raises(ValueError):
        future_trajectory(P, 3, 3)
    traj, valid = future_trajectory_masked(P, 3, 4)
    np.testing.assert_allclose(traj[:2], [[1, 0], [2, 0]], atol=1e-12)
    assert valid.tolist() == [True, True, False, False] and np.all(traj[2:] == 0)


def _infos(nuscenes_fixtures):
    return load_pickle(nuscenes_fixtures / "nuscenes_mini_infos_val.pkl")["infos"]


def test_vad_convention_reproduces_fixture_all_frames(nuscenes_fixtures):
    infos = _infos(nuscenes_fixtures)
    assert len(infos) == 81
    E = [pose_matrix(f["ego2global_translation"], f["ego2global_rotation"]) for f in infos]
    L = [pose_matrix(f["lidar2ego_translation"], f["lidar2ego_rotation"]) for f in infos]
    worst, checked_steps = 0.0, 0
    for i, f in enumerate(infos):
        # the following frames of the same scene in the info list (it is time-ordered)
        fut = [j for j in range(i + 1, min(i + 7, len(infos))) if infos[j]["scene_token"] == f["scene_token"]]
        traj, mask = vad_ego_fut_trajs(E[i], L[i], [E[j] for j in fut], [L[j] for j in fut], F=6)
        gt, gt_mask = np.asarray(f["gt_ego_fut_trajs"]), np.asarray(f["gt_ego_fut_masks"])
        np.testing.assert_array_equal(mask, gt_mask, err_msg=f"frame {i}: masks differ")
        m = gt_mask > 0
        if m.any():
            worst = max(worst, float(np.abs(traj[m] - gt[m]).max()))
            checked_steps += int(m.sum())
        # our pose fields also reproduce the info's own lidar->global matrix
        np.testing.assert_allclose(E[i] @ L[i], f["pose_mat"], atol=1e-9)
    assert worst < 1e-4, f"worst step error {worst} m"
    assert checked_steps == 81 * 6 - 2 * (1 + 2 + 3 + 4 + 5 + 6)  # two scenes lose steps at their ends


def test_vad_convention_relates_to_ego_trajectory(nuscenes_fixtures):
    """The fixture's cumulative lidar-frame path, mapped into the ego frame and corrected for the
    lidar's lever arm, is our ego-frame future_trajectory: the two conventions agree exactly."""
    infos = _infos(nuscenes_fixtures)[:7]
    E = np.stack([pose_matrix(f["ego2global_translation"], f["ego2global_rotation"]) for f in infos])
    L0 = pose_matrix(infos[0]["lidar2ego_translation"], infos[0]["lidar2ego_rotation"])
    traj = future_trajectory(E, 0, 6)
    assert np.all(np.diff(traj[:, 0]) > 3.0)  # the car drives forward (+x) at ~8.5 m/s
    # VAD stores 2D steps; its lidar-frame z is ~constant (flat ground), take it from the poses
    p_lidar = np.cumsum(np.asarray(infos[0]["gt_ego_fut_trajs"], dtype=np.float64), axis=0)
    rel = np.einsum("ij,kjl->kil", invert_pose(E[0]), E[1:])  # ego_k in ego_0
    for k in range(6):
        lidar_k_in_ego0 = rel[k] @ L0  # same mount for every frame of a scene
        z_l = (invert_pose(L0) @ lidar_k_in_ego0)[2, 3]
        p = L0 @ np.array([p_lidar[k, 0], p_lidar[k, 1], z_l, 1.0])  # lidar origin k in ego_0
        ego_origin = p[:3] - rel[k][:3, :3] @ L0[:3, 3]
        np.testing.assert_allclose(ego_origin[:2], traj[k], atol=1e-4)
