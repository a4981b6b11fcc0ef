"""The `occtens` command as a whole: every area registers its commands; the demo runs end to end."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from occtens.cli import build_parser, main

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "viz"))
from test_report_browser import assert_page_sound, check_page, require_chromium  # noqa: E402


def test_every_command_is_registered():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert {"synth", "index", "check-data", "render", "train", "eval", "tokenize", "demo"} <= set(sub.choices)


def test_user_error_is_one_line(tmp_path, capsys):
    rc = main(["check-data", str(tmp_path / "missing.json")])
    assert rc != 0
    err = capsys.readouterr().err
    assert "missing.json" in err and "Traceback" not in err


def test_demo_refuses_a_folder_that_is_not_a_world_run(tmp_path, capsys):
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "config.json").write_text("{}")
    assert main(["demo", "--weights", str(tmp_path / "w"), "--out", str(tmp_path / "out")]) != 0
    err = capsys.readouterr().err
    assert "not a world-model run export" in err and "model.safetensors" in err and "Traceback" not in err
    assert main(["demo", "--weights", str(tmp_path / "none"), "--out", str(tmp_path / "out")]) != 0
    assert "folder not found" in capsys.readouterr().err


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_quick_demo_end_to_end(quick_demo):
    out = quick_demo
    html = (out / "report.html").read_text()
    for name in ("copy-last", "ego-warp-gt (GT poses)", "ego-warp-cv", "cv-planner", "OccTENS world model",
                 "Pose controllability", "Per-class IoU", "reconstruction"):
        assert name in html
    recon = json.loads((out / "eval" / "recon.json").read_text())
    assert 0.0 <= recon["miou"] <= 100.0
    warp = json.loads((out / "eval" / "forecast_ego-warp-gt.json").read_text())
    copy = json.loads((out / "eval" / "forecast_copy-last.json").read_text())
    world = json.loads((out / "eval" / "forecast_world.json").read_text())
    # the GT ego-motion warp can only be at least as good as copying the last frame on synthetic data
    assert warp["iou_avg"] >= copy["iou_avg"]
    assert world["num_windows"] == warp["num_windows"] == 1  # the same (DOME) windows for every method
    assert world["predictor"].startswith("tensformer:")
    ctl = json.loads((out / "eval" / "control_ego-warp-cv.json").read_text())
    assert set(ctl["commands"]) >= {"gt", "turn-left", "lane-change-left"}
    # the steered forecasts followed the commanded motion file they were given
    turn = np.asarray(json.loads((out / "figures" / "steer_turn-left.json").read_text())["motion"])
    lane = np.asarray(json.loads((out / "figures" / "steer_lane-change-left.json").read_text())["motion"])
    assert turn.shape == lane.shape == (6, 3)
    # both are the GT motion plus their manoeuvre: the turn adds 0.1 rad of yaw a step, the lane
    # change 3.5 m of lateral offset in all (and no yaw)
    np.testing.assert_allclose(turn[:, 2] - lane[:, 2], 0.1, atol=1e-9)
    np.testing.assert_allclose((lane[:, 1] - turn[:, 1]).sum(), 3.5, atol=1e-9)
    for gif in ("val_scene.gif", "steer_turn-left/forecast.gif", "steer_lane-change-left/forecast.gif"):
        with Image.open(out / "figures" / gif) as im:
            assert im.n_frames > 1
    assert '"usage"' not in html  # no raw JSON dump of the codebook usage
    assert "This is 1 window, too few to tell methods a few points apart" in html  # the sample's size, said


@pytest.mark.slow
def test_quick_demo_rerun_reuses_every_stage(quick_demo, capsys):
    before = {p.name: p.stat().st_mtime_ns for p in (quick_demo / "eval").glob("*.json")}
    assert main(["demo", "--quick", "--out", str(quick_demo)]) == 0
    text = capsys.readouterr().out
    stages = [line for line in text.splitlines() if line.startswith("[") and "report" not in line]
    assert len(stages) == 11 and all(": reused (finished" in line for line in stages), stages
    assert "$ occtens" not in text  # nothing ran again
    assert {p.name: p.stat().st_mtime_ns for p in (quick_demo / "eval").glob("*.json")} == before
    assert "(0 stages run, 11 reused)" in text


@pytest.mark.slow
def test_quick_demo_report_in_chromium(quick_demo, tmp_path):
    require_chromium()
    shot = tmp_path / "demo_report.png"
    seen = check_page(quick_demo / "report.html", shot)
    print(f"screenshot: {shot}")
    assert_page_sound(seen)
    assert seen["headings"][:4] == ["Results", "By horizon", "Per-class IoU", "Animations"]
    assert seen["tables"][0].startswith("4D occupancy forecasting")
    srcs = [src for src, _ in seen["images"]]
    assert sum(s.endswith("forecast.gif") for s in srcs) == 3 and sum(s.endswith(".png") for s in srcs) == 5
