"""Warps and baseline predictors: exact recovery of hand-moved grids, CV extrapolation, interface."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from occtens.data.poses import future_trajectory, motion_to_matrix, relative_motions
from occtens.eval.baselines import (
    BASELINE_NAMES,
    BASELINES,
    ConstantVelocityPlanner,
    CopyLast,
    EgoWarpCV,
    EgoWarpGT,
    GroundTruthPlanner,
    cv_future_poses,
)
from occtens.eval.batch import hide_future, pose_kind, predictor_view, window_sizes
from occtens.eval.predictors import load_predictor
from occtens.data.warp import se2_from_motion, warp_labels


def _random_grid(grid, seed=0):
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.integers(0, grid.num_classes, size=grid.shape).astype(np.uint8))


def test_se2_from_motion_matches_data_poses():
    m = torch.tensor([[1.5, -0.3, 0.2], [0.0, 2.0, -1.1]])
    ours = se2_from_motion(m)
    for i in range(2):
        ref = motion_to_matrix(*m[i].tolist())
        np.testing.assert_allclose(ours[i][:2, :2].numpy(), ref[:2, :2], atol=1e-7)
        np.testing.assert_allclose(ours[i][:2, 2].numpy(), ref[:2, 3], atol=1e-7)


def test_warp_translation_by_whole_voxels(tiny_grid):
    L = _random_grid(tiny_grid)
    X, Y, Z = tiny_grid.shape
    # ego moves forward 3 voxels and 2 voxels left: target voxel (i, j) sees source (i + 3, j + 2)
    T = se2_from_motion(torch.tensor([[[3 * 0.4, 2 * 0.4, 0.0]]]))
    out, valid = warp_labels(L[None], T, tiny_grid)
    expect = torch.full_like(L, tiny_grid.free_index)
    expect[: X - 3, : Y - 2] = L[3:, 2:]
    assert torch.equal(out[0, 0], expect)
    assert int(valid.sum()) == (X - 3) * (Y - 2)


def test_warp_quarter_turn(tiny_grid):
    L = _random_grid(tiny_grid, 1)
    X, Y, _ = tiny_grid.shape
    T = se2_from_motion(torch.tensor([[[0.0, 0.0, math.pi / 2]]]))
    out, valid = warp_labels(L[None], T, tiny_grid)
    # a point (x, y) of the turned frame is (-y, x) in the source frame; centres are symmetric,
    # so x-index i <-> -x-index X-1-i: target (i, j) = source (X-1-j, i)
    expect = torch.empty_like(L)
    for i in range(X):
        for j in range(Y):
            expect[i, j] = L[X - 1 - j, i]
    assert torch.equal(out[0, 0], expect) and bool(valid.all())


def _batch_from_poses(frames_TXYZ, poses_T44, H):
    """A collated batch of one window (contract 4 fields the baselines read)."""
    T = len(poses_T44)
    P = np.stack(poses_T44)
    rel = relative_motions(P).astype(np.float32)
    valid = np.ones(T, dtype=bool)
    valid[0] = False
    return {
        "labels": torch.from_numpy(np.stack(frames_TXYZ))[None],
        "rel_motion": torch.from_numpy(rel)[None],
        "rel_motion_valid": torch.from_numpy(valid)[None],
        "traj": torch.from_numpy(future_trajectory(P, H - 1, T - H).astype(np.float32))[None],
        "traj_valid": torch.ones(1, T - H, dtype=torch.bool),
        "ego2global": torch.from_numpy(P)[None],
        "agents": [None],
        "history": H,
        "future": T - H,
    }


def test_ego_warp_gt_recovers_moved_world(tiny_grid, tiny_builders):
    b = tiny_builders
    world = b["world_map"](3)
    # an arbitrary global offset and heading, then whole-voxel moves and a quarter turn
    base = b["pose"](2.0, -1.2, math.pi / 2)
    steps = [motion_to_matrix(0.8, 0, 0), motion_to_matrix(0.8, 0, 0), motion_to_matrix(0.4, 0.4, 0),
             motion_to_matrix(0, 0, math.pi / 2), motion_to_matrix(1.2, 0, 0)]
    poses = [base]
    for s in steps:
        poses.append(poses[-1] @ s)
    frames = [b["render"](world, p) for p in poses]
    H = 2
    batch = _batch_from_poses(frames, poses, H)
    pred = EgoWarpGT(tiny_grid).predict(predictor_view(batch, EgoWarpGT(tiny_grid)))["occ"]
    # where the warp had a source voxel, it must reproduce the rendered future frame exactly
    from occtens.eval.baselines import gt_future_poses

    _, valid = warp_labels(batch["labels"][:, H - 1], gt_future_poses(batch), tiny_grid)
    gt = batch["labels"][0, H:]
    for f in range(len(poses) - H):
        v = valid[0, f]
        assert v.float().mean() > 0.3
        assert torch.equal(pred[0, f][v], gt[f][v])
        assert bool((pred[0, f][~v] == tiny_grid.free_index).all())
    # copy-last is worse at every step (the world moved)
    cl = CopyLast(tiny_grid).predict(batch)["occ"]
    for f in range(len(poses) - H):
        assert (cl[0, f] == gt[f]).float().mean() < (pred[0, f] == gt[f]).float().mean()


def test_ego_warp_cv_and_cv_planner(tiny_grid):
    L = _random_grid(tiny_grid, 2)
    # history: frame 0 -> frame 1 moved 2 voxels forward; CV repeats it
    poses = [np.eye(4), motion_to_matrix(0.8, 0, 0)]
    for _ in range(3):
        poses.append(poses[-1] @ motion_to_matrix(5.0, 1.0, 0.3))  # the future (ignored by CV)
    frames = [L.numpy()] * len(poses)
    batch = _batch_from_poses(frames, poses, H=2)
    out = EgoWarpCV(tiny_grid).predict(hide_future(batch))
    X, Y, _ = tiny_grid.shape
    for f in range(3):
        k = 2 * (f + 1)
        expect = torch.full_like(L, tiny_grid.free_index)
        expect[: X - k] = L[k:]
        assert torch.equal(out["occ"][0, f], expect)
    np.testing.assert_allclose(out["traj"][0].numpy(), [[0.8, 0], [1.6, 0], [2.4, 0]], atol=1e-6)


def test_cv_with_yaw_rate_matches_pose_composition():
    m = (1.0, 0.2, 0.15)
    P = [np.eye(4)]
    for _ in range(1 + 6):
        P.append(P[-1] @ motion_to_matrix(*m))
    batch = {
        "rel_motion": torch.from_numpy(relative_motions(np.stack(P)).astype(np.float32))[None, :8],
        "rel_motion_valid": torch.ones(1, 8, dtype=torch.bool),
        "traj": torch.zeros(1, 6, 2),
        "history": 2,
        "future": 6,
    }
    traj = cv_future_poses(batch)[0, :, :2, 2].numpy()
    # independent: the true future of a constant motion, via the data layer's trajectory code
    np.testing.assert_allclose(traj, future_trajectory(np.stack(P), 1, 6), atol=1e-5)
    # stationary when the last motion is not valid
    batch["rel_motion_valid"][:, 1] = False
    assert float(cv_future_poses(batch)[..., :2, 2].abs().max()) == 0.0


def test_copy_last_and_hidden_future(tiny_grid):
    L = _random_grid(tiny_grid, 4)
    frames = [np.zeros(tiny_grid.shape, np.uint8), L.numpy(), np.ones(tiny_grid.shape, np.uint8)]
    batch = _batch_from_poses(frames, [np.eye(4)] * 3, H=2)
    hidden = hide_future(batch)
    assert hidden["labels"].shape[1] == 2 and window_sizes(hidden) == (2, 1)
    assert torch.equal(batch["labels"][0, 2], torch.ones(tiny_grid.shape, dtype=torch.uint8))  # untouched
    out = CopyLast(tiny_grid).predict(hidden)["occ"]
    assert out.shape == (1, 1, *tiny_grid.shape) and torch.equal(out[0, 0], L)
    assert "occ" in ConstantVelocityPlanner(tiny_grid).predict(hidden)


def test_load_predictor_errors(tiny_grid, tmp_path):
    for name in BASELINE_NAMES:
        assert load_predictor(name, tiny_grid).name == name
    with pytest.raises(ValueError) as e:
        load_predictor("no-such-thing", tiny_grid)
    for name in BASELINE_NAMES:
        assert name in str(e.value)


def test_one_table_of_baseline_names(tiny_grid):
    assert BASELINE_NAMES == tuple(BASELINES) == ("copy-last", "ego-warp-gt", "ego-warp-cv", "cv-planner", "gt-traj")
    for name, cls in BASELINES.items():
        assert cls(tiny_grid).name == name
    assert pose_kind(GroundTruthPlanner(tiny_grid)) == pose_kind(EgoWarpGT(tiny_grid)) == "ground-truth"
