"""Planning metrics: raster rule, hand-made collisions, exclusion rule, and the real fixture pickle."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from occtens.eval.planning import (
    BEVSpec,
    PlanningAccumulator,
    box_collisions,
    headings_from_traj,
    rasterize_boxes_bev,
)


def _box(x, y, l=4.0, w=2.0, yaw=0.0, label=4):
    return np.array([x, y, 0.5, l, w, 1.5, yaw, label], dtype=np.float32)


def test_headings_follow_direction_of_travel():
    traj = torch.tensor([[[1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [0.0, 1.0]]])
    h = headings_from_traj(traj)[0]
    np.testing.assert_allclose(h.numpy(), [0.0, math.pi / 2, math.pi / 2, math.pi], atol=1e-9)


def test_collisions_by_hand():
    # agent: a 4 x 2 m car centred 6 m ahead. Ego box (4.084 x 1.85) centred at x reaches x +- 2.042
    agents = [[_box(6.0, 0.0)] * 1]
    traj = torch.tensor([[[1.0, 0.0]]])  # front bumper at 3.04 < car rear at 4.0: no collision
    box, point = box_collisions(traj, [[np.stack(a) for a in agents[0]]])
    assert not box[0, 0] and not point[0, 0]
    traj = torch.tensor([[[3.0, 0.0]]])  # front at 5.04 > 4.0: overlap, centre still outside the car
    box, point = box_collisions(traj, [[np.stack(agents[0])]])
    assert box[0, 0] and not point[0, 0]
    traj = torch.tensor([[[6.2, 0.1]]])  # centre inside the car
    box, point = box_collisions(traj, [[np.stack(agents[0])]])
    assert box[0, 0] and point[0, 0]
    # side by side with a 1 m gap laterally (ego half width 0.925 + car half width 1 + 1): no collision
    traj = torch.tensor([[[6.0, 2.925 + 0.3]]])
    box, _ = box_collisions(traj, [[np.stack(agents[0])]])
    assert not box[0, 0]
    # no agents at all
    box, point = box_collisions(torch.tensor([[[0.0, 0.0]]]), [[np.zeros((0, 8), np.float32)]])
    assert not box.any() and not point.any()


def test_local_rule_equals_full_raster():
    """box_collisions evaluates the raster rule near the ego only; compare with the full raster."""
    rng = np.random.default_rng(0)
    bev = BEVSpec()
    from occtens.eval.planning import EGO_LENGTH, EGO_WIDTH

    n_hits = 0
    for trial in range(30):
        boxes = np.stack([_box(*rng.uniform(-8, 8, 2), l=rng.uniform(0.3, 6), w=rng.uniform(0.3, 3),
                               yaw=rng.uniform(-3, 3)) for _ in range(rng.integers(0, 6))] or [_box(99, 99)])
        traj = torch.from_numpy(rng.uniform(-8, 8, (1, 2, 2)))
        box, point = box_collisions(traj, [[boxes, boxes]], bev)
        full = rasterize_boxes_bev(boxes, bev)
        ego_rast = rasterize_boxes_bev(
            np.array([[traj[0, f, 0], traj[0, f, 1], 0, EGO_LENGTH, EGO_WIDTH, 1, float(headings_from_traj(traj)[0, f]), 0]
                      for f in range(2)]).reshape(2, 8)[:1], bev)
        assert bool(box[0, 0]) == bool((full & ego_rast).any())
        ij = bev.cell_of(traj[0, 0])
        assert bool(point[0, 0]) == bool(full[ij[0], ij[1]])
        n_hits += int(box[0, 0])
    assert 0 < n_hits < 30


def test_exclusion_rule_and_rates():
    acc = PlanningAccumulator(steps=2)
    car = np.stack([_box(6.0, 0.0)])
    nothing = np.zeros((0, 8), np.float32)
    # window 0: GT drives into the car at step 1 (excluded), prediction collides at step 0 (counted)
    # window 1: GT clear, prediction clear
    gt = torch.tensor([[[1.0, 0.0], [6.0, 0.0]], [[1.0, 0.0], [2.0, 0.0]]])
    pred = torch.tensor([[[3.5, 0.0], [6.0, 0.0]], [[1.0, 0.3], [2.0, 0.4]]])
    # agents: all T = 3 frames of each window (H = 1, F = 2); the accumulator uses the last F
    agents = [[nothing, car, car], [nothing, nothing, nothing]]
    acc.update(pred, gt, torch.ones(2, 2, dtype=torch.bool), agents)
    r = acc.compute()
    assert r["collision_box"][0] == pytest.approx(50.0)  # 1 of 2 eligible
    assert r["gt_collisions_excluded_box"] == [0, 1]
    assert r["collision_box"][1] == pytest.approx(0.0)  # window 0 excluded, window 1 clear: 0 / 1
    assert r["collision_box_mean_upto"][1] == pytest.approx(100 * 1 / 3)
    l2 = [np.mean([2.5, 0.3]), np.mean([0.0, 0.4])]
    np.testing.assert_allclose(r["l2_at"], l2, rtol=1e-6)
    np.testing.assert_allclose(r["l2_mean_upto"], [l2[0], np.mean(l2)], rtol=1e-6)


# ----------------------------------------------------------------------------- the real fixture
def _fixture_index(nuscenes_fixtures):
    from occtens.data.readers.occworld import read_occworld_pkl

    return read_occworld_pkl(nuscenes_fixtures / "nuscenes_mini_infos_val.pkl", nuscenes_fixtures)


def _quat_matrix(w, x, y, z):
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _independent_cv_l2(nuscenes_fixtures, H=4, F=6):
    """From the raw pickle fields (own quaternion code, own loop): CV = the last motion repeated.

    The motion of frame t is its pose in frame t-1's ego frame from the full 3D poses, reduced to
    (dx, dy, yaw) (contract 3); the extrapolation composes it step by step in SE(2).
    """
    from occtens.data.safe_pickle import load_pickle

    infos = load_pickle(nuscenes_fixtures / "nuscenes_mini_infos_val.pkl")["infos"]
    by_scene: dict[str, list] = {}
    for it in infos:
        by_scene.setdefault(it["scene_token"], []).append(it)
    errs = []
    for frames in by_scene.values():
        E = []
        for f in frames:
            T = np.eye(4)
            T[:3, :3] = _quat_matrix(*f["ego2global_rotation"])
            T[:3, 3] = f["ego2global_translation"]
            E.append(T)
        for s in range(len(frames) - H - F + 1):
            t0 = s + H - 1
            rel = np.linalg.inv(E[t0 - 1]) @ E[t0]
            dx, dy, dth = rel[0, 3], rel[1, 3], math.atan2(rel[1, 0], rel[0, 0])
            x = y = head = 0.0
            e = []
            for k in range(1, F + 1):
                x, y = x + math.cos(head) * dx - math.sin(head) * dy, y + math.sin(head) * dx + math.cos(head) * dy
                head += dth
                g = (np.linalg.inv(E[t0]) @ E[t0 + k])[:2, 3]
                e.append(math.hypot(x - g[0], y - g[1]))
            errs.append(e)
    return np.array(errs)  # (windows, F)


def test_fixture_gt_traj_scores_zero_and_cv_planner_pinned(nuscenes_fixtures):
    from occtens.eval.baselines import ConstantVelocityPlanner, GroundTruthPlanner
    from occtens.eval.loop import EvalConfig, PoseWindows, collate_pose_windows
    from occtens.eval.planning import evaluate_planning

    index = _fixture_index(nuscenes_fixtures)
    cfg = EvalConfig(history=4, future=6, batch_size=8)
    ds = PoseWindows(index, "val", cfg)
    assert len(ds) == (40 - 9) + (41 - 9)  # 63 windows of 10 frames in the 81 frames
    gt = evaluate_planning(GroundTruthPlanner(index.grid), ds, cfg, collate_fn=collate_pose_windows, progress=False)
    assert gt["num_windows"] == 63 and gt["windows_without_agents"] == 0
    assert max(gt["l2_at"]) < 1e-5
    assert gt["collision_box"] == [0.0] * 6 and gt["collision_point"] == [0.0] * 6
    assert sum(gt["collision_steps"]) == 63 * 6
    # on this data the GT ego box never overlaps an agent raster, so nothing needed excluding
    # (a sign the boxes are in the right frame and orientation)
    assert gt["gt_collisions_excluded_box"] == [0] * 6

    cv = evaluate_planning(ConstantVelocityPlanner(index.grid), ds, cfg, collate_fn=collate_pose_windows,
                           progress=False)
    ref = _independent_cv_l2(nuscenes_fixtures)
    assert ref.shape == (63, 6)
    np.testing.assert_allclose(cv["l2_at"], ref.mean(0), atol=2e-5)
    at = [cv["l2_at_1s"], cv["l2_at_2s"], cv["l2_at_3s"]]
    upto = [cv["l2_mean_upto_1s"], cv["l2_mean_upto_2s"], cv["l2_mean_upto_3s"]]
    np.testing.assert_allclose(at, ref.mean(0)[[1, 3, 5]], atol=2e-5)
    np.testing.assert_allclose(upto, [ref.mean(0)[: k + 1].mean() for k in (1, 3, 5)], atol=2e-5)
    # pinned (values of the independent computation above, metres) so a regression shows up
    np.testing.assert_allclose(at, PINNED_CV_L2_AT, atol=1e-4)
    np.testing.assert_allclose(upto, PINNED_CV_L2_UPTO, atol=1e-4)
    for key in ("collision_box", "collision_point"):
        assert all(v is not None and 0.0 <= v <= 100.0 for v in cv[key])
    json.dumps(cv)  # serialisable


# scene-0103 + scene-0916, 63 windows of 4 + 6 frames, CV = last motion repeated (metres)
PINNED_CV_L2_AT = [0.52247, 1.77323, 3.80222]
PINNED_CV_L2_UPTO = [0.34810, 0.87969, 1.66929]


def test_cli_planning_on_fixture_index(nuscenes_fixtures, tmp_path):
    from occtens.cli import main as cli_main

    idx_path = tmp_path / "mini.json"
    _fixture_index(nuscenes_fixtures).save(idx_path)
    out = tmp_path / "plan.json"
    rc = cli_main(["eval", "planning", "--data", str(idx_path), "--split", "val", "--predictor", "cv-planner",
                   "--batch-size", "4", "--no-progress", "--out", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    for key in ("protocol", "history", "future", "num_windows", "step_seconds", "l2_at", "l2_mean_upto",
                "collision_box", "collision_point", "l2_at_avg", "collision_box_avg", "collision_point_avg"):
        assert key in rep, key
    assert rep["num_windows"] == 63 and rep["step_seconds"] == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    np.testing.assert_allclose([rep["l2_at_1s"], rep["l2_at_2s"], rep["l2_at_3s"]], PINNED_CV_L2_AT, atol=1e-4)
    assert rep["l2_at_avg"] == pytest.approx(np.mean(PINNED_CV_L2_AT), abs=1e-4)
    md = out.with_suffix(".md").read_text()
    assert "| cv-planner |" in md and "ST-P3" in md
