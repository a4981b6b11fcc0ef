"""The future is hidden from every predictor: a snooping predictor under each evaluation, the
pose declaration, the pose track of long rollouts, and the world-model hooks of load_predictor."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import occtens.world
from occtens.data.index import SceneIndex
from occtens.data.windows import collate_windows
from occtens.eval.baselines import CopyLast, EgoWarpGT
from occtens.eval.batch import hide_future, pose_kind, predictor_view, window_sizes
from occtens.eval.controllability import evaluate_controllability
from occtens.eval.forecast import evaluate_forecast
from occtens.eval.longterm import evaluate_longterm, rollout
from occtens.eval.loop import EvalConfig, PoseWindows, collate_pose_windows, make_windows
from occtens.eval.planning import evaluate_planning
from occtens.eval.predictors import check_sampling, load_predictor
from occtens.eval.tables import forecast_markdown, planning_markdown


class Snoop:
    """Copy-last that, at every call, records how much of the future it could read."""

    name = "snoop"

    def __init__(self, grid, poses=None, motion=None):
        self.grid = grid
        if poses is not None:
            self.poses = poses
        self.motion = motion  # (dx, dy, dtheta) returned as its own motion, or none
        self.seen: list[dict] = []

    def _look(self, batch):
        H, F = window_sizes(batch)
        agents = [a for a in batch.get("agents", []) if a is not None]
        tokens = [t for t in batch.get("tokens", []) if t is not None]
        self.seen.append({
            "H": H, "F": F,
            "labels": int(batch["labels"].shape[1]) if "labels" in batch else None,
            "ego2global_future": int(batch["ego2global"][:, H:].shape[1]),
            "rel_motion_future": int(batch["rel_motion"][:, H:].shape[1]),
            "rel_valid_future": int(batch["rel_motion_valid"][:, H:].shape[1]),
            "traj": "traj" in batch, "traj_valid": "traj_valid" in batch,
            "masks": int(batch["mask_camera"].shape[1]) if "mask_camera" in batch else None,
            "agents": max([len(a) for a in agents], default=0),
            "tokens": max([len(t) for t in tokens], default=0),
            "last_pose": batch["ego2global"][:, H - 1].clone(),
            "last_rel": batch["rel_motion"][:, H - 1].clone(),
            "last_rel_valid": batch["rel_motion_valid"][:, H - 1].clone(),
        })
        return H, F

    def predict(self, batch):
        H, F = self._look(batch)
        B = batch["rel_motion"].shape[0]
        out = {"traj": torch.zeros(B, F, 2)}
        if "labels" in batch:
            out["occ"] = batch["labels"][:, H - 1 : H].expand(-1, F, -1, -1, -1)
        if self.motion is not None:
            out["motion"] = torch.tensor(self.motion, dtype=torch.float64).expand(B, F, 3)
        return out

    def predict_controlled(self, batch, motion_BF3):
        return self.predict(batch)


def _nothing_future(seen):
    for s in seen:
        assert s["labels"] in (None, s["H"]) and s["masks"] in (None, s["H"])
        assert s["ego2global_future"] == s["rel_motion_future"] == s["rel_valid_future"] == 0
        assert not s["traj"] and not s["traj_valid"]
        assert s["agents"] <= s["H"] and s["tokens"] <= s["H"]


def _future_poses(seen):
    for s in seen:
        assert s["labels"] in (None, s["H"]) and s["masks"] in (None, s["H"])
        assert s["ego2global_future"] == s["rel_motion_future"] == s["rel_valid_future"] == s["F"]
        assert s["traj"] and s["traj_valid"]
        assert s["agents"] <= s["H"] and s["tokens"] <= s["H"]  # future agents are not poses


def _run_all(index, predictor, cfg):
    """Forecast (with camera masks loaded), planning (pose-only and full windows) and longterm."""
    g = index.grid
    mcfg = EvalConfig(history=cfg.history, future=cfg.future, batch_size=cfg.batch_size, camera_mask=True)
    return {
        "forecast": evaluate_forecast(predictor, make_windows(index, "val", mcfg), g, mcfg, progress=False),
        "planning": evaluate_planning(predictor, PoseWindows(index, "val", cfg), cfg,
                                      collate_fn=collate_pose_windows, progress=False),
        "planning_full": evaluate_planning(predictor, make_windows(index, "val", cfg), cfg, progress=False),
        "longterm": evaluate_longterm(predictor, make_windows(index, "val", cfg), g, cfg, chunk=2, progress=False),
    }


def test_predicted_kind_reads_no_future_anywhere(tiny_index):
    index = SceneIndex.load(tiny_index)
    cfg = EvalConfig(history=2, future=4, batch_size=2)
    snoop = Snoop(index.grid)
    reps = _run_all(index, snoop, cfg)
    ctl = evaluate_controllability(snoop, make_windows(index, "val", cfg), index.grid, cfg, progress=False)
    assert len(snoop.seen) > 20
    _nothing_future(snoop.seen)
    assert {r["poses"] for r in reps.values()} == {"predicted"} and ctl["poses"] == "commanded"
    # the real windows do carry everything the view hid (the test could fail)
    b = collate_windows([make_windows(index, "val", EvalConfig(history=2, future=4, camera_mask=True))[0]])
    assert b["ego2global"].shape[1] == 6 and len(b["agents"][0]) == 6 and b["mask_camera"].shape[1] == 6


def test_ground_truth_kind_gets_future_poses_only(tiny_index):
    index = SceneIndex.load(tiny_index)
    cfg = EvalConfig(history=2, future=4, batch_size=2)
    snoop = Snoop(index.grid, poses="ground-truth")
    reps = _run_all(index, snoop, cfg)
    assert len(snoop.seen) > 20
    _future_poses(snoop.seen)
    assert {r["poses"] for r in reps.values()} == {"ground-truth"}
    # pose control gives only the command, whatever the declaration
    snoop.seen.clear()
    ctl = evaluate_controllability(snoop, make_windows(index, "val", cfg), index.grid, cfg, progress=False)
    _nothing_future(snoop.seen)
    assert ctl["poses"] == "commanded"
    md = forecast_markdown([reps["forecast"], {**reps["forecast"], "predictor": "other", "poses": "predicted"}])
    assert "| snoop | ground-truth |" in md and "| other | predicted |" in md
    assert "| snoop | ground-truth |" in planning_markdown(reps["planning"])


def test_gt_baselines_declare_and_undeclared_gt_reader_fails(tiny_index):
    index = SceneIndex.load(tiny_index)
    g = index.grid
    assert pose_kind(EgoWarpGT(g)) == "ground-truth" and pose_kind(CopyLast(g)) == "predicted"
    for name in ("ego-warp-gt", "gt-traj"):
        assert pose_kind(load_predictor(name, g)) == "ground-truth"
    for name in ("copy-last", "ego-warp-cv", "cv-planner"):
        assert pose_kind(load_predictor(name, g)) == "predicted"

    class Cheat(EgoWarpGT):
        poses = "predicted"

    cfg = EvalConfig(history=2, future=4, batch_size=2)
    with pytest.raises(ValueError, match="future poses are hidden"):
        evaluate_forecast(Cheat(g), make_windows(index, "val", cfg), g, cfg, progress=False)

    class Planner:
        name = "reads-traj"
        needs_occupancy = False

        def predict(self, batch):
            return {"traj": batch["traj"]}

    with pytest.raises(KeyError):
        evaluate_planning(Planner(), PoseWindows(index, "val", cfg), cfg, collate_fn=collate_pose_windows,
                          progress=False)

    class Odd(CopyLast):
        poses = "oracle"

    with pytest.raises(ValueError, match="oracle"):
        evaluate_forecast(Odd(g), make_windows(index, "val", cfg), g, cfg, progress=False)


def test_hide_future_view(tiny_index):
    index = SceneIndex.load(tiny_index)
    ds = make_windows(index, "val", EvalConfig(history=3, future=2, camera_mask=True))
    b = collate_windows([ds[0], ds[5]])
    v = hide_future(b)
    assert window_sizes(v) == (3, 2) and "traj" not in v and "traj_valid" not in v
    for k in ("labels", "mask_camera", "mask_lidar", "ego2global", "rel_motion", "rel_motion_valid"):
        assert torch.equal(v[k], b[k][:, :3]), k
    assert v["tokens"] == [t[:3] for t in b["tokens"]] and v["scene"] == b["scene"]
    assert all(len(a) == 3 for a in v["agents"])
    k = hide_future(b, keep_future_poses=True)
    for key in ("ego2global", "rel_motion", "rel_motion_valid", "traj", "traj_valid"):
        assert k[key] is b[key]
    assert k["labels"].shape[1] == 3 and all(len(a) == 3 for a in k["agents"])
    assert predictor_view(b, EgoWarpGT(index.grid))["traj"] is b["traj"]
    with pytest.raises(ValueError, match="secret"):
        hide_future({**b, "secret": 1})


def test_longterm_pose_track_is_the_predictors_own(tiny_index):
    index = SceneIndex.load(tiny_index)
    g = index.grid
    ds = make_windows(index, "val", EvalConfig(history=2, future=6))
    b = collate_windows([ds[0], ds[8]])
    base = b["ego2global"][:, 1].to(torch.float64)  # last GT history pose
    # its own motion: 1 m forward and a quarter turn per step -> chunk 2 starts after two steps
    snoop = Snoop(g, motion=(1.0, 0.0, math.pi / 2))
    rollout(snoop, b, g, chunk=2)
    assert len(snoop.seen) == 3
    _nothing_future(snoop.seen)
    rel = torch.linalg.inv(base) @ snoop.seen[1]["last_pose"]
    # two steps: (1, 0) then 1 m along the turned heading (+y): (1, 1), heading 180 degrees
    np.testing.assert_allclose(rel[:, :2, 3].numpy(), [[1.0, 1.0]] * 2, atol=1e-9)
    np.testing.assert_allclose(rel[:, 0, 0].numpy(), [-1.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(snoop.seen[1]["last_rel"].numpy(), [[1.0, 0.0, math.pi / 2]] * 2)
    # no motion returned: standing still, motion not valid
    still = Snoop(g)
    rollout(still, b, g, chunk=2)
    assert torch.allclose(still.seen[2]["last_pose"], base)
    assert not bool(still.seen[2]["last_rel_valid"].any()) and bool(still.seen[0]["last_rel_valid"].all())
    # a ground-truth predictor's later chunks carry the GT poses of the long window
    gt = Snoop(g, poses="ground-truth")
    rollout(gt, b, g, chunk=2)
    _future_poses(gt.seen)
    assert torch.equal(gt.seen[2]["last_pose"], b["ego2global"][:, 5].to(torch.float64))

    class BadMotion(Snoop):
        def predict(self, batch):
            return {**super().predict(batch), "motion": torch.full((2, 2, 3), float("nan"))}

    with pytest.raises(ValueError, match="motion"):
        rollout(BadMotion(g), b, g, chunk=2)


# ------------------------------------------------------------------ world-model hooks


class _FakeWorld:
    name = "fake-world"

    def __init__(self, grid, poses):
        self.grid = grid
        self.poses = poses

    def predict(self, batch):
        H, F = window_sizes(batch)
        return {"occ": batch["labels"][:, H - 1 : H].expand(-1, F, -1, -1, -1)}


def _fake_loader(calls):
    def load(path, grid, *, device, sampling, poses, keep_exact=False):
        calls.append({"path": path, "grid": grid, "device": device, "sampling": sampling, "poses": poses,
                      **({"keep_exact": True} if keep_exact else {})})
        return _FakeWorld(grid, poses)

    return load


def test_load_predictor_world_folder(tiny_grid, tmp_path, monkeypatch):
    calls: list[dict] = []
    monkeypatch.setattr(occtens.world, "load_predictor", _fake_loader(calls), raising=False)
    s = {"temperature": 0.7, "top_k": 5, "top_p": None, "seed": 3}
    p = load_predictor(str(tmp_path), tiny_grid, device="cuda:1", sampling=s, poses="ground-truth")
    assert p.poses == "ground-truth"
    assert calls == [{"path": tmp_path, "grid": tiny_grid, "device": "cuda:1", "sampling": s, "poses": "ground-truth"}]
    load_predictor(str(tmp_path), tiny_grid)
    assert calls[1]["device"] == "cpu" and calls[1]["sampling"] is None and calls[1]["poses"] == "predicted"

    def broken(*a, **k):
        raise ImportError("No module named 'occtens.world.missing_piece'")

    monkeypatch.setattr(occtens.world, "load_predictor", broken, raising=False)
    with pytest.raises(ImportError, match="missing_piece"):  # surfaces as itself
        load_predictor(str(tmp_path), tiny_grid)


def test_load_predictor_refusals(tiny_grid):
    with pytest.raises(ValueError, match="ground-truth poses by definition"):
        load_predictor("ego-warp-gt", tiny_grid, poses="predicted")
    with pytest.raises(ValueError, match="predicted poses by definition"):
        load_predictor("copy-last", tiny_grid, poses="ground-truth")
    assert load_predictor("copy-last", tiny_grid, poses="predicted").name == "copy-last"
    with pytest.raises(ValueError, match="samples nothing"):
        load_predictor("copy-last", tiny_grid, sampling={"temperature": 1.0, "top_k": None, "top_p": None, "seed": 0})
    with pytest.raises(ValueError, match="poses must be"):
        load_predictor("copy-last", tiny_grid, poses="gt")
    good = {"temperature": 1.0, "top_k": None, "top_p": 0.9, "seed": 0}
    assert check_sampling(good) == good and check_sampling(None) is None
    for bad, msg in (({"temperature": 0.0}, "temperature"), ({"top_k": 0}, "top_k"), ({"top_p": 1.5}, "top_p"),
                     ({"seed": 1.5}, "seed")):
        with pytest.raises(ValueError, match=msg):
            check_sampling({**good, **bad})
    with pytest.raises(ValueError, match="exactly the keys"):
        check_sampling({"temperature": 1.0})


def test_cli_passes_device_sampling_and_poses(tiny_index, tmp_path, monkeypatch, capsys):
    from occtens.cli import main as cli_main

    calls: list[dict] = []
    monkeypatch.setattr(occtens.world, "load_predictor", _fake_loader(calls), raising=False)
    run = tmp_path / "run"
    run.mkdir()
    out = tmp_path / "f.json"
    base = ["--data", str(tiny_index), "--history", "2", "--future", "2", "--no-progress"]
    assert cli_main(["eval", "forecast", "--predictor", str(run), *base, "--device", "cpu", "--temperature", "0.5",
                     "--top-k", "4", "--seed", "7", "--poses", "ground-truth", "--out", str(out)]) == 0
    assert calls[-1]["sampling"] == {"temperature": 0.5, "top_k": 4, "top_p": None, "seed": 7}
    assert calls[-1]["device"] == "cpu" and calls[-1]["poses"] == "ground-truth"
    assert json.loads(out.read_text())["poses"] == "ground-truth"
    assert "| fake-world | ground-truth |" in out.with_suffix(".md").read_text()
    assert cli_main(["eval", "longterm", "--predictor", str(run), *base, "--out", str(out)]) == 0
    assert calls[-1]["sampling"] is None and calls[-1]["poses"] == "predicted" and "keep_exact" not in calls[-1]
    assert cli_main(["eval", "longterm", "--predictor", str(run), *base, "--keep-exact", "--out", str(out)]) == 0
    assert calls[-1]["keep_exact"] is True  # --keep-exact reaches the world model's loader
    rep = json.loads(out.read_text())
    assert rep["poses"] == "predicted" and "predicted poses" in out.with_suffix(".md").read_text()
    capsys.readouterr()
    assert cli_main(["eval", "forecast", "--predictor", "copy-last", *base, "--poses", "ground-truth",
                     "--out", str(out)]) == 1
    assert "predicted poses by definition" in capsys.readouterr().err
    assert cli_main(["eval", "control", "--predictor", "ego-warp-gt", *base, "--poses", "ground-truth",
                     "--out", str(out)]) == 1
    assert "commanded motion" in capsys.readouterr().err
    assert cli_main(["eval", "planning", "--predictor", "cv-planner", *base, "--device", "tpu", "--out", str(out)]) == 1
    assert "tpu" in capsys.readouterr().err
