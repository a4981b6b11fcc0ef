"""The trained world model as a Predictor and through `occtens forecast` / `occtens eval`: outputs,
report labels, and bad input (history, trajectory files, mismatched tokenizer or token cache)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from occtens.cli import main
from occtens.data.index import SceneIndex
from occtens.tokenizer.cache import TokenCacheError
from occtens.tokenizer.motion import compose_trajectory
from occtens.tokenizer.scene import LabelRangeError, load_tokenizer
from occtens.world import load_predictor
from occtens.world.data import TokenWindows


@pytest.fixture(scope="module")
def predictor(tiny_runs, tiny_world_run):
    index, _ = tiny_runs
    return load_predictor(tiny_world_run, SceneIndex.load(index).grid)


def _batch(index_path, H=2, F=2):
    from occtens.data.windows import OccWindows, collate_windows
    from occtens.eval.batch import hide_future

    ds = OccWindows(SceneIndex.load(index_path), "val", history=H, future=F)
    return hide_future(collate_windows([ds[0], ds[1]]))


def test_predict_returns_occupancy_and_a_trajectory_from_its_pose_tokens(predictor, tiny_runs):
    out = predictor.predict(_batch(tiny_runs[0]))
    assert out["occ"].shape == (2, 2, 32, 32, 4) and out["occ"].dtype == torch.uint8
    assert np.allclose(out["traj"].numpy(), compose_trajectory(out["motion"].numpy().astype(np.float64)), atol=1e-5)
    assert predictor.poses == "predicted"


def test_pose_control_follows_the_command_to_the_bin(predictor, tiny_runs):
    lo, hi = (torch.from_numpy(r) for r in (predictor.motion.range_min, predictor.motion.range_max))
    frac = torch.tensor([[[0.3, 0.5, 0.9], [0.71, 0.2, 0.45]]] * 2, dtype=torch.float64)
    cmd = lo + frac * (hi - lo)  # commands inside the fitted ranges (outside, they clamp to the edge bins)
    out = predictor.predict_controlled(_batch(tiny_runs[0]), cmd)
    err = (out["motion"].double() - cmd).abs()
    assert torch.all(err <= torch.from_numpy(predictor.motion.bin_width) / 2 + 1e-6)


def test_bad_history_is_refused(predictor, tiny_runs):
    b = _batch(tiny_runs[0])
    bad = dict(b, labels=b["labels"].clone())
    bad["labels"][0, 0, 0, 0, 0] = 40
    with pytest.raises(LabelRangeError, match="class id 40"):
        predictor.predict(bad)
    with pytest.raises(LabelRangeError, match="labels must be"):
        predictor.predict(dict(b, labels=b["labels"][..., :3]))
    with pytest.raises(ValueError, match="history of 5 frames"):
        predictor.encode_history(torch.full((1, 5, 32, 32, 4), 17, dtype=torch.uint8), torch.zeros(1, 5, 3),
                                 torch.ones(1, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="NaN"):
        predictor.predict_controlled(b, torch.full((2, 2, 3), float("nan")))


def test_token_cache_of_another_tokenizer_is_refused(tiny_runs, tiny_world_run, tmp_path):
    index, _ = tiny_runs
    other = tmp_path / "tok2"
    assert main(["train", "tokenizer", "--preset", "tiny", "--data", str(index), "--out", str(other),
                 "--no-progress", "--no-tensorboard", "--set", "tokenizer_train.seed=3"]) == 0
    with pytest.raises(TokenCacheError, match="other weights"):
        TokenWindows(tiny_world_run / "tokens" / "train", window=4, tokenizer=load_tokenizer(other))


def test_forecast_cli_writes_occ3d_files_renders_and_follows_a_trajectory(tiny_runs, tiny_world_run, tmp_path, capsys):
    index, _ = tiny_runs
    scene = SceneIndex.load(index).splits["val"][0]
    traj = tmp_path / "turn.json"
    traj.write_text(json.dumps({"motion": [[2.0, 0.0, 0.1], [2.0, 0.0, 0.1], [2.0, 0.0, 0.1]]}))
    out = tmp_path / "fc"
    assert main(["forecast", "--checkpoint", str(tiny_world_run), "--data", str(index), "--scene", scene,
                 "--start", "1", "--steps", "3", "--trajectory", str(traj), "--out", str(out)]) == 0
    for name in ("forecast.npz", "forecast.png", "forecast.gif", "annotations.json"):
        assert (out / name).is_file(), name
    assert main(["index", "--source", "occ3d", "--root", str(out), "--out", str(tmp_path / "fc.json")]) == 0
    fc = SceneIndex.load(tmp_path / "fc.json")
    poses = fc.scene(scene).ego2global_array()
    yaw = [math.atan2(p[1, 0], p[0, 0]) for p in poses]
    from occtens.tokenizer.motion import MotionTokenizer

    half_bin = MotionTokenizer.load(tiny_world_run / "motion_tokenizer.json").bin_width[2] / 2
    assert np.all(np.abs(np.diff(yaw) - 0.1) <= half_bin + 1e-6)  # the written poses turn as commanded (to the bin)


@pytest.mark.parametrize("content,msg", [
    ('{"motion": [[1, 0, 0]]}', "expected \\(3, 3\\)"),
    ('{"motion": [[1, 0, 0], [1, 0, NaN], [1, 0, 0]]}', "NaN"),
    ('[1, 2, 3]', "unreadable trajectory"),
    ('not json', "unreadable trajectory"),
])
def test_bad_trajectory_file_is_a_clear_error_and_writes_nothing(tiny_runs, tiny_world_run, tmp_path, capsys,
                                                                  content, msg):
    index, _ = tiny_runs
    traj = tmp_path / "t.json"
    traj.write_text(content)
    out = tmp_path / "fc"
    rc = main(["forecast", "--checkpoint", str(tiny_world_run), "--data", str(index), "--scene", "scene-0003",
               "--steps", "3", "--trajectory", str(traj), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and str(traj) in err
    import re

    assert re.search(msg, err), err
    assert not out.exists()


def test_eval_reports_say_which_poses(tiny_runs, tiny_world_run, tmp_path):
    index, _ = tiny_runs
    for poses in ("predicted", "ground-truth"):
        out = tmp_path / f"f_{poses}.json"
        assert main(["eval", "forecast", "--data", str(index), "--predictor", str(tiny_world_run), "--history", "2",
                     "--future", "2", "--poses", poses, "--out", str(out), "--no-progress"]) == 0
        rep = json.loads(out.read_text())
        assert rep["poses"] == poses
        assert poses in out.with_suffix(".md").read_text()
