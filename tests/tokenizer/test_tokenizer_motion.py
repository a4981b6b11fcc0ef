"""Motion tokenizer: token layout, bin-centre round trip, error bounds, clamping, files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from occtens.tokenizer import MotionTokenizerConfig
from occtens.tokenizer.motion import MotionTokenizer, MotionTokenizerError, compose_trajectory


def configured(bins=(4, 3, 5)):
    cfg = MotionTokenizerConfig(num_bins=bins, range_min=(0.0, -1.0, -0.5), range_max=(8.0, 1.0, 0.5))
    return MotionTokenizer(cfg)


def test_token_layout_and_bin_centres_map_to_themselves():
    tok = configured()
    assert tok.vocab_size == 60
    # bin (ix, iy, it) = (3, 1, 2) has centre (7, 0, 0) -> token 3 + 1*4 + 2*12 = 31
    assert int(tok.encode(np.array([7.0, 0.0, 0.0]))) == 31
    all_tokens = np.arange(60)
    centres = tok.decode(all_tokens)
    np.testing.assert_array_equal(tok.encode(centres), all_tokens)
    np.testing.assert_allclose(tok.decode(tok.encode(centres)), centres)
    assert tok.num_clamped.sum() == 0


def test_round_trip_error_at_most_half_a_bin():
    tok = configured(bins=(16, 8, 8))
    rng = np.random.default_rng(0)
    m = rng.uniform([0, -1, -0.5], [8, 1, 0.5], size=(500, 3))
    err = np.abs(tok.decode(tok.encode(m)) - m)
    half = tok.bin_width / 2
    assert np.all(err <= half + 1e-12)
    rep = tok.round_trip_error(m.reshape(50, 10, 3))
    assert rep["xy_l2_max"] <= math.hypot(*half[:2]) + 1e-12
    assert rep["dtheta_abs_max"] <= half[2] + 1e-12
    assert set(rep["planning_l2_floor"]) == {"1s", "2s", "3s"}
    # accumulated error grows with the horizon
    f = rep["planning_l2_floor"]
    assert f["1s"] < f["2s"] < f["3s"]


def test_planning_floor_by_hand():
    """Two steps straight ahead, quantization error only in dx: the floor at 1 s is the summed dx error."""
    cfg = MotionTokenizerConfig(num_bins=(2, 1, 1), range_min=(0.0, -1.0, -1.0), range_max=(4.0, 1.0, 1.0), dt=0.5)
    tok = MotionTokenizer(cfg)
    m = np.array([[0.5, 0.0, 0.0], [1.5, 0.0, 0.0]])  # both decode to dx = 1.0 (bin centre), dy 0, dtheta 0
    rep = tok.round_trip_error(m, horizons_s=(0.5, 1.0))
    # 0.5 s: windows of one step -> errors 0.5, 0.5; 1 s: one window, end positions 2.0 vs 2.0
    assert rep["planning_l2_floor"]["0.5s"] == pytest.approx(0.5)
    assert rep["planning_l2_floor"]["1s"] == pytest.approx(0.0)


def test_compose_trajectory_turns():
    # forward 1 m, turn left 90 degrees, forward 1 m -> ends at (1, 1)
    m = np.array([[[1.0, 0.0, math.pi / 2], [1.0, 0.0, 0.0]]])
    np.testing.assert_allclose(compose_trajectory(m)[0], [[1.0, 0.0], [1.0, 1.0]], atol=1e-12)


def test_out_of_range_is_clamped_and_counted():
    tok = configured()
    t = tok.encode(np.array([[100.0, 0.0, 0.0], [-5.0, 0.0, 9.0], [8.0, 1.0, 0.5]]))
    np.testing.assert_array_equal(tok.bins(np.array([100.0, 0.0, 0.0])), [3, 1, 2])
    assert tok.num_clamped.tolist() == [3, 0, 1]  # two dx beyond, one dtheta; the exact top edge is not clamped
    assert t.max() < tok.vocab_size


def test_fit_uses_robust_percentiles_and_torch_io():
    rng = np.random.default_rng(1)
    m = np.stack([rng.uniform(0, 5, 1000), rng.normal(0, 0.1, 1000), rng.normal(0, 0.02, 1000)], 1)
    m[0] = [500.0, 50.0, 5.0]  # one bad pose must not stretch the range
    tok = MotionTokenizer(MotionTokenizerConfig(num_bins=(8, 8, 8))).fit(m)
    assert tok.range_max[0] < 6.0 and tok.range_min[0] < 0.1
    x = torch.tensor(m[:5], dtype=torch.float32)
    t = tok.encode(x)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.int64 and t.shape == (5,)
    d = tok.decode(t)
    assert isinstance(d, torch.Tensor) and d.shape == (5, 3)
    with pytest.raises(MotionTokenizerError, match="empty"):
        MotionTokenizer(MotionTokenizerConfig()).fit(np.zeros((0, 3)))
    with pytest.raises(MotionTokenizerError, match="no ranges"):
        MotionTokenizer(MotionTokenizerConfig()).encode(np.zeros(3))


def test_save_load_and_refusals(tmp_path):
    rng = np.random.default_rng(2)
    tok = MotionTokenizer(MotionTokenizerConfig(num_bins=(8, 4, 4))).fit(rng.normal(size=(100, 3)))
    p = tok.save(tmp_path / "motion.json")
    back = MotionTokenizer.load(p, expected_config=tok.cfg)
    m = rng.normal(size=(20, 3))
    np.testing.assert_array_equal(back.encode(m), tok.encode(m))
    with pytest.raises(MotionTokenizerError, match="num_bins"):
        MotionTokenizer.load(p, expected_config=MotionTokenizerConfig(num_bins=(8, 4, 5)))
    d = json.loads(p.read_text())
    d["version"] = 99
    (tmp_path / "v.json").write_text(json.dumps(d))
    with pytest.raises(MotionTokenizerError, match="version"):
        MotionTokenizer.load(tmp_path / "v.json")
    d["version"] = 1
    d["range_max"] = d["range_min"]
    (tmp_path / "r.json").write_text(json.dumps(d))
    with pytest.raises(MotionTokenizerError, match="must exceed"):
        MotionTokenizer.load(tmp_path / "r.json")
    (tmp_path / "t.json").write_text(p.read_text()[:40])
    with pytest.raises(MotionTokenizerError, match="unreadable"):
        MotionTokenizer.load(tmp_path / "t.json")


def test_fit_treats_float_noise_as_a_flat_component():
    from occtens.tokenizer.config import MotionTokenizerConfig
    from occtens.tokenizer.motion import MotionTokenizer

    rng = np.random.default_rng(0)
    m = np.zeros((200, 3))
    m[:, 0] = rng.uniform(0.0, 5.0, 200)
    m[:, 1] = rng.uniform(-3e-17, 6e-19, 200)  # dy never varies: only float noise
    tok = MotionTokenizer(MotionTokenizerConfig(num_bins=(8, 4, 4))).fit(m)
    assert tok.range_max[1] - tok.range_min[1] >= 1e-3
    assert np.all(np.abs(tok.decode(tok.encode(m))[:, 1]) < 1e-3)
