"""Motion tokenizer: zero-centred bins, token layout, split/join, error bounds, clamping, files, floors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from occtens.tokenizer import MotionTokenizerConfig
from occtens.tokenizer.motion import (
    MotionTokenizer,
    MotionTokenizerError,
    compose_trajectory,
    split_motions,
    zero_centred_bins,
)

GOALS = {"1s": 0.05, "2s": 0.10, "3s": 0.20}  # planning-floor goals


def configured(bins=(4, 3, 5)):
    cfg = MotionTokenizerConfig(num_bins=bins, range_min=(0.0, -1.0, -0.5), range_max=(8.0, 1.0, 0.5))
    return MotionTokenizer(cfg)


def test_bins_by_hand():
    """dx over [0, 8] in 4 bins: zero must be a centre, so the first bin is centred at 0 and
    w = 8 / 3.5; dy over [-1, 1] in 3 bins: w = 2/3 with the middle bin at 0; dtheta over
    [-0.5, 0.5] in 5 bins: w = 0.2, zero bin 2."""
    tok = configured()
    np.testing.assert_allclose(tok.bin_width, [8 / 3.5, 2 / 3, 0.2], rtol=1e-15)
    assert tok.zero_bin.tolist() == [0, 1, 2]
    np.testing.assert_allclose(tok.range_min, [-8 / 7, -1.0, -0.5], rtol=1e-15)
    np.testing.assert_allclose(tok.range_max, [8.0, 1.0, 0.5], rtol=1e-15)
    assert tok.num_bins == (4, 3, 5) and tok.vocab_size == 60
    # bins (3, 2, 0): centre (3 w_x, 2/3, -0.4), token 3 + 2 * 4 + 0 * 12 = 11
    assert int(tok.encode(np.array([3 * 8 / 3.5, 2 / 3, -0.4]))) == 11
    # zero motion: bins (0, 1, 2), token 0 + 1 * 4 + 2 * 12 = 28, decoded exactly to zero
    assert int(tok.encode(np.zeros(3))) == 28
    assert tok.decode(np.array(28)).tolist() == [0.0, 0.0, 0.0]


def test_every_token_decodes_to_its_centre_and_back():
    tok = configured()
    all_tokens = np.arange(60)
    centres = tok.decode(all_tokens)
    np.testing.assert_array_equal(tok.encode(centres), all_tokens)
    assert tok.num_clamped.sum() == 0


@pytest.mark.parametrize("lo,hi,V", [(0.0, 8.0, 128), (0.3, 5.0, 64), (-0.27, 0.18, 64), (-0.41, 0.31, 127),
                                     (-3.0, -0.5, 16), (-1e-3, 7.3, 1), (-0.5, 0.5, 2), (-0.1, 9.9, 255)])
def test_zero_is_a_centre_and_the_bins_are_the_narrowest_that_cover(lo, hi, V):
    """Configured ranges, asymmetric ones and ranges without zero: decode(encode(0)) is 0 bit for bit,
    the bins cover [min(lo, 0), max(hi, 0)], and no narrower width covers it with a centre at 0."""
    cfg = MotionTokenizerConfig(num_bins=(V, V, V), range_min=(lo,) * 3, range_max=(hi,) * 3)
    tok = MotionTokenizer(cfg)
    zero = tok.decode(tok.encode(np.zeros(3)))
    assert zero.tobytes() == np.zeros(3).tobytes()  # +0.0, not a tiny number (nor -0.0)
    t = tok.decode(torch.tensor(int(tok.encode(np.zeros(3)))))
    assert t.dtype == torch.float32 and t.tolist() == [0.0, 0.0, 0.0]
    assert tok.range_min[0] <= min(lo, 0.0) + 1e-12 and tok.range_max[0] >= max(hi, 0.0) - 1e-12
    w = tok.bin_width[0] * (1 - 1e-9)
    for z in range(V):  # independently: a narrower width covers the range for no zero bin
        assert -(z + 0.5) * w > min(lo, 0.0) or (V - z - 0.5) * w < max(hi, 0.0)
    assert zero_centred_bins(lo, hi, V) == (tok.bin_width[0], tok.zero_bin[0])


def test_zero_is_a_centre_when_fitted():
    rng = np.random.default_rng(3)
    # dx never negative and rarely zero, dy and dtheta asymmetric around zero
    m = np.stack([rng.uniform(0.2, 6.0, 500), rng.normal(0.05, 0.1, 500), rng.normal(-0.02, 0.05, 500)], 1)
    tok = MotionTokenizer(MotionTokenizerConfig(num_bins=(128, 64, 128))).fit(m)
    assert tok.decode(tok.encode(np.zeros((2, 3)))).tobytes() == np.zeros((2, 3)).tobytes()
    assert tok.range_min[0] <= 0.0  # the range was widened to contain zero


def test_round_trip_error_at_most_half_a_bin():
    tok = configured(bins=(16, 8, 8))
    rng = np.random.default_rng(0)
    m = rng.uniform(tok.range_min, tok.range_max, size=(500, 3))
    err = np.abs(tok.decode(tok.encode(m)) - m)
    half = tok.bin_width / 2
    assert np.all(err <= half + 1e-12)
    rep = tok.round_trip_error(m.reshape(50, 10, 3))
    assert rep["xy_l2_max"] <= math.hypot(*half[:2]) + 1e-12
    assert rep["dtheta_abs_max"] <= half[2] + 1e-12
    assert set(rep["planning_l2_floor"]) == {"1s", "2s", "3s"}
    f = rep["planning_l2_floor"]
    assert f["1s"] < f["2s"] < f["3s"]  # accumulated error grows with the horizon


def test_planning_floor_by_hand():
    """dx over [0, 4] in 2 bins: w = 8/3, centres 0 and 8/3; dy and dtheta have one bin, centred at 0.
    Motions dx = 0.5, 1.5 decode to 0 and 8/3 (errors 0.5 and 7/6): the 0.5 s floor is their mean,
    the 1 s floor |2 - 8/3| = 2/3."""
    cfg = MotionTokenizerConfig(num_bins=(2, 1, 1), range_min=(0.0, -1.0, -1.0), range_max=(4.0, 1.0, 1.0), dt=0.5)
    tok = MotionTokenizer(cfg)
    m = np.array([[0.5, 0.0, 0.0], [1.5, 0.0, 0.0]])
    np.testing.assert_allclose(tok.decode(tok.encode(m)), [[0.0, 0.0, 0.0], [8 / 3, 0.0, 0.0]], rtol=1e-15)
    rep = tok.round_trip_error(m, horizons_s=(0.5, 1.0))
    assert rep["planning_l2_floor"]["0.5s"] == pytest.approx((0.5 + 7 / 6) / 2)
    assert rep["planning_l2_floor"]["1s"] == pytest.approx(2 / 3)


def test_split_join_round_trip_and_layout():
    tok = configured(bins=(5, 3, 4))
    t = np.arange(tok.vocab_size)
    b = tok.split_tokens(t)
    # independent: token = ix + iy * V_x + it * V_x * V_y is C order over (it, iy, ix)
    it, iy, ix = np.unravel_index(t, (4, 3, 5))
    np.testing.assert_array_equal(b, np.stack([ix, iy, it], -1))
    assert b.dtype == np.int64
    np.testing.assert_array_equal(tok.join_bins(b), t)
    np.testing.assert_array_equal(tok.decode_bins(b), tok.decode(t))
    tt = torch.arange(tok.vocab_size).view(6, 10)
    bt = tok.split_tokens(tt)
    assert bt.dtype == torch.int64 and bt.shape == (6, 10, 3)
    assert torch.equal(tok.join_bins(bt), tt)
    np.testing.assert_array_equal(tok.decode_bins(bt).numpy(), tok.decode(t).astype(np.float32).reshape(6, 10, 3))
    m = tok.decode(t)
    assert torch.equal(tok.bins(torch.from_numpy(m)), torch.from_numpy(b))  # torch in, torch out
    np.testing.assert_array_equal(tok.join_bins(tok.bins(m)), tok.encode(m))
    with pytest.raises(ValueError, match="bins must be in"):
        tok.join_bins(np.array([5, 0, 0]))
    with pytest.raises(ValueError, match="bins must be in"):
        tok.decode_bins(torch.tensor([0, -1, 0]))
    with pytest.raises(ValueError, match="tokens must be in"):
        tok.split_tokens(np.array([tok.vocab_size]))


def test_compose_trajectory_turns():
    # forward 1 m, turn left 90 degrees, forward 1 m -> ends at (1, 1)
    m = np.array([[[1.0, 0.0, math.pi / 2], [1.0, 0.0, 0.0]]])
    np.testing.assert_allclose(compose_trajectory(m)[0], [[1.0, 0.0], [1.0, 1.0]], atol=1e-12)


def test_out_of_range_is_clamped_and_counted():
    tok = configured()
    t = tok.encode(np.array([[100.0, 0.0, 0.0], [-5.0, 0.0, 9.0], tok.range_max]))
    np.testing.assert_array_equal(tok.bins(np.array([100.0, 0.0, 0.0])), [3, 1, 2])
    assert tok.num_clamped.tolist() == [3, 0, 1]  # two dx beyond, one dtheta; the covered range's edge is not clamped
    assert t.max() < tok.vocab_size


def test_fit_uses_robust_percentiles_and_torch_io():
    rng = np.random.default_rng(1)
    m = np.stack([rng.uniform(0, 5, 1000), rng.normal(0, 0.1, 1000), rng.normal(0, 0.02, 1000)], 1)
    m[0] = [500.0, 50.0, 5.0]  # one bad pose must not stretch the range
    tok = MotionTokenizer(MotionTokenizerConfig(num_bins=(8, 8, 8))).fit(m)
    # the 99.5th percentile (~5) plus the default margin of a quarter of the span: ~6.25, nowhere near 500
    assert tok.range_max[0] < 7.0 and tok.range_min[0] <= 0.0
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
    np.testing.assert_array_equal(back.bin_width, tok.bin_width)
    with pytest.raises(MotionTokenizerError, match="num_bins"):
        MotionTokenizer.load(p, expected_config=MotionTokenizerConfig(num_bins=(8, 4, 5)))
    good = json.loads(p.read_text())
    bad = [("v1", {"version": 1}, "version 1, this code reads 2.*--motion-bins"),
           ("w", {"bin_width": [1.0, 0.0, 1.0]}, "bin_width"), ("z", {"zero_bin": [0, 4, 0]}, "zero_bin"),
           ("m", {"zero_bin": None}, "bad bins")]
    for name, change, match in bad:
        (tmp_path / f"{name}.json").write_text(json.dumps({**good, **change}))
        with pytest.raises(MotionTokenizerError, match=match):
            MotionTokenizer.load(tmp_path / f"{name}.json")
    (tmp_path / "t.json").write_text(p.read_text()[:40])
    with pytest.raises(MotionTokenizerError, match="t.json: not a readable"):
        MotionTokenizer.load(tmp_path / "t.json")


def test_fit_treats_float_noise_as_a_flat_component():
    rng = np.random.default_rng(0)
    m = np.zeros((200, 3))
    m[:, 0] = rng.uniform(0.0, 5.0, 200)
    m[:, 1] = rng.uniform(-3e-17, 6e-19, 200)  # dy never varies: only float noise
    tok = MotionTokenizer(MotionTokenizerConfig(num_bins=(8, 4, 4))).fit(m)
    assert tok.range_max[1] - tok.range_min[1] >= 1e-3
    assert np.all(tok.decode(tok.encode(m))[:, 1] == 0.0)


def _preset_motion(name):
    from occtens.presets import get_preset

    return get_preset(name).motion


@pytest.mark.parametrize("preset", ["paper", "cpu"])
def test_planning_floor_on_the_real_fixture_is_below_the_goals(nuscenes_fixtures, preset):
    """The trajectories of the nuScenes mini val pickle, ranges fitted on them (its only split)."""
    from occtens.data.readers.occworld import read_occworld_pkl

    index = read_occworld_pkl(nuscenes_fixtures / "nuscenes_mini_infos_val.pkl", nuscenes_fixtures)
    seqs = split_motions(index, None)
    assert sum(len(s) for s in seqs) == 79  # 2 scenes, 81 frames
    tok = MotionTokenizer(_preset_motion(preset)).fit(np.concatenate(seqs))
    floor = tok.round_trip_error(seqs)["planning_l2_floor"]
    assert all(floor[h] <= GOALS[h] for h in GOALS), floor


@pytest.mark.slow
def test_planning_floor_on_the_default_synthetic_val_split_is_below_the_goals():
    """`occtens synth` defaults: ranges fitted on the 40 train scenes, floor on the 4 val scenes.

    The trajectories come straight from the simulator (no rendering); the files round positions
    to 0.1 mm, which moves the floor by far less than the margin to the goals.
    """
    from occtens.data.poses import relative_motions
    from occtens.data.synthetic import SynthConfig
    from occtens.data.synthetic.generate import scene_rngs
    from occtens.data.synthetic.network import make_network
    from occtens.data.synthetic.traffic import simulate_world

    cfg = SynthConfig()

    def motions(split, n):
        out = []
        for i in range(n):
            rng = scene_rngs(cfg.seed, split, i)[0]
            traj = simulate_world(make_network(rng), rng, cfg.frames, cfg.frame_interval_us / 1e6)[0]
            T = np.tile(np.eye(4), (cfg.frames, 1, 1))
            c, s = np.cos(traj.yaw[0]), np.sin(traj.yaw[0])
            T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
            T[:, :2, 3] = traj.xy[0]
            out.append(relative_motions(T)[1:])
        return out

    tok = MotionTokenizer(_preset_motion("cpu")).fit(np.concatenate(motions("train", cfg.train_scenes)))
    floor = tok.round_trip_error(motions("val", cfg.val_scenes))["planning_l2_floor"]
    assert all(floor[h] <= GOALS[h] for h in GOALS), floor
