"""Per-scene counts in the reports, their bootstrap CIs, the tables' CI cells and ``occtens eval compare``."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest

from occtens.cli import main as cli_main
from occtens.data.index import SceneIndex
from occtens.eval import bootstrap as B
from occtens.eval.baselines import EgoWarpCV
from occtens.eval.forecast import evaluate_forecast
from occtens.eval.loop import EvalConfig, make_windows

SCENES = ("a-straight", "b-turn", "c-straight", "d-turn")


def _scenes(b):
    return {n: (b["straight_poses"](9, step_voxels=1 + i) if "straight" in n else b["turning_poses"](10))
            for i, n in enumerate(SCENES)}


@pytest.fixture()
def four_scenes(tmp_path, tiny_builders):
    return tiny_builders["build_index"](tmp_path / "four", _scenes(tiny_builders), agents=True)


CFG = EvalConfig(history=2, future=4, batch_size=3)  # batches of 3 mix scenes


def test_per_scene_counts_re_sum_to_the_report_and_equal_each_scene_alone(four_scenes, tmp_path, tiny_builders):
    index = SceneIndex.load(four_scenes)
    rep = evaluate_forecast(EgoWarpCV(index.grid), make_windows(index, "val", CFG), index.grid, CFG,
                            progress=False, resamples=50, ci_seed=1)
    ps = rep["per_scene"]
    assert ps["scenes"] == sorted(SCENES) and sum(ps["windows"]) == rep["num_windows"]
    full = np.ones((1, len(SCENES)))
    got = B.figure_samples(ps, full)
    np.testing.assert_allclose(got["miou"][0], rep["miou"], rtol=1e-12)
    np.testing.assert_allclose(got["iou"][0], rep["iou"], rtol=1e-12)
    for i, name in enumerate(ps["scenes"]):  # each scene evaluated on its own, in an index of its own
        one = tiny_builders["build_index"](tmp_path / name, _scenes(tiny_builders), agents=True, val=[name])
        idx1 = SceneIndex.load(one)
        r1 = evaluate_forecast(EgoWarpCV(idx1.grid), make_windows(idx1, "val", CFG), idx1.grid, CFG, progress=False,
                               resamples=0)
        assert "ci" not in r1 and r1["per_scene"]["scenes"] == [name]
        for key in ("intersection", "union", "gt", "occ_intersection", "occ_union", "occ_gt"):
            assert r1["per_scene"][key][0] == ps[key][i], (name, key)
    ci = rep["ci"]
    assert ci["resamples"] == 50 and ci["seed"] == 1 and ci["scenes"] == 4 and ci["unit"] == "scene"
    for key in ("miou_1s", "miou_2s", "miou_avg", "iou_1s", "iou_2s", "iou_avg"):
        lo, hi = ci[key]
        assert lo <= hi
    again = evaluate_forecast(EgoWarpCV(index.grid), make_windows(index, "val", CFG), index.grid, CFG,
                              progress=False, resamples=50, ci_seed=1)
    assert again["ci"] == ci  # seeded


def _forecast(index, predictor, out, *extra):
    assert cli_main(["eval", "forecast", "--data", str(index), "--predictor", predictor, "--history", "2",
                     "--future", "4", "--no-progress", "--resamples", "200", *extra, "--out", str(out)]) == 0
    return json.loads(out.read_text())


def test_cli_forecast_table_prints_ci_cells(four_scenes, tmp_path):
    rep = _forecast(four_scenes, "ego-warp-cv", tmp_path / "cv.json", "--ci-seed", "3")
    assert rep["ci"]["resamples"] == 200 and rep["ci"]["seed"] == 3
    md = (tmp_path / "cv.md").read_text()
    lo, hi = rep["ci"]["miou_1s"]
    assert f"{rep['miou_1s']:.2f} [{lo:.2f}, {hi:.2f}]" in md
    assert "200 resamples of 4 scenes, seed 3" in md
    no = _forecast(four_scenes, "ego-warp-cv", tmp_path / "no.json", "--resamples", "0")
    assert "ci" not in no and "per_scene" in no
    assert not re.search(r"\d \[\d", (tmp_path / "no.md").read_text())


def test_cli_compare_paired_difference(four_scenes, tmp_path, capsys):
    gt = tmp_path / "gt.json"
    last = tmp_path / "last.json"
    _forecast(four_scenes, "ego-warp-gt", gt)
    _forecast(four_scenes, "copy-last", last)
    capsys.readouterr()
    assert cli_main(["eval", "compare", str(gt), str(gt), "--out", str(tmp_path / "self.json")]) == 0
    self_cmp = json.loads((tmp_path / "self.json").read_text())
    for f in self_cmp["figures"].values():
        assert f["diff"] == 0 and f["ci"] == [0, 0] and f["verdict"] == "not resolved"
    capsys.readouterr()
    assert cli_main(["eval", "compare", str(gt), str(last), "--out", str(tmp_path / "cmp.json")]) == 0
    printed = capsys.readouterr().out
    cmp = json.loads((tmp_path / "cmp.json").read_text())
    rg, rl = json.loads(gt.read_text()), json.loads(last.read_text())
    f = cmp["figures"]["miou_1s"]
    assert f["a"] == pytest.approx(rg["miou_1s"]) and f["b"] == pytest.approx(rl["miou_1s"])
    assert f["diff"] == pytest.approx(rg["miou_1s"] - rl["miou_1s"])
    # the same resamples as the reports' own (same seed and scene set): the paired difference per
    # resample is the difference of the two reports' resampled figures
    w = B.resample_weights(B.resample_indices(4, 1000, 0), 4)
    d = B.figure_samples(rg["per_scene"], w)["miou"][:, 1] - B.figure_samples(rl["per_scene"], w)["miou"][:, 1]
    assert f["ci"] == pytest.approx(list(np.percentile(d, [2.5, 97.5])), rel=1e-12)
    assert f["verdict"] == ("A above B" if f["ci"][0] > 0 else "A below B" if f["ci"][1] < 0 else "not resolved")
    assert "| miou_1s |" in printed and f["verdict"] in printed


def test_cli_compare_refuses_other_scene_sets_and_protocols(four_scenes, tmp_path, tiny_builders, capsys):
    three = tiny_builders["build_index"](tmp_path / "three", _scenes(tiny_builders), agents=True, val=list(SCENES[:3]))
    a = tmp_path / "a.json"
    _forecast(four_scenes, "ego-warp-cv", a)
    b = tmp_path / "b.json"
    _forecast(three, "ego-warp-cv", b)
    capsys.readouterr()
    assert cli_main(["eval", "compare", str(a), str(b)]) == 1
    assert "different scene sets" in capsys.readouterr().err
    dome = tmp_path / "dome.json"
    _forecast(four_scenes, "ego-warp-cv", dome, "--protocol", "dome")
    capsys.readouterr()
    assert cli_main(["eval", "compare", str(a), str(dome)]) == 1
    assert "differ in protocol" in capsys.readouterr().err


def test_cli_planning_reports_ci_and_compares(four_scenes, tmp_path, capsys):
    outs = []
    for name in ("cv-planner", "ego-warp-cv"):
        out = tmp_path / f"{name}.json"
        assert cli_main(["eval", "planning", "--data", str(four_scenes), "--predictor", name, "--history", "2",
                         "--future", "4", "--no-progress", "--out", str(out)]) == 0
        outs.append(out)
    rep = json.loads(outs[0].read_text())
    assert rep["ci"]["resamples"] == 1000 and sum(rep["per_scene"]["windows"]) == rep["num_windows"]
    full = B.figure_samples(rep["per_scene"], np.ones((1, 4)))
    np.testing.assert_allclose(full["l2_at"][0], rep["l2_at"], rtol=1e-12)
    lo, hi = rep["ci"]["l2_at_1s"]
    assert lo <= rep["l2_at_1s"] <= hi or lo == hi
    assert f"{rep['l2_at_1s']:.2f} [{lo:.2f}, {hi:.2f}]" in (tmp_path / "cv-planner.md").read_text()
    capsys.readouterr()
    # both predict the same constant-velocity trajectory: A - B = 0 on every resample
    assert cli_main(["eval", "compare", str(outs[0]), str(outs[1])]) == 0
    assert "| l2_at_1s | " in capsys.readouterr().out


def test_cli_compare_on_a_class_subset(four_scenes, tmp_path, capsys):
    """``--classes``: the mIoU is the mean over those classes, equal (whole set) to the mean of the
    reports' own per-class IoUs over them, computed independently; the IoU does not change; an
    unknown class is refused naming the report's classes."""
    gt, last = tmp_path / "gt.json", tmp_path / "last.json"
    _forecast(four_scenes, "ego-warp-gt", gt)
    _forecast(four_scenes, "copy-last", last)
    dyn = ["car", "tree"]
    assert cli_main(["eval", "compare", str(gt), str(last), "--classes", ",".join(dyn),
                     "--out", str(tmp_path / "dyn.json")]) == 0
    assert "mIoU over car, tree only" in capsys.readouterr().out
    cmp = json.loads((tmp_path / "dyn.json").read_text())
    rg, rl = json.loads(gt.read_text()), json.loads(last.read_text())
    step = rg["headline_steps"]["1s"]
    for rep, side in ((rg, "a"), (rl, "b")):
        want = np.mean([rep["per_class_iou"][c][step] for c in dyn])
        assert cmp["figures"]["miou_1s"][side] == pytest.approx(want, abs=1e-9)
    assert cmp["classes"] == dyn
    assert cli_main(["eval", "compare", str(gt), str(last)]) == 0
    capsys.readouterr()
    whole = B.compare_reports(rg, rl)
    assert cmp["figures"]["iou_1s"] == whole["figures"]["iou_1s"]  # occupied vs free: no class axis
    assert cmp["figures"]["miou_1s"]["a"] != pytest.approx(whole["figures"]["miou_1s"]["a"])
    assert cli_main(["eval", "compare", str(gt), str(last), "--classes", "car,lorry"]) == 1
    assert "unknown class(es) ['lorry']" in capsys.readouterr().err


def test_difference_cell_prints_a_resolved_interval_that_excludes_zero():
    """A bold cell's interval must not read ``[-0.8, 0.0]`` when the CI is [-0.82, -0.02]: the cell
    gets the digits that show the bound on its side of zero; an unresolved cell keeps one decimal."""
    from occtens.eval.tables import difference_cell
    below = {"diff": -0.46, "ci": [-0.82, -0.02], "verdict": "A below B"}
    assert difference_cell(below) == "**-0.46** [-0.82, -0.02]"
    tiny = {"diff": 0.004, "ci": [0.001, 0.009], "verdict": "A above B"}  # three digits at most
    assert difference_cell(tiny) == "**+0.004** [+0.001, +0.009]"
    wide = {"diff": -13.46, "ci": [-14.8, -10.0], "verdict": "A below B"}
    assert difference_cell(wide) == "**-13.5** [-14.8, -10.0]"
    open_ = {"diff": -0.08, "ci": [-0.15, 0.02], "verdict": "not resolved"}
    assert difference_cell(open_) == "-0.1 [-0.1, 0.0]"
    assert difference_cell(None) == "-"


def test_cli_windows_subset_is_the_apis_and_pairs_only_with_the_same_windows(four_scenes, tmp_path, capsys):
    """``--windows N``: the windows the API's ``EvalOptions(windows=N)`` picks (``scripts/ablation.py``'s unseen
    subset), so its report equals the API's and pairs with it; a subset of other windows with the same count
    per scene is refused by compare, which per-scene counts alone would let through."""
    from occtens.eval.api import EvalOptions, evaluate, spread_positions, window_config
    from occtens.eval.predictors import load_predictor

    index = SceneIndex.load(four_scenes)
    full = make_windows(index, "val", CFG)
    keys = [(full.scenes[si].name, int(s)) for si, s in full.windows]
    cli = _forecast(four_scenes, "copy-last", tmp_path / "six.json", "--windows", "6")
    assert cli["windows"] == [list(keys[p]) for p in spread_positions(len(keys), 6)] and cli["num_windows"] == 6
    assert _forecast(four_scenes, "copy-last", tmp_path / "all.json")["windows"] == "all"
    predictor = load_predictor("copy-last", index.grid)
    cfg = dataclasses.replace(window_config(predictor, index), history=2, future=4)
    api = evaluate(predictor, index, EvalOptions(tasks=("forecast",), windows=6, config=cfg))["forecast"]
    assert api["windows"] == cli["windows"]
    for k in ("miou_1s", "miou_2s", "iou_avg", "miou"):
        assert api[k] == pytest.approx(cli[k], rel=1e-12), k
    # the same count per scene, other windows: scene by scene, each window moved one start later where it can be
    moved = {**cli, "windows": [[s, w + 1] for s, w in cli["windows"]]}
    (tmp_path / "moved.json").write_text(json.dumps(moved))
    capsys.readouterr()
    assert cli_main(["eval", "compare", str(tmp_path / "six.json"), str(tmp_path / "moved.json")]) == 1
    assert "different windows" in capsys.readouterr().err
    assert cli_main(["eval", "compare", str(tmp_path / "six.json"), str(tmp_path / "six.json"),
                     "--out", str(tmp_path / "cmp.json")]) == 0
    # frames, not windows: the tokenizer's recon takes --max-frames and refuses --windows rather than ignore it
    with pytest.raises(SystemExit):
        cli_main(["eval", "recon", "--data", str(four_scenes), "--checkpoint", str(tmp_path), "--windows", "3",
                  "--out", str(tmp_path / "recon.json")])
