"""occtens.eval.bootstrap: scene-bootstrap CIs against hand-computed and closed-form cases, and
the per-scene counts the reports keep against the reports' own figures."""

from __future__ import annotations

import numpy as np
import pytest

from occtens.eval import bootstrap as B


def _forecast_stats(inter, union, gt, occ_inter, occ_union, occ_gt, names=None):
    n = len(inter)
    return {"scenes": names or [f"s{i}" for i in range(n)], "windows": [1] * n, "classes": ["a", "b"][: len(inter[0][0])],
            "intersection": inter, "union": union, "gt": gt, "occ_intersection": occ_inter, "occ_union": occ_union,
            "occ_gt": occ_gt}


def test_resample_weights_count_draws():
    idx = np.array([[0, 0, 2], [1, 2, 1]])
    assert B.resample_weights(idx, 3).tolist() == [[2, 0, 1], [0, 2, 1]]
    with pytest.raises(ValueError):
        B.resample_weights(np.array([[0, 3]]), 3)


def test_resample_indices_are_a_function_of_seed_and_scene_count():
    a = B.resample_indices(5, 100, seed=7)
    assert a.shape == (100, 5) and a.min() >= 0 and a.max() <= 4
    assert np.array_equal(a, B.resample_indices(5, 100, seed=7))  # what makes two reports paired
    assert not np.array_equal(a, B.resample_indices(5, 100, seed=8))


def test_miou_resamples_re_sum_counts_hand_computed():
    """3 scenes, 1 step, 2 classes, a fixed 3 x 3 resample matrix; every value worked out by hand.

    scene counts (intersection / union / gt):  class a: s0 1/2/2, s1 3/4/3, s2 0/5/0 (no GT)
                                               class b: s0 2/4/3, s1 0/2/1, s2 6/6/6
    """
    inter = [[[1, 2]], [[3, 0]], [[0, 6]]]
    union = [[[2, 4]], [[4, 2]], [[5, 6]]]
    gt = [[[2, 3]], [[3, 1]], [[0, 6]]]
    idx = np.array([[0, 1, 2],   # a: 4/11, b: 8/12          -> (4/11 + 2/3) / 2
                    [2, 2, 2],   # a: no GT -> 1, b: 18/18   -> 1
                    [0, 0, 1]])  # a: 5/8, b: 4/10           -> (5/8 + 2/5) / 2
    w = B.resample_weights(idx, 3)
    got = B.miou_from_counts(inter, union, gt, w)[:, 0]
    want = [100 * (4 / 11 + 2 / 3) / 2, 100.0, 100 * (5 / 8 + 2 / 5) / 2]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # not the mean of per-scene mIoUs: scene 0 twice + scene 1 would average to (1/2+2/4)/2, ... instead
    per_scene_mean = np.mean([100 * (1 / 2 + 2 / 4) / 2] * 2 + [100 * (3 / 4 + 0 / 2) / 2])
    assert abs(got[2] - per_scene_mean) > 1
    # the interval of those three resamples: numpy's linear percentiles at 2.5 / 97.5 %, by hand
    s = np.sort(got)
    lo = s[0] + 0.05 * (s[1] - s[0])
    hi = s[1] + 0.95 * (s[2] - s[1])
    ci = B.bootstrap_ci(_forecast_stats(inter, union, gt, [[1], [1], [1]], [[2], [2], [2]], [[1], [1], [1]]),
                        {"1s": 0}, idx_RS=idx)
    assert ci["miou_1s"] == pytest.approx([lo, hi], rel=1e-12)
    assert ci["miou"][0] == pytest.approx([lo, hi], rel=1e-12) and ci["resamples"] == 3 and ci["unit"] == "scene"
    assert ci["iou_1s"] == pytest.approx([50.0, 50.0])  # every scene 1/2: every resample 50


def test_bootstrap_of_a_mean_matches_the_normal_interval():
    """A ratio sum(x) / sum(1) with one value per scene is the mean: its bootstrap interval is about
    mean +- 1.96 sigma / sqrt(n) (sigma the plug-in standard deviation)."""
    rng = np.random.default_rng(0)
    n = 400
    x = rng.normal(3.0, 2.0, size=n)
    stats = {"scenes": [f"s{i:03d}" for i in range(n)], "windows": [1] * n,
             "l2_sum": x[:, None].tolist(), "l2_n": [[1]] * n,
             **{k: [[0]] * n for k in ("box_coll", "box_elig", "point_coll", "point_elig")}}
    ci = B.bootstrap_ci(stats, {"1s": 0}, resamples=4000, seed=0)
    half = 1.96 * x.std() / np.sqrt(n)
    lo, hi = ci["l2_at_1s"]
    assert lo == pytest.approx(x.mean() - half, abs=0.1 * half)
    assert hi == pytest.approx(x.mean() + half, abs=0.1 * half)
    assert ci["collision_box_1s"] == [None, None]  # no eligible step anywhere: undefined, not 0


def test_paired_difference_of_a_report_with_itself_is_zero():
    inter = [[[1, 2]], [[3, 0]], [[0, 6]]]
    union = [[[2, 4]], [[4, 2]], [[5, 6]]]
    stats = _forecast_stats(inter, union, union, [[1], [2], [3]], [[2], [3], [4]], [[2], [3], [4]])
    d = B.paired_difference(stats, stats, {"1s": 0}, resamples=200, seed=3)
    for key in ("miou_1s", "iou_1s", "miou_avg", "iou_avg"):
        assert d["figures"][key]["diff"] == 0 and d["figures"][key]["ci"] == [0.0, 0.0]
        assert d["figures"][key]["verdict"] == "not resolved"


def test_paired_difference_says_above_only_when_the_interval_excludes_zero():
    """B = A with one intersection voxel less in every scene: A is above B on every resample."""
    inter = np.array([[[5, 5]], [[6, 2]], [[3, 4]], [[7, 1]]])
    union = np.full_like(inter, 10)
    a = _forecast_stats(inter.tolist(), union.tolist(), union.tolist(), [[5]] * 4, [[10]] * 4, [[10]] * 4)
    b = _forecast_stats((inter - 1).tolist(), union.tolist(), union.tolist(), [[5]] * 4, [[10]] * 4, [[10]] * 4)
    d = B.paired_difference(a, b, {"1s": 0}, resamples=300, seed=0)["figures"]
    assert d["miou_1s"]["diff"] == pytest.approx(10.0) and d["miou_1s"]["verdict"] == "A above B"
    assert d["miou_1s"]["ci"] == pytest.approx([10.0, 10.0])
    assert d["iou_1s"]["verdict"] == "not resolved"  # identical occupancy
    assert B.paired_difference(b, a, {"1s": 0}, resamples=300)["figures"]["miou_1s"]["verdict"] == "A below B"


def test_compare_refuses_other_scene_sets_protocols_and_old_reports():
    stats = _forecast_stats([[[1, 1]]] * 2, [[[2, 2]]] * 2, [[[2, 2]]] * 2, [[1]] * 2, [[2]] * 2, [[2]] * 2)
    other = dict(stats, scenes=["s0", "zz"])
    rep = {"protocol": "occworld", "history": 4, "future": 1, "headline_steps": {"1s": 0}, "per_scene": stats}
    assert B.compare_reports(rep, rep, resamples=10)["figures"]["miou_1s"]["diff"] == 0
    with pytest.raises(ValueError, match="different scene sets"):
        B.compare_reports(rep, dict(rep, per_scene=other))
    with pytest.raises(ValueError, match="differ in protocol"):
        B.compare_reports(rep, dict(rep, protocol="dome"))
    with pytest.raises(ValueError, match="no per_scene"):
        B.compare_reports(rep, {k: v for k, v in rep.items() if k != "per_scene"})
    with pytest.raises(ValueError, match="different windows"):
        B.compare_reports(rep, dict(rep, per_scene=dict(stats, windows=[1, 2])))


def test_one_scene_gives_no_interval_and_no_verdict():
    """One scene resampled is always itself: a zero-width interval would claim certainty."""
    one = _forecast_stats([[[1, 2]]], [[[2, 4]]], [[[2, 3]]], [[1]], [[2]], [[1]])
    worse = _forecast_stats([[[0, 0]]], [[[2, 4]]], [[[2, 3]]], [[0]], [[2]], [[1]])
    assert B.bootstrap_ci(one, {"1s": 0}, resamples=20)["miou_1s"] == [None, None]
    d = B.paired_difference(one, worse, {"1s": 0}, resamples=20)["figures"]["miou_1s"]
    assert d["diff"] == pytest.approx(50.0) and d["ci"] == [None, None] and d["verdict"] == "not resolved"
