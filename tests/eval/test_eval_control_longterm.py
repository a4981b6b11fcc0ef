"""Pose controllability and long-term rollouts, exercised on the baselines and a tiny moving world."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from occtens.data.index import SceneIndex
from occtens.data.windows import collate_windows
from occtens.eval.baselines import CopyLast, EgoWarpGT, poses_from_motion
from occtens.eval.controllability import (
    COMMANDS,
    evaluate_controllability,
    gt_command,
    lane_change_command,
    turn_command,
)
from occtens.eval.forecast import evaluate_forecast
from occtens.eval.longterm import evaluate_longterm, rollout
from occtens.eval.loop import EvalConfig, make_windows


def _batch(index, H, F, n=2):
    ds = make_windows(index, "val", EvalConfig(history=H, future=F))
    return collate_windows([ds[i] for i in range(n)])


def test_commands(tiny_index):
    index = SceneIndex.load(tiny_index)
    b = _batch(index, 2, 4)
    gt = gt_command(b)
    # the straight scene moves 0.8 m per frame, and GT command poses equal the GT trajectory
    np.testing.assert_allclose(gt[0, :, 0].numpy(), 0.8, atol=1e-6)
    np.testing.assert_allclose(poses_from_motion(gt)[..., :2, 2].numpy(), b["traj"].numpy(), atol=1e-5)
    t = turn_command(b, 0.1)
    np.testing.assert_allclose((t - gt)[..., 2].numpy(), 0.1, atol=1e-12)
    lc = lane_change_command(b, 3.5)
    assert float((lc - gt)[..., 1].sum(-1)[0]) == pytest.approx(3.5)
    end = poses_from_motion(lc)[0, -1, :2, 2]
    assert float(end[1]) == pytest.approx(3.5, abs=1e-6)  # straight GT: exactly the offset


def test_controllability_brackets(tiny_index):
    index = SceneIndex.load(tiny_index)
    g = index.grid
    cfg = EvalConfig(history=2, future=4, batch_size=3)
    ds = make_windows(index, "val", cfg)
    warp = evaluate_controllability(EgoWarpGT(g), ds, g, cfg, progress=False)
    copy = evaluate_controllability(CopyLast(g), ds, g, cfg, progress=False)
    assert set(warp["commands"]) == set(COMMANDS)
    # whole-voxel GT motions (and a quarter turn): the obedient static generator is exact
    assert warp["commands"]["gt"]["static_miou"] == [100.0] * 4
    assert warp["commands"]["gt"]["static_iou"] == [100.0] * 4
    assert warp["commands"]["gt"]["traj_l2"] == pytest.approx([0.0] * 4, abs=1e-5)
    for key in COMMANDS:
        w, c = warp["commands"][key], copy["commands"][key]
        assert w["static_miou_mean"] > c["static_miou_mean"], key
        # the obedient generator agrees with its own command far more than with the others' warps
        assert w["static_miou_wrong_mean"] < w["static_miou_mean"] - 10.0, key
    # ... and copy-last, which ignores every command, scores its own and the wrong commands alike (within 10 points)
    for key in COMMANDS:
        c = copy["commands"][key]
        assert abs(c["static_miou_wrong_mean"] - c["static_miou_mean"]) < 10.0, key
    assert warp["num_windows"] == 13


def test_longterm_rollout_chunks_and_collapse(tiny_index):
    index = SceneIndex.load(tiny_index)
    g = index.grid
    cfg = EvalConfig(history=2, future=8, batch_size=2)
    ds = make_windows(index, "val", cfg)
    # chunked rollout of a whole-voxel warp equals one-shot warping (composition is exact)
    b = collate_windows([ds[i] for i in range(len(ds))])
    one = EgoWarpGT(g).predict(b)["occ"]
    chunked = rollout(EgoWarpGT(g), b, g, chunk=3)
    assert torch.equal(one, chunked)
    copy = evaluate_longterm(CopyLast(g), ds, g, cfg, chunk=3, progress=False)
    warp = evaluate_longterm(EgoWarpGT(g), ds, g, cfg, chunk=3, progress=False)
    assert copy["identical_fraction"] == [1.0] * 8  # copy-last is the collapsed generator
    assert copy["consecutive_iou"] == [100.0] * 8
    assert all(v < 1.0 for v in warp["identical_fraction"][:3])
    # the straight scene moves every frame; the turning scene pauses once (frame 7 == frame 6)
    assert max(warp["gt_identical_fraction"]) <= 0.5
    # per-step GT metrics are the forecast metrics of the same rollout
    fc = evaluate_forecast(EgoWarpGT(g), ds, g, cfg, progress=False)
    assert warp["miou"] == fc["miou"] and warp["iou"] == fc["iou"]
    assert len(warp["miou"]) == 8 and warp["num_windows"] == len(ds)


def test_cli_control_and_longterm(tiny_index, tmp_path):
    import json

    from occtens.cli import main as cli_main

    out = tmp_path / "ctl.json"
    assert cli_main(["eval", "control", "--data", str(tiny_index), "--predictor", "ego-warp-gt", "--history", "2",
                     "--future", "3", "--no-progress", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["commands"]["gt"]["static_miou"] == [100.0] * 3
    assert "| lane-change-left |" in out.with_suffix(".md").read_text()
    out = tmp_path / "lt.json"
    assert cli_main(["eval", "longterm", "--data", str(tiny_index), "--predictor", "copy-last", "--history", "2",
                     "--future", "8", "--chunk", "3", "--no-progress", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["identical_fraction"] == [1.0] * 8 and rep["chunk"] == 3
    assert "identical to previous" in out.with_suffix(".md").read_text()
