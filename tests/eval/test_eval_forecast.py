"""Forecast evaluation on real windows of a tiny index: protocols, masks, CLI, and torchrun = 1 process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from occtens.cli import main as cli_main
from occtens.data.index import SceneIndex
from occtens.data.windows import OccWindows
from occtens.eval.baselines import CopyLast, EgoWarpGT
from occtens.eval.forecast import evaluate_forecast
from occtens.eval.loop import EvalConfig, make_windows
from occtens.eval.metrics import SemanticIoU

REPO = Path(__file__).resolve().parents[2]


def _independent_copy_last(index: SceneIndex, split: str, H: int, F: int, starts: str, camera: bool):
    """Straight from the windows, without the evaluation loop: confusion matrices of copy-last."""
    ds = OccWindows(index, split, history=H, future=F, starts=starts, load_masks=camera)
    g = index.grid
    acc = SemanticIoU(g.num_classes, g.free_index, steps=F)
    for i in range(len(ds)):
        it = ds[i]
        for f in range(F):
            m = it["mask_camera"][H + f] if camera else None
            acc.update(it["labels"][H - 1], it["labels"][H + f], f, m)
    return acc, len(ds)


@pytest.mark.parametrize("protocol,camera", [("occworld", False), ("dome", False), ("occworld", True)])
def test_forecast_equals_independent_accumulation(tiny_index, protocol, camera):
    index = SceneIndex.load(tiny_index)
    cfg = EvalConfig(protocol=protocol, history=2, future=4, camera_mask=camera, batch_size=3)
    ds = make_windows(index, "val", cfg)
    rep = evaluate_forecast(CopyLast(index.grid), ds, index.grid, cfg, progress=False)
    acc, n = _independent_copy_last(index, "val", 2, 4, "all" if protocol == "occworld" else "first", camera)
    ref = acc.compute()
    assert rep["num_windows"] == n == (2 if protocol == "dome" else (12 - 6 + 1) + (11 - 6 + 1))
    assert rep["miou"] == ref["miou"] and rep["iou"] == ref["iou"]
    assert rep["protocol"] == protocol + ("+camera-mask" if camera else "")
    assert rep["step_seconds"] == [0.5, 1.0, 1.5, 2.0]
    assert rep["headline_steps"] == {"1s": 1, "2s": 3}
    assert rep["miou_avg"] == pytest.approx((rep["miou"][1] + rep["miou"][3]) / 2)


def test_ego_warp_gt_beats_copy_last_on_moving_world(tiny_index):
    index = SceneIndex.load(tiny_index)
    cfg = EvalConfig(history=2, future=4, batch_size=2)
    ds = make_windows(index, "val", cfg)
    cl = evaluate_forecast(CopyLast(index.grid), ds, index.grid, cfg, progress=False)
    wg = evaluate_forecast(EgoWarpGT(index.grid), ds, index.grid, cfg, progress=False)
    for f in range(4):
        assert wg["miou"][f] > cl["miou"][f] and wg["iou"][f] > cl["iou"][f]


def test_cli_forecast_writes_json_and_markdown(tiny_index, tmp_path, capsys):
    out = tmp_path / "res" / "fc.json"
    rc = cli_main(["eval", "forecast", "--data", str(tiny_index), "--split", "val", "--predictor", "ego-warp-cv",
                   "--history", "2", "--future", "6", "--batch-size", "2", "--no-progress", "--save-examples", "3",
                   "--out", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    from occtens.data.forecast_file import load_forecast

    assert len(rep["examples"]) == 3
    fc = load_forecast(rep["examples"][0])
    assert fc.pred.shape == (6, 20, 20, 2) and fc.gt.shape == (6, 20, 20, 2) and fc.history.shape == (2, 20, 20, 2)
    for key in ("protocol", "history", "future", "num_windows", "step_seconds", "miou", "iou", "miou_avg", "iou_avg",
                "miou_present", "per_class_iou"):
        assert key in rep, key
    assert rep["history"] == 2 and rep["future"] == 6 and len(rep["miou"]) == 6
    assert rep["headline_steps"] == {"1s": 1, "2s": 3, "3s": 5}
    assert rep["miou_avg"] == pytest.approx(np.mean([rep["miou"][k] for k in (1, 3, 5)]))
    md = out.with_suffix(".md").read_text()
    assert "| ego-warp-cv |" in md and "mIoU (%) 1s" in md and "| road |" in md
    # a predictor that is neither a baseline nor a folder: a one-line error naming the baselines
    rc = cli_main(["eval", "forecast", "--data", str(tiny_index), "--predictor", "nope", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "copy-last" in err and "ego-warp-gt" in err and "nope" in err


_DIST_SCRIPT = """
import json, sys
import torch.distributed as dist
from occtens.data.index import SceneIndex
from occtens.eval.baselines import EgoWarpCV
from occtens.eval.forecast import evaluate_forecast
from occtens.eval.loop import EvalConfig, make_windows
from occtens.eval.metrics import SemanticIoU
dist.init_process_group("gloo")
index = SceneIndex.load(sys.argv[1])
cfg = EvalConfig(history=2, future=4, batch_size=2)
rep = evaluate_forecast(EgoWarpCV(index.grid), make_windows(index, "val", cfg), index.grid, cfg, progress=False)
from occtens.eval.baselines import ConstantVelocityPlanner
from occtens.eval.loop import PoseWindows, collate_pose_windows
from occtens.eval.planning import evaluate_planning
plan = evaluate_planning(ConstantVelocityPlanner(index.grid), PoseWindows(index, "val", cfg), cfg,
                         collate_fn=collate_pose_windows, progress=False)
# a raw accumulator too: rank r adds r + 1 to every count, so the sum shows both ranks took part
acc = SemanticIoU(3, 2)
import numpy as np
acc.update(np.zeros(dist.get_rank() + 1, dtype=np.uint8), np.zeros(dist.get_rank() + 1, dtype=np.uint8))
acc.all_reduce()
if dist.get_rank() == 0:
    rep["raw_tp0"] = int(acc.confusion[0, 0, 0])
    rep["planning"] = plan
    json.dump(rep, open(sys.argv[2], "w"))
dist.destroy_process_group()
"""


def test_torchrun_two_processes_equal_single_process(tiny_index, tmp_path):
    script = tmp_path / "dist_eval.py"
    script.write_text(_DIST_SCRIPT)
    out = tmp_path / "dist.json"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(script), str(tiny_index), str(out)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    dist_rep = json.loads(out.read_text())
    assert dist_rep.pop("raw_tp0") == 3  # 1 + 2: both ranks reduced
    dist_plan = dist_rep.pop("planning")
    index = SceneIndex.load(tiny_index)
    cfg = EvalConfig(history=2, future=4, batch_size=2)
    from occtens.eval.baselines import EgoWarpCV

    single = evaluate_forecast(EgoWarpCV(index.grid), make_windows(index, "val", cfg), index.grid, cfg, progress=False)
    assert dist_rep == json.loads(json.dumps(single))  # exactly, every count and every float
    assert dist_rep["num_windows"] == 13
    from occtens.eval.baselines import ConstantVelocityPlanner
    from occtens.eval.loop import PoseWindows, collate_pose_windows
    from occtens.eval.planning import evaluate_planning

    plan = json.loads(json.dumps(evaluate_planning(ConstantVelocityPlanner(index.grid), PoseWindows(index, "val", cfg),
                                                   cfg, collate_fn=collate_pose_windows, progress=False)))
    for key in ("l2_at", "l2_mean_upto"):  # float64 sums in another order: equal to rounding
        np.testing.assert_allclose(dist_plan.pop(key), plan.pop(key), rtol=1e-12)
        for h in ("1s", "2s", "avg"):
            assert dist_plan.pop(f"{key}_{h}") == pytest.approx(plan.pop(f"{key}_{h}"), rel=1e-12)
    np.testing.assert_allclose(dist_plan["per_scene"].pop("l2_sum"), plan["per_scene"].pop("l2_sum"), rtol=1e-12)
    for key in [k for k in plan["ci"] if k.startswith("l2_at")]:  # the bootstrap of those sums: equal to rounding
        np.testing.assert_allclose(dist_plan["ci"].pop(key), plan["ci"].pop(key), rtol=1e-12)
    assert dist_plan == plan  # every count and rate exactly
    assert plan["collision_steps"] == [13] * 4 and plan["windows_without_agents"] == 0


def test_json_safe_replaces_nan():
    from occtens.eval.cli import json_safe

    assert json_safe({"a": [1.0, float("nan")], "b": {"c": float("inf")}, "d": "x"}) == {"a": [1.0, None], "b": {"c": None}, "d": "x"}


def test_cli_table_combines_reports(tiny_index, tmp_path, capsys):
    outs = []
    for name in ("copy-last", "ego-warp-gt"):
        out = tmp_path / f"{name}.json"
        assert cli_main(["eval", "forecast", "--data", str(tiny_index), "--predictor", name, "--history", "2",
                         "--future", "2", "--no-progress", "--out", str(out)]) == 0
        outs.append(str(out))
    md = tmp_path / "cmp.md"
    assert cli_main(["eval", "table", *outs, "--out", str(md)]) == 0
    text = md.read_text()
    assert "| copy-last |" in text and "| ego-warp-gt |" in text
    other = tmp_path / "other.json"
    assert cli_main(["eval", "forecast", "--data", str(tiny_index), "--predictor", "copy-last", "--history", "2",
                     "--future", "3", "--no-progress", "--out", str(other)]) == 0
    assert cli_main(["eval", "table", outs[0], str(other), "--out", str(md)]) == 1
    assert "differ" in capsys.readouterr().err


def test_cli_under_torchrun_equals_one_process(tiny_index, tmp_path):
    """``eval longterm`` launched by torchrun (2 gloo ranks, --device cpu) writes the 1-process report."""
    args = ["eval", "longterm", "--data", str(tiny_index), "--predictor", "ego-warp-cv", "--history", "2",
            "--future", "5", "--chunk", "2", "--no-progress", "--device", "cpu"]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    two = tmp_path / "two.json"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m",
           "occtens.cli", *args, "--out", str(two)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    one = tmp_path / "one.json"
    assert cli_main([*args, "--out", str(one)]) == 0
    rep_two, rep_one = json.loads(two.read_text()), json.loads(one.read_text())
    assert rep_two == rep_one and rep_one["num_windows"] == 11 and rep_one["poses"] == "predicted"
