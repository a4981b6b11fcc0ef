"""The one-budget ablation table: scripts/ablation.py end to end on the tiny preset (slow), and the folder's
table (occtens.eval.ablation) on hand-written reports: its cells, its bold differences and its refusals."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

from occtens.cli import main
from occtens.eval.ablation import ablation_markdown_folder, ablation_reports
from occtens.eval.bootstrap import compare_reports
from occtens.eval.tables import fmt
from occtens.io import OUTPUT_MARKER, output_marker
from occtens.presets import get_preset

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))
sys.path.insert(0, str(REPO / "tests" / "train"))
import ablation  # noqa: E402
from train_tiny_data import make_tiny_index  # noqa: E402


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _forecast(row: str, m1: float, lo: float, hi: float, windows: int = 10) -> dict:
    return {"protocol": "occworld", "history": 4, "future": 6, "num_windows": windows, "keyframe_stride": 1,
            "frame_seconds": 0.5, "headline_steps": {"1s": 1}, "miou_1s": m1, "iou_avg": 40.0, "row": row,
            "ci": {"miou_1s": [lo, hi]}}


def _budget(rows=("tens", "ntp")) -> dict:
    return {"preset": "shipped", "overrides": [], "data": "/d/train.json", "tokenizer_steps": 100, "world_steps": 50,
            "scale_lists": {"6": [1, 5, 10, 15, 20, 25]}, "rows": {r: {} for r in rows},
            "val": {"default": "/d/val.json"}, "windows": {}}


def _folder(tmp_path: Path) -> Path:
    out = tmp_path / "abl"
    _write(out / "budget.json", _budget())
    _write(out / "default" / "forecast_tens.json", _forecast("tens", 21.04, 19.5, 22.49))
    _write(out / "default" / "forecast_ntp.json", _forecast("ntp", 4.06, 3.0, 5.0))
    _write(out / "default" / "compare_ntp_vs_tens.json", {"num_windows": 10, "figures": {
        "miou_1s": {"diff": -16.98, "ci": [-18.2, -15.04], "verdict": "A below B"}}})
    _write(out / "latency" / "tens.json", {"total_s": 4.691, "variant": "tens", "scales": [1, 5, 10, 15, 20, 25],
                                           "future": 6, "preset": "shipped", "dtype": "fp32", "threads": 2,
                                           "batch": 1, "device": "cpu", "cpu_capability": "AVX2"})
    return out


def test_the_folder_table_by_hand(tmp_path):
    reps = ablation_reports(_folder(tmp_path))
    assert sorted(reps["missing"]) == ["default/compare_planning_ntp_vs_tens.json", "default/planning_ntp.json",
                                       "default/planning_tens.json", "latency/ntp.json"]
    md = ablation_markdown_folder(reps)
    assert "each scale list's tokenizer 100 steps, each world model 50 steps, preset `shipped`" in md
    tens = next(ln for ln in md.splitlines() if ln.startswith("| TENS"))
    assert tens.split(" | ")[1:] == ["21.0 [19.5–22.5]", "40.0", "-", "4.69 |"]
    ntp = [ln for ln in md.splitlines() if ln.startswith("| NTP")]
    assert ntp[0].endswith("| 4.1 [3.0–5.0] | 40.0 | - | - |")  # no latency file: "-"
    assert ntp[1] == "| NTP (next-token) | **-17.0** [-18.2, -15.0] |"  # the difference, bold: its CI excludes 0
    assert "shipped fp32, 2 threads, batch 1, cpu (AVX2), every row in one pass" in md


def test_reproduce_md_block_is_what_the_budget_reports_give(capsys):
    """docs/reproduce.md's ablation table is generated from docs/results/ablation_cpu/budget: a report measured
    again, or a hand edit of the table, fails here until the block is regenerated."""
    budget, doc = REPO / "docs" / "results" / "ablation_cpu" / "budget", REPO / "docs" / "reproduce.md"
    code = main(["eval", "table", "--ablation", str(budget), "--update", str(doc), "--check"])
    assert code == 0, capsys.readouterr().err


def test_the_folder_table_updates_and_checks_a_docs_block(tmp_path, capsys):
    """``--update FILE.md [--check]`` with the folder: the table between FILE.md's ablation markers, the rest of
    the file kept; --check passes on it, fails naming the line of a hand edit or of a report changed since,
    and writes nothing; --update is refused for ROW=FILE reports and an --out that is one of the folder's reports."""
    out = _folder(tmp_path)
    doc = tmp_path / "reproduce.md"
    doc.write_text("# R\n\ntext\n<!-- results:ablation -->\nold table\n<!-- /results:ablation -->\nafter\n")
    argv = ["eval", "table", "--ablation", str(out), "--update", str(doc)]
    assert main([*argv, "--check"]) == 1
    assert f"{doc}:5: the results block differs from what occtens eval table --ablation {out} gives" in \
        capsys.readouterr().err
    assert main(argv) == 0
    text = doc.read_text()
    assert text.startswith("# R\n\ntext\n<!-- results:ablation -->\n#### Ablations (occworld protocol")
    assert text.endswith("<!-- /results:ablation -->\nafter\n") and "old table" not in text
    assert ablation_markdown_folder(ablation_reports(out), level=4) in text  # a heading inside the document's section
    assert main([*argv, "--check"]) == 0
    capsys.readouterr()
    _write(out / "default" / "forecast_ntp.json", _forecast("ntp", 4.36, 3.0, 5.0))  # a row measured again
    assert main([*argv, "--check"]) == 1
    line = next(k for k, t in enumerate(text.splitlines(), 1) if "| 4.1 [3.0–5.0]" in t)
    assert f"{doc}:{line}: the results block differs" in capsys.readouterr().err
    assert doc.read_text() == text  # --check writes nothing
    tens = str(out / "default" / "forecast_tens.json")
    assert main(["eval", "table", "--ablation", f"tens={tens}", "--update", str(doc)]) == 1
    assert "--update and --check apply to --headline DIR and --ablation FOLDER only" in capsys.readouterr().err
    assert main([*argv, "--out", tens]) == 1
    assert json.loads(Path(tens).read_text())["miou_1s"] == 21.04  # the report is left as it was


def test_the_shipped_line_by_hand(tmp_path):
    """The optional shipped line: below the rows with its own budget, the TENS row's latency where it has the
    TENS row's sizes (else "-"), and its paired difference; reports of other windows are refused."""
    out = _folder(tmp_path)
    ship = {**_forecast("shipped", 27.0, 22.5, 39.1), "run": "weights/cpu", "same_sizes_as_tens": True,
            "budget": {"tokenizer_steps": 15000, "world_steps": 1200}}
    _write(out / "default" / "forecast_shipped.json", ship)
    _write(out / "default" / "compare_shipped_vs_tens.json", {"num_windows": 10, "figures": {
        "miou_1s": {"diff": 5.96, "ci": [-0.4, 11.2], "verdict": "no difference shown"}}})
    reps = ablation_reports(out)
    assert "default/forecast_shipped.json" not in reps["missing"] and "default/planning_shipped.json" in reps["missing"]
    md = ablation_markdown_folder(reps).splitlines()
    label = "Shipped model (`weights/cpu`: tokenizer 15000 steps, world model 1200 steps; not this budget)"
    rows = [ln for ln in md if ln.startswith(f"| {label} |")]
    assert rows[0] == f"| {label} | 27.0 [22.5–39.1] | 40.0 | - | 4.69 (= TENS) |"
    assert rows[1] == f"| {label} | +6.0 [-0.4, +11.2] |"  # not bold: the CI holds zero
    assert md.index(rows[0]) > next(i for i, ln in enumerate(md) if ln.startswith("| NTP"))  # below the rows
    _write(out / "default" / "forecast_shipped.json", {**ship, "same_sizes_as_tens": False})
    assert f"| {label} | 27.0 [22.5–39.1] | 40.0 | - | - |" in ablation_markdown_folder(ablation_reports(out))
    _write(out / "default" / "forecast_shipped.json", {**ship, "num_windows": 9})
    with pytest.raises(ValueError, match="shipped and tens differ in num_windows"):
        ablation_reports(out)


def test_the_baseline_lines_by_hand(tmp_path):
    """The optional baseline lines: below the rows, copy-last with forecasts only (its L2 "-", no planning
    difference), constant velocity with both and its planning difference; a line's report of another
    predictor is refused, and a line with one report missing is a gap ("missing")."""
    out = _folder(tmp_path)
    _write(out / "default" / "forecast_copy-last.json", {**_forecast("copy-last", 13.6, 12.5, 24.8),
                                                         "predictor": "copy-last"})
    _write(out / "default" / "forecast_cv.json", {**_forecast("cv", 20.8, 17.4, 33.3), "predictor": "ego-warp-cv"})
    _write(out / "default" / "planning_cv.json", {"row": "cv", "predictor": "cv-planner", "l2_at_avg": 2.72,
                                                  "ci": {"l2_at_avg": [2.1, 3.4]}})
    for line, d, lo, hi in (("copy-last", -7.4, -8.0, -6.9), ("cv", -0.2, -0.9, 0.4)):
        _write(out / "default" / f"compare_{line}_vs_tens.json", {"num_windows": 10, "figures": {
            "miou_1s": {"diff": d, "ci": [lo, hi], "verdict": "A below B" if hi < 0 else "no difference shown"}}})
    _write(out / "default" / "compare_planning_cv_vs_tens.json", {"num_windows": 10, "figures": {
        "l2_at_avg": {"diff": 0.8, "ci": [0.5, 1.1], "verdict": "A above B"}}})
    reps = ablation_reports(out)
    assert not [m for m in reps["missing"] if "copy-last" in m or "_cv" in m]
    md = ablation_markdown_folder(reps).splitlines()
    copy, cv = "copy-last (baseline: the last frame held)", "ego-warp-cv / cv-planner (baseline: constant velocity)"
    assert [ln for ln in md if ln.startswith(f"| {copy} |")] == [f"| {copy} | 13.6 [12.5–24.8] | 40.0 | - | - |",
                                                                 f"| {copy} | **-7.4** [-8.0, -6.9] |"]
    assert [ln for ln in md if ln.startswith(f"| {cv} |")] == [f"| {cv} | 20.8 [17.4–33.3] | 40.0 | 2.72 [2.10–3.40] | - |",
                                                               f"| {cv} | -0.2 [-0.9, +0.4] |",
                                                               f"| {cv} | **+0.80** [+0.50, +1.10] |"]
    assert md.index(f"| {copy} | 13.6 [12.5–24.8] | 40.0 | - | - |") > \
        next(i for i, ln in enumerate(md) if ln.startswith("| NTP"))
    (out / "default" / "planning_cv.json").unlink()
    assert "default/planning_cv.json" in ablation_reports(out)["missing"]
    _write(out / "default" / "forecast_cv.json", {**_forecast("cv", 20.8, 17.4, 33.3), "predictor": "copy-last"})
    with pytest.raises(ValueError, match=r"forecast_cv\.json: the forecast report of 'copy-last'; line 'cv' is "
                                         "'ego-warp-cv'"):
        ablation_reports(out)


@pytest.mark.parametrize("case, match", [
    ("wrong-row", "the report of row 'ntp', its file names row 'tens'"),
    ("latency", "latency of variant 'ntp' with scales"),
    ("windows", "differ in num_windows"),
    ("budget", "no budget.json"),
])
def test_the_folder_table_refuses(tmp_path, case, match):
    out = _folder(tmp_path)
    if case == "wrong-row":
        _write(out / "default" / "forecast_tens.json", _forecast("ntp", 21.0, 19.5, 22.5))
    elif case == "latency":
        _write(out / "latency" / "tens.json", {"total_s": 1.0, "variant": "ntp", "scales": [1, 25]})
    elif case == "windows":
        _write(out / "default" / "forecast_ntp.json", _forecast("ntp", 4.0, 3.0, 5.0, windows=9))
    else:
        (out / "budget.json").unlink()
    with pytest.raises(ValueError, match=match):
        ablation_reports(out)


def test_no_pose_overrides_follow_the_preset():
    """The no-pose row drops the pose token and every ego prior that reads it, as WorldConfig.without_pose does:
    the overrides give the same world config back."""
    for preset in ("shipped", "tiny"):
        sets = ablation.no_pose_overrides(preset, [])
        assert get_preset(preset, list(sets)).world == get_preset(preset).world.without_pose()


@pytest.mark.parametrize("val", ["../x=i.json", "latency=i.json", "default"])
def test_the_driver_refuses_a_val_name_that_is_no_folder(tmp_path, val):
    with pytest.raises(SystemExit, match="--val"):
        ablation.main(["--data", "d.json", "--val", val, "--runs", str(tmp_path / "r"), "--out", str(tmp_path / "o"),
                       "--preset", "tiny", "--tokenizer-steps", "1", "--world-steps", "1"])
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_the_driver_trains_measures_and_tables_every_row(tmp_path, capsys):
    """Three rows of the tiny preset (TENS, no pose, 2 scales) at 2 + 2 steps on two val sets: every run reaches
    the budget, every report and comparison is written (the comparison equals compare_reports on the two
    reports), the table names every row, a second invocation does no new work, another budget is refused."""
    grid = get_preset("tiny").tokenizer.grid_spec()
    index = make_tiny_index(tmp_path / "data", grid, train_scenes=2, val_scenes=2, frames=8)
    runs, out, kept = tmp_path / "runs", tmp_path / "abl", tmp_path / "kept"
    argv = ["--data", str(index), "--val", f"default={index}", "--val", f"unseen={index}", "--runs", str(runs),
            "--out", str(out), "--tokenizers", str(kept), "--preset", "tiny", "--tokenizer-steps", "2", "--world-steps=2",
            "--rows", "tens,no-pose,scales2", "--scale-list", "2=1,4", "--threads", "1",
            "--train-arg=--no-tensorboard", "--latency-arg=--repeats", "--latency-arg=1", "--latency-arg=--warmup",
            "--latency-arg=0"]
    assert ablation.main([*argv, "--max-minutes", "0.1"]) == 0  # no time left: it starts nothing and says so
    assert capsys.readouterr().out.rstrip().endswith("not done yet: run the same command again")
    assert not runs.exists() and (out / "budget.json").is_file()
    assert ablation.main(argv) == 0
    log = capsys.readouterr().out
    assert log.rstrip().endswith(f"all done: {out / 'table.md'}")
    # the shipped line (here the TENS row's own model) and the baselines added later: measured on the same
    # windows, nothing trained, the budget unchanged
    argv += ["--shipped", str(runs / "world_tens"), "--baselines"]
    assert ablation.main(argv) == 0
    assert "--out" not in capsys.readouterr().out
    # the TENS row's tokenizer first, and its rows trained and measured before the next tokenizer begins
    order = [log.index(f"--out {runs / r} ") for r in ("tok_s6", "world_tens", "world_no-pose", "tok_s2")]
    assert order == sorted(order) and log.index("tens on default") < log.index("--out " + str(runs / "tok_s2"))
    # the latency pass (random weights at each row's sizes) before any training, every row in it
    lat_calls = [i for i in range(len(log)) if log.startswith(f"{sys.executable} -m occtens.cli bench latency", i)]
    assert len(lat_calls) == 3 and max(lat_calls) < order[0]
    assert sorted(p.name for p in runs.iterdir()) == ["tok_s2", "tok_s6", "world_no-pose", "world_scales2",
                                                      "world_tens"]
    # each finished tokenizer kept whole, the world models trained on the kept copy (the reports name its checksum)
    assert sorted(p.name for p in kept.iterdir()) == ["tok_s2", "tok_s6"]
    for n in ("tok_s2", "tok_s6"):
        assert sorted(p.name for p in (kept / n).iterdir()) == sorted([*ablation.KEPT_FILES, OUTPUT_MARKER])
        assert output_marker(kept / n) == "ablation"  # written through replace_folder, so marked as an output
        assert (kept / n / "model.safetensors").read_bytes() == (runs / n / "model.safetensors").read_bytes()
    tok_sha = json.loads((runs / "world_tens" / "run.json").read_text())["tokenizer"]["weights_sha256"]
    assert json.loads((out / "unseen" / "forecast_no-pose.json").read_text())["tokenizer_sha256"] == tok_sha
    assert json.loads((out / "default" / "forecast_scales2.json").read_text())["tokenizer_sha256"] != tok_sha
    for name in ("default", "unseen"):
        have = sorted(p.name for p in (out / name).glob("*.json"))
        assert have == ["compare_copy-last_vs_tens.json", "compare_cv_vs_tens.json", "compare_no-pose_vs_tens.json",
                        "compare_planning_cv_vs_tens.json", "compare_planning_scales2_vs_tens.json",
                        "compare_planning_shipped_vs_tens.json", "compare_scales2_vs_tens.json",
                        "compare_shipped_vs_tens.json", "forecast_copy-last.json", "forecast_cv.json",
                        "forecast_no-pose.json", "forecast_scales2.json", "forecast_shipped.json",
                        "forecast_tens.json", "planning_cv.json", "planning_scales2.json", "planning_shipped.json",
                        "planning_tens.json"]
        # the shipped line here is the TENS row's own model: the same forecasts, a paired difference of zero
        shipped, tens = (json.loads((out / name / f"forecast_{r}.json").read_text()) for r in ("shipped", "tens"))
        assert shipped["miou"] == tens["miou"] and shipped["same_sizes_as_tens"] is True and "budget" not in shipped
        zero = json.loads((out / name / "compare_shipped_vs_tens.json").read_text())["figures"]["miou_1s"]
        assert zero["diff"] == 0.0 and zero["verdict"] not in ("A above B", "A below B")
    # the baselines' reports are `occtens eval forecast|planning --predictor NAME` on the rows' window
    world = get_preset("tiny").world
    for task, line, name in (("forecast", "cv", "ego-warp-cv"), ("forecast", "copy-last", "copy-last"),
                             ("planning", "cv", "cv-planner")):
        assert main(["eval", task, "--data", str(index), "--predictor", name, "--history", str(world.history),
                     "--future", str(world.future), "--no-progress", "--out", str(tmp_path / f"{task}_{name}.json")]) == 0
        direct = json.loads((tmp_path / f"{task}_{name}.json").read_text())
        rep = json.loads((out / "default" / f"{task}_{line}.json").read_text())
        key = "miou" if task == "forecast" else "l2_at"
        assert rep["predictor"] == name and rep["history"] == world.history and rep[key] == direct[key]
    a, b = (json.loads((out / "default" / f"forecast_{r}.json").read_text()) for r in ("scales2", "tens"))
    cmp = json.loads((out / "default" / "compare_scales2_vs_tens.json").read_text())
    again = compare_reports(a, b)
    assert cmp["figures"]["miou_1s"]["diff"] == pytest.approx(again["figures"]["miou_1s"]["diff"])
    lat = json.loads((out / "latency" / "scales2.json").read_text())
    assert lat["scales"] == [1, 4] and lat["variant"] == "tens"
    assert json.loads((out / "latency" / "no-pose.json").read_text())["variant"] == "tens+no-pose"
    table = (out / "table.md").read_text()
    for label in ("TENS (temporal next-scale, 6 scales)", "No pose aggregation", "2 scales",
                  "copy-last (baseline: the last frame held)", "ego-warp-cv / cv-planner (baseline: constant velocity)"):
        assert f"| {label} |" in table
    tens_lat = fmt(json.loads((out / "latency" / "tens.json").read_text())["total_s"], 2)
    line = next(ln for ln in table.splitlines() if ln.startswith(f"| Shipped model (`{runs / 'world_tens'}`: its own"))
    assert line.endswith(f"| {tens_lat} (= TENS) |")
    stamp = (runs / "world_tens" / "model.safetensors").stat().st_mtime_ns
    assert ablation.main(argv) == 0  # everything is done: nothing is trained or measured again
    assert "all done" in capsys.readouterr().out
    assert (runs / "world_tens" / "model.safetensors").stat().st_mtime_ns == stamp
    shutil.rmtree(runs)  # the run folder lost: the finished rows' reports in --out are enough
    assert ablation.main(argv) == 0
    assert "all done" in capsys.readouterr().out and not runs.exists()
    with pytest.raises(SystemExit, match="another budget .*world_steps"):
        ablation.main([a if a != "--world-steps=2" else "--world-steps=3" for a in argv])
    assert main(["eval", "table", "--ablation", str(out), "--out", str(tmp_path / "t.md")]) == 0
    assert (tmp_path / "t.md").read_text() == table
    capsys.readouterr()
    assert main(["eval", "table", "--ablation", str(out), "--out", str(out / "budget.json")]) == 1  # one of its inputs
    assert "budget.json" in capsys.readouterr().err
    assert json.loads((out / "budget.json").read_text())["world_steps"] == 2
    # a row left unmeasured and --runs lost: its world model is trained again on the kept tokenizer, which
    # is not trained again; a kept tokenizer of another recipe is refused, naming its file
    (out / "unseen" / "forecast_no-pose.json").unlink()
    assert ablation.main(argv) == 0
    log = capsys.readouterr().out
    assert "all done" in log and f"--out {runs / 'world_no-pose'} " in log and f"--out {runs / 'tok_s6'} " not in log
    assert sorted(p.name for p in runs.iterdir()) == ["world_no-pose"]
    assert json.loads((out / "unseen" / "forecast_no-pose.json").read_text())["tokenizer_sha256"] == tok_sha
    assert (out / "unseen" / "compare_no-pose_vs_tens.json").stat().st_mtime_ns >= \
        (out / "unseen" / "forecast_no-pose.json").stat().st_mtime_ns  # the comparison made again from it
    (out / "unseen" / "forecast_no-pose.json").unlink()
    shutil.rmtree(kept / "tok_s6")
    shutil.copytree(kept / "tok_s2", kept / "tok_s6")
    with pytest.raises(SystemExit, match=r"--tokenizers: .*tok_s6.*config\.json: saved tokenizer config differs"):
        ablation.main(argv)


def test_the_no_keep_exact_reports_stand_on_the_budgets_rows():
    """docs/results/ablation_cpu/no_keep_exact: the TENS and non-decomposed rows trained again on another machine.
    Its claims, checked from its files: with the exact keep they forecast the budget's reports to the last digit on
    the same windows; the stored compares are what the reports give now (a report replaced later fails here)."""
    results = REPO / "docs" / "results" / "ablation_cpu"
    budget, diag = results / "budget", results / "no_keep_exact"
    load = lambda p: json.loads(p.read_text())  # noqa: E731
    figures = ("miou_1s", "miou_2s", "miou_3s", "iou_1s", "iou_2s", "iou_3s")
    for row in ("tens", "nondecomposed"):
        ref = load(budget / "unseen" / f"forecast_{row}.json")
        keep, plain = (load(diag / f"forecast_{row}_{k}.json") for k in ("keep-exact", "no-keep-exact"))
        assert keep["windows"] == plain["windows"] == ref["windows"] and len(ref["windows"]) == 96
        assert [keep[k] for k in figures] == [ref[k] for k in figures], row
        assert keep["predictor"].endswith("+keep-exact") and not plain["predictor"].endswith("+keep-exact")
        assert plain["miou_1s"] < keep["miou_1s"]
    for a, b, name in (("nondecomposed_no-keep-exact", "tens_no-keep-exact", "nondecomposed_vs_tens_no-keep-exact"),
                       ("tens_no-keep-exact", "tens_keep-exact", "tens_no-keep-exact_vs_keep-exact")):
        stored = load(diag / f"compare_{name}.json")
        now = compare_reports(load(diag / f"forecast_{a}.json"), load(diag / f"forecast_{b}.json"))
        for k in ("miou_1s", "miou_2s", "miou_3s"):
            assert now["figures"][k]["diff"] == pytest.approx(stored["figures"][k]["diff"], abs=1e-9), (name, k)
            assert now["figures"][k]["ci"] == pytest.approx(stored["figures"][k]["ci"], abs=1e-9), (name, k)
