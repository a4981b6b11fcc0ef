"""The README's results block is what `occtens eval table --headline docs/results/headline` generates
from the JSON reports (a figure edited by hand fails here), and the generator on tiny hand-made
reports gives the hand-computed cells."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from occtens.cli import main
from occtens.eval import tables as T

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"
HEADLINE = REPO / "docs" / "results" / "headline"
HEADS = {"1s": 1, "2s": 3, "3s": 5}


def test_readme_has_one_results_block():
    text = README.read_text()
    assert text.count("<!-- results:headline -->") == 1 and text.count("<!-- /results:headline -->") == 1
    assert text.index("<!-- results:headline -->") < text.index("<!-- /results:headline -->")


def test_readme_block_is_what_the_reports_give(capsys):
    if not HEADLINE.is_dir():
        pytest.skip(f"{HEADLINE.relative_to(REPO)} is absent: no reports to check the README against")
    code = main(["eval", "table", "--headline", str(HEADLINE), "--update", str(README), "--check"])
    assert code == 0, capsys.readouterr().err
    # the same table with its IoU columns, which the README links
    full = HEADLINE / "TABLE.md"
    assert full.read_text() == T.headline_markdown(T.headline_reports(HEADLINE), iou=True), (
        f"{full} is stale: occtens eval table --headline {HEADLINE} --with-iou --out {full}")


def _forecast(predictor, poses, miou, iou, ci=True, scenes=4, windows=124):
    """A forecast report with headline figures (and a CI of +-1 / +-2 around each when ``ci``)."""
    rep = {"protocol": "occworld", "history": 4, "future": 6, "num_windows": windows, "headline_steps": HEADS,
           "frame_seconds": 0.5, "keyframe_stride": 1, "camera_mask": False, "split": "val",
           "predictor": predictor, "poses": poses, "miou": [0.0] * 6, "iou": [0.0] * 6}
    c = {"resamples": 1000, "seed": 0, "level": 0.95, "scenes": scenes}
    for h, m, i in zip(HEADS, miou, iou):
        rep[f"miou_{h}"], rep[f"iou_{h}"] = m, i
        c[f"miou_{h}"], c[f"iou_{h}"] = [m - 1, m + 1], [i - 2, i + 2]
    if ci:
        rep["ci"] = c
    return rep


def _planning(predictor, l2):
    rep = {"protocol": "occworld", "history": 4, "future": 6, "num_windows": 124, "headline_steps": HEADS,
           "frame_seconds": 0.5, "keyframe_stride": 1, "camera_mask": False, "split": "val",
           "predictor": predictor, "poses": "predicted", "l2_at": [0.0] * 6,
           "ci": {"resamples": 1000, "seed": 0, "level": 0.95, "scenes": 4}}
    for h, v in zip(HEADS, l2):
        rep[f"l2_at_{h}"] = v
        rep["ci"][f"l2_at_{h}"] = [v - 0.1, v + 0.2]
    return rep


def _compare(diffs, cis, a="tensformer:cpu", b="ego-warp-cv"):
    figs = {}
    for h, d, (lo, hi) in zip(HEADS, diffs, cis):
        verdict = "A above B" if lo > 0 else "A below B" if hi < 0 else "not resolved"
        figs[f"miou_{h}"] = {"a": 0.0, "b": 0.0, "diff": d, "ci": [lo, hi], "verdict": verdict}
    return {"kind": "forecast", "protocol": "occworld", "num_windows": 124, "figures": figs,
            "a": {"file": "a.json", "predictor": a, "poses": "predicted"},
            "b": {"file": "b.json", "predictor": b, "poses": "predicted"}}


def _write(folder: Path, rel: str, obj: dict) -> None:
    (folder / rel).parent.mkdir(parents=True, exist_ok=True)
    (folder / rel).write_text(json.dumps(obj))


@pytest.fixture
def tiny(tmp_path):
    """A default set with two forecast rows, both planners and the comparison; no unseen set."""
    d = tmp_path / "headline"
    _write(d, "default/forecast_model.json", _forecast("tensformer:cpu", "predicted", [21.12, 13.3, 10.06],
                                                       [40.0, 31.64, 27.1]))
    _write(d, "default/forecast_ego-warp-cv.json", _forecast("ego-warp-cv", "predicted", [20.6, 11.9, 9.0],
                                                             [39.1, 29.1, 24.6], ci=False))
    _write(d, "default/planning_model.json", _planning("tensformer:cpu", [0.37, 1.4, 3.03]))
    _write(d, "default/planning_cv-planner.json", _planning("cv-planner", [0.59, 2.14, 4.65]))
    _write(d, "default/compare_model_vs_ego-warp-cv.json",
           _compare([0.52, 1.4, -0.04], [(0.1, 0.9), (0.6, 2.1), (-0.7, 0.6)]))
    return d


def test_tiny_reports_give_the_hand_computed_cells(tiny):
    reps = T.headline_reports(tiny)
    assert "default/forecast_model-gt-poses.json" in reps["missing"] and "unseen/forecast_model.json" in reps["missing"]
    short = T.headline_markdown(reps).splitlines()  # the README's block: mIoU columns only
    assert short[0].startswith("Forecasting, mIoU (%), occworld protocol")
    assert next(line for line in short if line.startswith("| predictor")) == (
        "| predictor | poses | default mIoU 1s | default mIoU 2s | default mIoU 3s |")
    assert ("| OccTENS `weights/cpu`, no exact keep | own | 21.1 [20.1–22.1] | 13.3 [12.3–14.3] | "
            "10.1 [9.1–11.1] |") in short
    md = T.headline_markdown(reps, iou=True)
    lines = md.splitlines()
    assert lines[0] == ("Forecasting, mIoU / IoU (%), occworld protocol, 4 history + 6 future frames at 0.5 s "
                        "(default: 124 windows in 4 scenes):")  # no unseen report: not named, no columns
    head = next(line for line in lines if line.startswith("| predictor"))
    assert head == ("| predictor | poses | default mIoU 1s | default mIoU 2s | default mIoU 3s | "
                    "default IoU 1s | default IoU 2s | default IoU 3s |")
    forecast = lines[:lines.index("Planning, L2 (m) at t:")]
    rows = [line for line in forecast if line.startswith(("| **OccTENS", "| OccTENS", "| ego-warp"))]
    # 21.12 -> 21.1 [20.1–22.1] (CI +-1), IoU 31.64 -> 31.6 [29.6–33.6] (CI +-2); the baseline has no CI
    assert rows[0] == ("| OccTENS `weights/cpu`, no exact keep | own | 21.1 [20.1–22.1] | 13.3 [12.3–14.3] | "
                       "10.1 [9.1–11.1] | 40.0 [38.0–42.0] | 31.6 [29.6–33.6] | 27.1 [25.1–29.1] |")
    assert rows[1] == "| ego-warp-cv | CV | 20.6 | 11.9 | 9.0 | 39.1 | 29.1 | 24.6 |"
    assert len(rows) == 2  # the rows without a report are left out, in HEADLINE_FORECAST's order
    # L2 CI: -0.1 / +0.2 around each figure
    assert "| **OccTENS** `weights/cpu` | 0.37 [0.27–0.57] | 1.40 [1.30–1.60] | 3.03 [2.93–3.23] |" in lines
    assert "| cv-planner | 0.59 [0.49–0.79] | 2.14 [2.04–2.34] | 4.65 [4.55–4.85] |" in lines
    assert "`x [lo–hi]`: the figure and its 95 % scene-bootstrap interval (1000 resamples, seed 0)." in lines
    # -0.04 rounds to 0.0 (no sign); only the CIs of 1s and 2s exclude zero (bold)
    assert lines[-3:] == ["| A - B | default 1s | default 2s | default 3s |", "| --- | --- | --- | --- |",
                          "| model - ego-warp-cv | **+0.5** [+0.1, +0.9] | **+1.4** [+0.6, +2.1] | 0.0 [-0.7, +0.6] |"]


def _recon(per_class, iou, camera_mask=False):
    """A real-frame `occtens eval recon` report: ``per_class`` {name: IoU or None when absent}."""
    present = [c for c, v in per_class.items() if v is not None]
    return {"miou_present": sum(per_class[c] for c in present) / len(present), "iou": iou,
            "per_class_iou": {c: 100.0 if v is None else v for c, v in per_class.items()},
            "classes_present": present, "num_frames": 2, "camera_mask": camera_mask,
            "checkpoint": "weights/cpu/tokenizer"}


def test_the_real_frame_line(tiny):
    reps = T.headline_reports(tiny)
    assert reps["real"] is None and T.HEADLINE_REAL in reps["missing"]
    _write(tiny, T.HEADLINE_REAL, _recon({"barrier": 0.0, "driveable_surface": 71.74, "truck": None,
                                          "manmade": 24.05}, 41.08))
    lines = T.headline_markdown(T.headline_reports(tiny)).splitlines()
    # (0 + 71.74 + 24.05) / 3 = 31.93; the absent truck is left out; underscores read as spaces
    assert lines[-2:] == ["", "Tokenizer (`weights/cpu/tokenizer`, trained on synthetic frames only) on 2 real "
                              "Occ3D-nuScenes frames: mIoU 31.9 over the 3 classes present, IoU 41.1; per class: "
                              "barrier 0.0, driveable surface 71.7, manmade 24.1."]
    _write(tiny, T.HEADLINE_REAL, _recon({"barrier": 3.0}, 40.0, camera_mask=True))
    with pytest.raises(ValueError, match=r"real/recon.json: a --camera-mask report"):
        T.headline_reports(tiny)
    _write(tiny, T.HEADLINE_REAL, _forecast("tensformer:cpu", "predicted", [1, 2, 3], [4, 5, 6]))
    with pytest.raises(ValueError, match=r"real/recon.json: not an `occtens eval recon` report \(no 'miou_present'"):
        T.headline_reports(tiny)


def test_update_then_check_then_a_hand_edit_fails(tiny, tmp_path, capsys):
    doc = tmp_path / "R.md"
    doc.write_text("# Title\n\nbefore\n<!-- results:headline -->\nstale\n<!-- /results:headline -->\nafter\n")
    argv = ["eval", "table", "--headline", str(tiny), "--update", str(doc)]
    assert main(argv + ["--check"]) == 1
    err = capsys.readouterr().err
    assert f"{doc}:5: the results block differs" in err and "stale" in err  # line 5: the first of the block
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "forecast_model-gt-poses.json: not found, left out of the table" in out
    text = doc.read_text()
    assert text.startswith("# Title\n\nbefore\n<!-- results:headline -->\nForecasting, mIoU (%)")
    assert text.endswith("<!-- /results:headline -->\nafter\n") and "stale" not in text
    assert main(argv + ["--check"]) == 0
    capsys.readouterr()
    edited = text.replace("13.3 [12.3–14.3]", "13.4 [12.3–14.3]")
    assert edited != text
    doc.write_text(edited)
    assert main(argv + ["--check"]) == 1
    line = next(k for k, t in enumerate(edited.splitlines(), 1) if "13.4 [12.3–14.3]" in t)
    assert f"{doc}:{line}: the results block differs" in capsys.readouterr().err
    assert doc.read_text() == edited  # --check writes nothing


def test_refusals_name_the_file(tiny, tmp_path, capsys):
    doc = tmp_path / "R.md"
    doc.write_text("no markers\n")
    assert main(["eval", "table", "--headline", str(tiny), "--update", str(doc)]) == 1
    assert "expected one <!-- results:headline -->" in capsys.readouterr().err
    # a ground-truth-poses report filed as the model's own-pose row
    _write(tiny, "default/forecast_model.json", _forecast("tensformer:cpu", "ground-truth", [1, 2, 3], [4, 5, 6]))
    with pytest.raises(ValueError, match=r"forecast_model.json: a report with 'ground-truth' poses"):
        T.headline_reports(tiny)
    _write(tiny, "default/forecast_model.json", _forecast("copy-last", "predicted", [1, 2, 3], [4, 5, 6]))
    with pytest.raises(ValueError, match="predictor 'copy-last', its row expects the shipped world model without"):
        T.headline_reports(tiny)
    # the plain model filed as the exact-keep row, and the exact-keep model as the plain row
    _write(tiny, "default/forecast_model.json", _forecast("tensformer:cpu", "predicted", [1, 2, 3], [4, 5, 6]))
    _write(tiny, "default/forecast_model-keep-exact.json", _forecast("tensformer:cpu", "predicted", [1, 2, 3], [4, 5, 6]))
    with pytest.raises(ValueError, match="model-keep-exact.json: predictor 'tensformer:cpu', its row expects the "
                                         "shipped world model with the exact-keep output"):
        T.headline_reports(tiny)
    _write(tiny, "default/forecast_model-keep-exact.json",
           _forecast("tensformer:cpu+keep-exact", "predicted", [1, 2, 3], [4, 5, 6]))
    _write(tiny, "default/forecast_model.json", _forecast("tensformer:cpu+keep-exact", "predicted", [1, 2, 3], [4, 5, 6]))
    with pytest.raises(ValueError, match="forecast_model.json: predictor 'tensformer:cpu\\+keep-exact', its row "
                                         "expects the shipped world model without"):
        T.headline_reports(tiny)
    (tiny / "default/forecast_model-keep-exact.json").unlink()
    _write(tiny, "default/forecast_model.json", _forecast("tensformer:cpu", "predicted", [1, 2, 3], [4, 5, 6],
                                                          windows=12))
    with pytest.raises(ValueError, match="differ in num_windows"):
        T.headline_reports(tiny)
    with pytest.raises(ValueError, match="no forecast report"):
        T.headline_reports(tmp_path / "empty")
    assert main(["eval", "table", "--headline", str(tiny)]) == 1  # neither --update nor --out
    assert "expected --update" in capsys.readouterr().err
    assert main(["eval", "table", "a.json", "--with-iou", "--out", str(tmp_path / "t.md")]) == 1
    assert "--with-iou apply to --headline DIR only" in capsys.readouterr().err


def test_the_tables_know_every_baseline():
    from occtens.eval.baselines import BASELINE_NAMES

    assert set(BASELINE_NAMES) <= T.BASELINE_PREDICTORS


def test_rows_render_as_markdown_with_the_one_formatter():
    rows = [{"method": "a", "mIoU": 21.126, "n": 3, "ok": True, "nan": float("nan"), "l": [0.5, None]},
            {"method": "b|c", "mIoU": None}]
    md = T.rows_markdown(rows)
    assert md.splitlines() == ["| method | mIoU | n | ok | nan | l |", "| --- | --- | --- | --- | --- | --- |",
                               "| a | 21.13 | 3 | yes | - | 0.50, - |", "| b\\|c | - | - | - | - | - |"]
    assert T.fmt(1.23456, ".3g") == "1.23" and T.fmt(float("nan")) == "-" and T.value_text(2.5, 1) == ("2.5", True)
    assert re.fullmatch(r"\d+\.\d{2}", T.fmt(3))


def test_the_paper_options_rows_take_the_paper_model_only(tiny):
    """The paper-options-only model has rows and comparisons of its own: its report is refused in the
    shipped model's rows and the shipped model's in its rows; its rows, footnote and the paired
    difference model - paper appear once their reports are there."""
    _write(tiny, "default/forecast_paper.json", _forecast("tensformer:cpu", "predicted", [1, 2, 3], [4, 5, 6]))
    with pytest.raises(ValueError, match="forecast_paper.json: predictor 'tensformer:cpu', its row expects "
                                         "'tensformer:paper'"):
        T.headline_reports(tiny)
    _write(tiny, "default/forecast_paper.json", _forecast("tensformer:paper", "predicted", [18.04, 9.0, 7.0],
                                                          [38.0, 28.0, 24.0]))
    _write(tiny, "default/compare_model_vs_paper.json",
           _compare([3.06, -0.5, 0.2], [(1.0, 5.0), (-1.0, -0.1), (-0.3, 0.9)], b="tensformer:paper"))
    md = T.headline_markdown(T.headline_reports(tiny), iou=True)
    lines = md.splitlines()
    assert ("| OccTENS, paper's options only† | own | 18.0 [17.0–19.0] | 9.0 [8.0–10.0] | 7.0 [6.0–8.0] | "
            "38.0 [36.0–40.0] | 28.0 [26.0–30.0] | 24.0 [22.0–26.0] |") in lines
    assert any(line.startswith("`†` the paper's TENSFormer alone") for line in lines)
    assert lines[-1] == "| model - paper | **+3.1** [+1.0, +5.0] | **-0.5** [-1.0, -0.1] | +0.2 [-0.3, +0.9] |"
    # the paper model filed as the shipped model's row
    _write(tiny, "default/forecast_model.json", _forecast("tensformer:paper", "predicted", [1, 2, 3], [4, 5, 6]))
    with pytest.raises(ValueError, match="forecast_model.json: predictor 'tensformer:paper', its row expects the "
                                         "shipped world model without"):
        T.headline_reports(tiny)
