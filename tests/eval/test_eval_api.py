"""occtens.eval.api: the options of ``evaluate`` and the replay of an earlier pass's outputs."""

from __future__ import annotations

import pytest
import torch

from occtens.data.index import SceneIndex
from occtens.eval.api import EvalOptions, Replay, evaluate, window_config
from occtens.eval.forecast import evaluate_forecast
from occtens.eval.loop import EvalConfig, make_windows
from occtens.eval.predictors import load_predictor


def _batch(windows):
    return {"scene": [s for s, _ in windows], "start": torch.tensor([t for _, t in windows])}


def test_replay_gives_back_each_windows_recorded_outputs():
    class Source:
        name, poses = "src+keep-exact", "ground-truth"

    replay = Replay(Source(), {"occ": "occ_model", "traj": "traj"}, name="src", needs_occupancy=True)
    assert (replay.name, replay.poses, replay.needs_occupancy) == ("src", "ground-truth", True)
    occ_B = torch.arange(3 * 2).reshape(3, 2)  # (B, ...) one row a window
    traj_B = torch.arange(3 * 4, dtype=torch.float64).reshape(3, 2, 2)
    replay.record(_batch([("a", 0), ("a", 1), ("b", 0)]), {"occ_model": occ_B, "occ": -occ_B, "traj": traj_B})
    got = replay.predict(_batch([("b", 0), ("a", 0)]))  # another order, another batch size
    assert set(got) == {"occ", "traj"}
    assert torch.equal(got["occ"], occ_B[[2, 0]]) and torch.equal(got["traj"], traj_B[[2, 0]])
    with pytest.raises(RuntimeError, match=r"\('a', 2\) was not recorded"):
        replay.predict(_batch([("a", 2)]))


def test_replay_of_a_predictor_without_trajectories_predicts_nothing():
    replay = Replay(object())  # default: the trajectory only, for the planning pass
    assert replay.name == "object" and replay.needs_occupancy is False
    replay.record(_batch([("a", 0)]), {"occ": torch.zeros(1, 2)})
    assert replay.predict(_batch([("a", 0)])) == {}


def test_evaluate_uses_a_given_config_as_it_is(tiny_index):
    index = SceneIndex.load(tiny_index)
    cv = load_predictor("ego-warp-cv", index.grid)
    cfg = EvalConfig(history=2, future=4, batch_size=2)
    rep = evaluate(cv, index, EvalOptions(tasks=("forecast", "planning"), config=cfg))
    want = evaluate_forecast(cv, make_windows(index, "val", cfg), index.grid, cfg, progress=False)
    assert (rep["forecast"]["history"], rep["forecast"]["future"]) == (2, 4)
    assert rep["forecast"]["miou"] == want["miou"] and rep["forecast"]["num_windows"] == want["num_windows"]
    assert rep["planning"]["windows"] == "all" and rep["forecast"]["split"] == "val"
    # no config: a baseline's 4 + 6 window at the index's own step
    default = window_config(cv, index)
    assert (default.history, default.future, default.protocol, default.batch_size) == (4, 6, "occworld", 1)
    assert evaluate(cv, index)["forecast"]["history"] == 4


def test_the_default_config_carries_the_indexs_stride_and_label_format(tiny_index):
    """evaluate() without a config writes the report header ``occtens eval`` writes: a 2 Hz index
    taken from 10 Hz labels (keyframe stride 5) says so in both."""
    index = SceneIndex.load(tiny_index)
    cv = load_predictor("ego-warp-cv", index.grid)
    assert (window_config(cv, index).keyframe_stride, window_config(cv, index).label_format) == (1, index.label_format)
    strided = index.keyframes(2)
    cfg = window_config(cv, strided)
    assert cfg.keyframe_stride == 2 and cfg.label_format == strided.label_format
    # and the report's header is the config's (a window short enough for the strided scenes)
    short = EvalConfig(history=1, future=1, keyframe_stride=cfg.keyframe_stride, label_format=cfg.label_format,
                       step_seconds=cfg.step_seconds)
    rep = evaluate(cv, strided, EvalOptions(windows=1, config=short))["forecast"]
    assert rep["keyframe_stride"] == 2
