"""Forecasting from predicted occupancy (``eval --input-data``, the "-F" rows) and indexing a predicted folder.

The history is read from the predicted index, the targets from ``--data``: a predicted source
that equals the ground truth must give exactly the ground-truth figures, one with the voxels
shuffled must give lower ones, and a history frame without a prediction is refused by name.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from occtens.cli import main as cli_main
from occtens.data.index import SceneIndex
from occtens.data.windows import InputUnmatchedError
from occtens.eval.loop import EvalConfig, make_windows

H, F = 2, 4
# report keys that name the inputs rather than measure anything
_INPUT_KEYS = ("input", "input_data", "input_frames_matched", "data")


def _write_predicted(gt_index: Path, out: Path, layout: str, transform=None, skip: set[str] = frozenset()) -> Path:
    """A predicted folder for every frame of ``gt_index``: flat ``<token>.npz`` (semantics only) or
    ``<scene>/<token>/labels.npz`` with the GT masks; ``transform(token, semantics)`` edits a frame."""
    idx = SceneIndex.load(gt_index)
    for s in idx.scenes:
        for f in s.frames:
            if f.token in skip:
                continue
            with np.load(idx.label_file(f)) as z:
                sem = z["semantics"].copy()
                masks = {"mask_lidar": z["mask_lidar"].copy(), "mask_camera": z["mask_camera"].copy()}
            if transform is not None:
                sem = transform(f.token, sem)
            if layout == "flat":
                path = out / f"{f.token}.npz"
                path.parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(path, semantics=sem)
            else:
                path = out / s.name / f.token / "labels.npz"
                path.parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(path, semantics=sem, **masks)
    return out


def _index_predicted(pred: Path, gt_index: Path, out: Path, capsys=None) -> Path:
    assert cli_main(["index", "--source", "predicted", "--root", str(pred), "--reference", str(gt_index),
                     "--out", str(out)]) == 0
    return out


def _eval(cmd: str, gt_index: Path, out: Path, predictor: str = "copy-last", input_data: Path | None = None,
          extra: tuple[str, ...] = ()) -> dict:
    args = ["eval", cmd, "--data", str(gt_index), "--predictor", predictor, "--history", str(H), "--future", str(F),
            "--no-progress", "--out", str(out), *extra]
    if input_data is not None:
        args += ["--input-data", str(input_data)]
    assert cli_main(args) == 0
    return json.loads(out.read_text())


def _measures(rep: dict) -> dict:
    return {k: v for k, v in rep.items() if k not in _INPUT_KEYS}


def _history_frames(index: SceneIndex) -> int:
    """Distinct history frames of the occworld windows, counted by hand: frames 0 .. n - F - 1 of a scene."""
    return sum(max(0, len(s) - F) for s in index.split_scenes("val") if len(s) >= H + F)


@pytest.mark.parametrize("cmd,predictor,extra", [
    ("forecast", "copy-last", ("--resamples", "20")),
    ("forecast", "ego-warp-cv", ("--camera-mask", "--resamples", "0")),
    ("planning", "cv-planner", ("--resamples", "0")),
    ("longterm", "copy-last", ("--chunk", "2")),
    ("control", "ego-warp-cv", ()),
])
def test_predicted_equal_to_gt_gives_the_gt_figures(tiny_index, tmp_path, cmd, predictor, extra):
    pred = _write_predicted(tiny_index, tmp_path / "pred", "flat")
    pred_index = _index_predicted(pred, tiny_index, tmp_path / "pred_index.json")
    gt = _eval(cmd, tiny_index, tmp_path / "gt.json", predictor, None, extra)
    fp = _eval(cmd, tiny_index, tmp_path / "f.json", predictor, pred_index, extra)
    assert _measures(fp) == _measures(gt)  # every figure, per class and per scene, bit for bit
    assert gt["input"] == "ground truth" and gt["input_data"] is None and "input_frames_matched" not in gt
    assert fp["input"] == f"predicted occupancy ({pred_index})" and fp["input_data"] == str(pred_index)
    assert fp["input_frames_matched"] == _history_frames(SceneIndex.load(tiny_index)) == (12 - F) + (11 - F)
    md_f, md_gt = (tmp_path / "f.md").read_text(), (tmp_path / "gt.md").read_text()
    assert f"input: predicted occupancy ({pred_index}), 15 history frames matched" in md_f
    assert "input: ground truth" in md_gt and "predicted occupancy" not in md_gt


def test_shuffled_prediction_gives_lower_figures_and_table_pairs_the_rows(tiny_index, tmp_path):
    rng = np.random.default_rng(0)

    def shuffle(token, sem):
        return rng.permutation(sem.ravel()).reshape(sem.shape)

    pred = _write_predicted(tiny_index, tmp_path / "pred", "nested", transform=shuffle)
    pred_index = _index_predicted(pred, tiny_index, tmp_path / "pred_index.json")
    gt = _eval("forecast", tiny_index, tmp_path / "o.json", "copy-last", None, ("--resamples", "0"))
    fp = _eval("forecast", tiny_index, tmp_path / "f.json", "copy-last", pred_index, ("--resamples", "0"))
    assert all(f < g for f, g in zip(fp["miou"], gt["miou"])) and all(f < g for f, g in zip(fp["iou"], gt["iou"]))
    assert fp["num_windows"] == gt["num_windows"]
    # the -O / -F row pair in one table: the -F row is named so and says its input
    md = tmp_path / "t.md"
    assert cli_main(["eval", "table", str(tmp_path / "o.json"), str(tmp_path / "f.json"), "--out", str(md)]) == 0
    text = md.read_text()
    assert "| copy-last | predicted |" in text and "| copy-last -F | predicted |" in text
    assert "- copy-last (predicted poses): input: ground truth" in text
    assert f"- copy-last -F (predicted poses): input: predicted occupancy ({pred_index})" in text
    # -F minus -O, paired over the same windows
    cmp = tmp_path / "cmp.json"
    assert cli_main(["eval", "compare", str(tmp_path / "f.json"), str(tmp_path / "o.json"), "--resamples", "20",
                     "--out", str(cmp)]) == 0
    d = json.loads(cmp.read_text())["figures"]["miou_avg"]
    assert d["diff"] == pytest.approx(fp["miou_avg"] - gt["miou_avg"]) and d["diff"] < 0


def test_missing_history_frame_is_refused_by_name(tiny_index, tmp_path, capsys):
    idx = SceneIndex.load(tiny_index)
    turn = idx.scene("s-turn")
    missing = turn.frames[3].token  # a history frame of the windows starting at frames 2 and 3
    last = turn.frames[-1].token  # a frame that is only ever a future frame: not needed
    pred = _write_predicted(tiny_index, tmp_path / "pred", "flat", skip={missing, last})
    pred_index = _index_predicted(pred, tiny_index, tmp_path / "pred_index.json")
    assert SceneIndex.load(pred_index).source["frames_found"] == idx.num_frames - 2
    out = tmp_path / "f.json"
    capsys.readouterr()
    rc = cli_main(["eval", "forecast", "--data", str(tiny_index), "--predictor", "copy-last", "--history", str(H),
                   "--future", str(F), "--no-progress", "--input-data", str(pred_index), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and not out.exists()
    assert f"no predicted frame for scene s-turn frame 3 (token {missing})" in err and str(pred_index) in err
    # the matching itself, without the CLI: only the missing history frame matters
    cfg = EvalConfig(history=H, future=F)
    with pytest.raises(InputUnmatchedError, match=missing):
        make_windows(idx, "val", cfg, input_index=SceneIndex.load(pred_index))
    pred2 = _write_predicted(tiny_index, tmp_path / "pred2", "flat", skip={last})
    ds = make_windows(idx, "val", cfg, input_index=SceneIndex.load(_index_predicted(pred2, tiny_index,
                                                                                    tmp_path / "p2.json")))
    assert ds.history_matched == 15


def test_flat_token_npz_folder_is_indexed_with_masks_said_absent(tiny_index, tmp_path, capsys):
    pred = _write_predicted(tiny_index, tmp_path / "flat", "flat", skip={"s-straight-tok005"})
    capsys.readouterr()
    out = _index_predicted(pred, tiny_index, tmp_path / "flat_index.json")
    printed = capsys.readouterr().out
    ref = SceneIndex.load(tiny_index)
    p = SceneIndex.load(out)
    assert p.source["layouts"] == ["token.npz"] and p.source["masks"] is False
    assert p.source["frames_found"] == ref.num_frames - 1 and p.source["frames_reference"] == ref.num_frames
    assert "masks: absent" in printed and f"{ref.num_frames - 1} of {ref.num_frames} frames" in printed
    straight = p.scene("s-straight")
    assert [f.token for f in straight.frames] == [f"s-straight-tok{t:03d}" for t in range(12) if t != 5]
    f0, r0 = straight.frames[0], ref.scene("s-straight").frames[0]
    assert f0.label_path == "s-straight-tok000.npz" and f0.timestamp == r0.timestamp
    assert np.array_equal(f0.ego2global, r0.ego2global) and p.splits == ref.splits and p.grid == ref.grid
    # nested layout with masks: said present
    nested = _index_predicted(_write_predicted(tiny_index, tmp_path / "nested", "nested"), tiny_index,
                              tmp_path / "nested_index.json")
    n = SceneIndex.load(nested)
    assert n.source["layouts"] == ["scene/token/labels.npz"] and n.source["masks"] is True
    assert n.scene("s-turn").frames[2].label_path == "s-turn/s-turn-tok002/labels.npz"
    # a folder that predicts none of the reference's frames: one error naming both
    empty = tmp_path / "empty"
    empty.mkdir()
    capsys.readouterr()
    assert cli_main(["index", "--source", "predicted", "--root", str(empty), "--reference", str(tiny_index),
                     "--out", str(tmp_path / "e.json")]) == 1
    err = capsys.readouterr().err
    assert "no predicted file for any frame" in err and str(tiny_index) in err and "<token>.npz" in err


def test_synthetic_perception_copy_works_as_input_data(tmp_path):
    """``occtens synth --perception-noise``: its OUT/perception/ copy, indexed like the release, is a
    valid --input-data whose -F figures differ from the -O ones (noise in the history only)."""
    syn = tmp_path / "syn"
    assert cli_main(["synth", "--out", str(syn), "--train-scenes", "0", "--val-scenes", "1", "--frames", "6",
                     "--style", "clean", "--perception-noise", "--quiet"]) == 0
    assert cli_main(["index", "--source", "occ3d", "--root", str(syn), "--out", str(tmp_path / "gt.json")]) == 0
    assert cli_main(["index", "--source", "occ3d", "--root", str(syn / "perception"),
                     "--out", str(tmp_path / "perc.json")]) == 0
    o = _eval("forecast", tmp_path / "gt.json", tmp_path / "o.json", "copy-last", None, ("--resamples", "0"))
    f = _eval("forecast", tmp_path / "gt.json", tmp_path / "f.json", "copy-last", tmp_path / "perc.json",
              ("--resamples", "0"))
    assert f["input_frames_matched"] == 6 - F and f["num_windows"] == o["num_windows"] == 1
    assert f["miou"] != o["miou"] and f["miou_avg"] < o["miou_avg"]
    shutil.rmtree(syn)
