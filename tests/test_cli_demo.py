"""The `occtens` command as a whole: every area registers its commands; the demo runs end to end."""

import json

import pytest

from occtens.cli import build_parser, main


def test_every_command_is_registered():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert {"synth", "index", "check-data", "render", "train", "eval", "tokenize", "demo"} <= set(sub.choices)


def test_user_error_is_one_line(tmp_path, capsys):
    rc = main(["check-data", str(tmp_path / "missing.json")])
    assert rc != 0
    err = capsys.readouterr().err
    assert "missing.json" in err and "Traceback" not in err


@pytest.mark.slow
def test_quick_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    html = (out / "report.html").read_text()
    for name in ("copy-last", "ego-warp-gt", "ego-warp-cv", "cv-planner", "reconstruction"):
        assert name in html
    recon = json.loads((out / "eval" / "recon.json").read_text())
    assert 0.0 <= recon["miou"] <= 100.0
    warp = json.loads((out / "eval" / "forecast_ego-warp-gt.json").read_text())
    copy = json.loads((out / "eval" / "forecast_copy-last.json").read_text())
    # the GT ego-motion warp can only be at least as good as copying the last frame on synthetic data
    assert warp["iou_avg"] >= copy["iou_avg"]
    assert (out / "figures" / "val_scene.gif").stat().st_size > 0
