"""Scene-bootstrap confidence intervals of the forecast and planning figures (numpy only).

Why scenes and not windows: the stride-1 windows of one scene share all but one of their frames
and one world, so they are far from independent; a window bootstrap would give intervals several
times too narrow. The resampling unit is therefore the scene: a resample draws ``n`` scenes of the
``n`` evaluated with replacement, and every figure is recomputed from the drawn scenes' summed
counts. IoU / mIoU are ratios of *summed* intersections over *summed* unions (metrics.py), so a
resample re-sums the per-scene intersection / union counts, weighted by how often each scene was
drawn; averaging per-scene mIoUs would be another (and biased) number. Planning L2 is a summed
distance over a summed count of valid steps, and a collision rate summed collisions over summed
eligible steps: the same re-summing.

Pairing: the (resamples, n_scenes) index matrix is drawn once from ``seed`` by
:func:`resample_indices`, a function of (n_scenes, resamples, seed) only. Two predictors
evaluated on the same scene set (scenes in sorted-name order) with the same seed get the very same
resamples, so the difference A - B can be bootstrapped per resample (:func:`paired_difference`):
the scene-to-scene variation they share cancels, and a 0.5-point margin can be told from noise
where two separate intervals would overlap.

The interval is the percentile interval of the resampled figures (not symmetric in general, so
tables print ``value [lo, hi]``). Resamples where a ratio is undefined (no valid step drawn) are
left out of that figure's percentiles.

Per-scene statistics, as reports store them under ``"per_scene"``:

- forecast: ``scenes`` (sorted names), ``windows`` (S,), ``classes`` (the C averaged class
  names), ``intersection`` / ``union`` / ``gt`` (S, F, C): per class TP, TP + FP + FN and TP + FN;
  ``occ_intersection`` / ``occ_union`` / ``occ_gt`` (S, F): the same for occupied vs free;
- planning: ``scenes``, ``windows``, and (S, F) ``l2_sum``, ``l2_n``, ``box_coll``, ``box_elig``,
  ``point_coll``, ``point_elig``.
"""

from __future__ import annotations

import warnings
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "DEFAULT_RESAMPLES",
    "DEFAULT_LEVEL",
    "FORECAST_FIGURES",
    "PLANNING_FIGURES",
    "resample_indices",
    "resample_weights",
    "percentile_interval",
    "miou_from_counts",
    "iou_from_counts",
    "ratio_from_counts",
    "figure_samples",
    "bootstrap_ci",
    "paired_difference",
    "class_subset",
    "compare_reports",
]

DEFAULT_RESAMPLES = 1000
MIN_SCENES = 2  # one scene resampled is always itself: a zero-width interval that says nothing
DEFAULT_LEVEL = 0.95
FORECAST_FIGURES = ("miou", "iou")
PLANNING_FIGURES = ("l2_at", "collision_box", "collision_point")
METHOD = "percentile interval over scene resamples drawn with replacement (paired: same seed, same scenes)"


def resample_indices(n_scenes: int, resamples: int, seed: int) -> np.ndarray:
    """(resamples, n_scenes) int64 scene indices drawn with replacement; a function of its
    arguments only, so every report of one scene set and seed shares them."""
    if n_scenes < 1:
        raise ValueError(f"bootstrap: need >= 1 scene, got {n_scenes}")
    if resamples < 1:
        raise ValueError(f"bootstrap: resamples must be >= 1, got {resamples}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(n_scenes)]))
    return rng.integers(0, n_scenes, size=(int(resamples), int(n_scenes)), dtype=np.int64)


def resample_weights(idx_RS: np.ndarray, n_scenes: int) -> np.ndarray:
    """(R, S) index matrix -> (R, n_scenes) float64: how many times each scene was drawn."""
    idx = np.asarray(idx_RS, dtype=np.int64)
    if idx.ndim != 2 or (idx.size and (idx.min() < 0 or idx.max() >= n_scenes)):
        raise ValueError(f"bootstrap: index matrix must be (R, S) with values in [0, {n_scenes})")
    R = idx.shape[0]
    flat = (np.arange(R, dtype=np.int64)[:, None] * n_scenes + idx).ravel()
    return np.bincount(flat, minlength=R * n_scenes).reshape(R, n_scenes).astype(np.float64)


def _weighted(w_RS: np.ndarray, x_S: np.ndarray) -> np.ndarray:
    """sum_s w[r, s] * x[s, ...] -> (R, ...)."""
    x = np.asarray(x_S, dtype=np.float64)
    return np.tensordot(w_RS, x, axes=([1], [0]))


def _iou(inter: np.ndarray, union: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """IoU with the occworld empty-class rule (no GT voxels -> 1, metrics.py)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(gt > 0, inter / np.maximum(union, 1), 1.0)


def miou_from_counts(inter_SFC: Any, union_SFC: Any, gt_SFC: Any, w_RS: np.ndarray) -> np.ndarray:
    """(R, F) mIoU (%) of each resample: per class summed intersection / summed union, then the
    mean over classes (a class with no GT voxels in the resample scores 100, occworld rule)."""
    return 100.0 * _iou(_weighted(w_RS, inter_SFC), _weighted(w_RS, union_SFC), _weighted(w_RS, gt_SFC)).mean(-1)


def iou_from_counts(inter_SF: Any, union_SF: Any, gt_SF: Any, w_RS: np.ndarray) -> np.ndarray:
    """(R, F) occupied-vs-free IoU (%) of each resample."""
    return 100.0 * _iou(_weighted(w_RS, inter_SF), _weighted(w_RS, union_SF), _weighted(w_RS, gt_SF))


def ratio_from_counts(num_SF: Any, den_SF: Any, w_RS: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """(R, F) summed numerator / summed denominator of each resample, NaN where the denominator is 0."""
    num, den = _weighted(w_RS, num_SF), _weighted(w_RS, den_SF)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, scale * num / np.where(den > 0, den, 1.0), np.nan)


def _kind(per_scene: Mapping[str, Any]) -> str:
    if "intersection" in per_scene:
        return "forecast"
    if "l2_sum" in per_scene:
        return "planning"
    raise ValueError("per_scene statistics of neither a forecast (intersection) nor a planning (l2_sum) report")


def figure_samples(per_scene: Mapping[str, Any], w_RS: np.ndarray) -> dict[str, np.ndarray]:
    """{figure: (R, F)} for every figure of the report kind, from its per-scene counts."""
    p = per_scene
    if _kind(p) == "forecast":
        return {"miou": miou_from_counts(p["intersection"], p["union"], p["gt"], w_RS),
                "iou": iou_from_counts(p["occ_intersection"], p["occ_union"], p["occ_gt"], w_RS)}
    return {"l2_at": ratio_from_counts(p["l2_sum"], p["l2_n"], w_RS),
            "collision_box": ratio_from_counts(p["box_coll"], p["box_elig"], w_RS, 100.0),
            "collision_point": ratio_from_counts(p["point_coll"], p["point_elig"], w_RS, 100.0)}


def percentile_interval(samples_R: np.ndarray, level: float = DEFAULT_LEVEL) -> np.ndarray:
    """(2, ...) [lo, hi] percentiles along axis 0, NaN resamples left out (all NaN: NaN)."""
    if not 0 < level < 1:
        raise ValueError(f"bootstrap: level must be in (0, 1), got {level}")
    a = 100.0 * (1 - level) / 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN column is NaN, by intent
        return np.nanpercentile(np.asarray(samples_R, dtype=np.float64), [a, 100.0 - a], axis=0)


def _with_avg(samples_RF: np.ndarray, heads: Mapping[str, int]) -> dict[str, np.ndarray]:
    """{"1s": (R,), ..., "avg": (R,)}: the headline steps and their mean (mean of the defined ones,
    as the reports' ``*_avg``)."""
    out = {h: samples_RF[:, k] for h, k in heads.items()}
    if heads:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out["avg"] = np.nanmean(samples_RF[:, list(heads.values())], axis=1)
    return out


def _interval_dict(samples: dict[str, np.ndarray], heads: Mapping[str, int], level: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for fig, s_RF in samples.items():
        out[fig] = [_pair(v) for v in percentile_interval(s_RF, level).T]  # per future step
        for h, s_R in _with_avg(s_RF, heads).items():
            out[f"{fig}_{h}"] = _pair(percentile_interval(s_R, level))
    return out


def _pair(lo_hi: Sequence[float]) -> list[float | None]:
    return [None if not np.isfinite(v) else float(v) for v in lo_hi]


def _undefined_below_min(samples: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """All NaN (no interval, no verdict) with fewer than MIN_SCENES scenes."""
    return samples if n >= MIN_SCENES else {k: np.full_like(v, np.nan) for k, v in samples.items()}


def _check_stats(per_scene: Mapping[str, Any]) -> int:
    n = len(per_scene.get("scenes", ()))
    if n < 1:
        raise ValueError("bootstrap: the report's per_scene statistics name no scene")
    return n


def bootstrap_ci(per_scene: Mapping[str, Any], heads: Mapping[str, int], resamples: int = DEFAULT_RESAMPLES,
                 seed: int = 0, level: float = DEFAULT_LEVEL, idx_RS: np.ndarray | None = None) -> dict[str, Any]:
    """The ``"ci"`` block of a report: per figure a [lo, hi] per future step (``miou``: [[lo, hi], ...])
    and for each headline step and their average (``miou_1s``, ``miou_avg``: [lo, hi]), with how it
    was drawn. ``idx_RS`` overrides the drawn index matrix (tests)."""
    n = _check_stats(per_scene)
    if idx_RS is None:
        idx_RS = resample_indices(n, resamples, seed)
    w = resample_weights(idx_RS, n)
    out: dict[str, Any] = {"resamples": int(w.shape[0]), "seed": int(seed), "level": float(level), "unit": "scene",
                           "scenes": n, "method": METHOD}
    out.update(_interval_dict(_undefined_below_min(figure_samples(per_scene, w), n), heads, level))
    return out


def _aligned(a: Mapping[str, Any], b: Mapping[str, Any]) -> tuple[Mapping[str, Any], Mapping[str, Any]]:
    """Both per-scene blocks, refused unless they are of one kind, one scene set, one window count
    per scene and one class list."""
    if _kind(a) != _kind(b):
        raise ValueError("compare: one report is a forecast, the other a planning report")
    sa, sb = list(a["scenes"]), list(b["scenes"])
    if sa != sb:
        only_a, only_b = sorted(set(sa) - set(sb)), sorted(set(sb) - set(sa))
        raise ValueError(f"compare: the reports were evaluated on different scene sets ({len(sa)} vs {len(sb)} scenes; "
                         f"only in A: {only_a[:3]}, only in B: {only_b[:3]}): no paired difference")
    if list(a.get("windows", [])) != list(b.get("windows", [])):
        raise ValueError("compare: the reports hold different windows per scene: no paired difference")
    if list(a.get("classes", [])) != list(b.get("classes", [])):
        raise ValueError("compare: the reports average different classes")
    return a, b


def paired_difference(per_scene_a: Mapping[str, Any], per_scene_b: Mapping[str, Any], heads: Mapping[str, int],
                      resamples: int = DEFAULT_RESAMPLES, seed: int = 0, level: float = DEFAULT_LEVEL,
                      idx_RS: np.ndarray | None = None) -> dict[str, Any]:
    """A - B per figure and headline step on the same resamples: ``{"miou_1s": {"a", "b", "diff",
    "ci": [lo, hi], "verdict"}, ...}`` plus how it was drawn. ``verdict`` is "A above B" / "A below B"
    only where the interval excludes zero, else "not resolved" (for L2 and collisions, above = worse)."""
    a, b = _aligned(per_scene_a, per_scene_b)
    n = _check_stats(a)
    if idx_RS is None:
        idx_RS = resample_indices(n, resamples, seed)
    w = resample_weights(idx_RS, n)
    full = np.ones((1, n))
    sa, sb = _undefined_below_min(figure_samples(a, w), n), _undefined_below_min(figure_samples(b, w), n)
    pa, pb = figure_samples(a, full), figure_samples(b, full)
    figures: dict[str, Any] = {}
    for fig in sa:
        hs_a, hs_b = _with_avg(sa[fig], heads), _with_avg(sb[fig], heads)
        ps_a, ps_b = _with_avg(pa[fig], heads), _with_avg(pb[fig], heads)
        for h in hs_a:
            lo, hi = _pair(percentile_interval(hs_a[h] - hs_b[h], level))
            va, vb = float(ps_a[h][0]), float(ps_b[h][0])
            verdict = ("A above B" if lo is not None and lo > 0 else
                       "A below B" if hi is not None and hi < 0 else "not resolved")
            figures[f"{fig}_{h}"] = {"a": _num(va), "b": _num(vb), "diff": _num(va - vb), "ci": [lo, hi],
                                     "verdict": verdict}
    return {"resamples": int(w.shape[0]), "seed": int(seed), "level": float(level), "unit": "scene", "scenes": n,
            "method": METHOD, "figures": figures}


def _num(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


# what two reports must share to be compared pair-wise (the window set and how it is scored)
PROTOCOL_KEYS = ("protocol", "history", "future", "frame_seconds", "keyframe_stride", "headline_steps", "camera_mask",
                 "split")


def class_subset(per_scene: Mapping[str, Any], classes: Sequence[str], where: str = "report") -> dict[str, Any]:
    """A forecast report's per-scene counts with only ``classes`` on the class axis, so its mIoU is
    the mean over those classes (e.g. the dynamic ones: what a static warp cannot move). The
    occupied-vs-free IoU does not depend on the classes and is kept as it is."""
    if _kind(per_scene) != "forecast":
        raise ValueError(f"{where}: a class subset applies to forecast reports only")
    names = list(per_scene["classes"])
    unknown = [c for c in classes if c not in names]
    if unknown or not classes:
        raise ValueError(f"{where}: unknown class(es) {unknown or classes} (the report's: {', '.join(names)})")
    cols = [names.index(c) for c in classes]
    out = dict(per_scene)
    for k in ("intersection", "union", "gt"):
        out[k] = np.asarray(per_scene[k])[..., cols].tolist()
    out["classes"] = list(classes)
    return out


def compare_reports(a: Mapping[str, Any], b: Mapping[str, Any], resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                    level: float = DEFAULT_LEVEL, names: tuple[str, str] = ("A", "B"),
                    classes: Sequence[str] | None = None) -> dict[str, Any]:
    """``occtens eval compare``: the paired difference A - B of two reports on the same resamples,
    recomputed from both reports' per-scene counts; with ``classes`` the mIoU is the mean over
    those classes only (:func:`class_subset`). Refused, in one line: reports without per-scene
    counts (written before them), of different kinds, protocols or scene sets."""
    for name, rep in zip(names, (a, b)):
        if "per_scene" not in rep:
            raise ValueError(f"{name}: the report has no per_scene counts (written before scene bootstraps, or its "
                             "windows named no scene): evaluate it again")
    diff = [k for k in PROTOCOL_KEYS if a.get(k) != b.get(k)]
    if diff:
        k = diff[0]
        raise ValueError(f"{names[0]} and {names[1]} differ in {', '.join(diff)} ({k}: {a.get(k)!r} vs {b.get(k)!r}): "
                         "not one protocol, no paired difference")
    wa, wb = a.get("windows"), b.get("windows")
    if isinstance(wa, list) and isinstance(wb, list) and [list(w) for w in wa] != [list(w) for w in wb]:
        # two subsets of one split (``--windows N``, explicit pairs) can hold the same count per scene
        raise ValueError(f"{names[0]} and {names[1]} were evaluated on different windows ({len(wa)} vs {len(wb)} "
                         "listed, not the same pairs): no paired difference")
    psa, psb = a["per_scene"], b["per_scene"]
    if classes is not None:
        psa, psb = class_subset(psa, classes, names[0]), class_subset(psb, classes, names[1])
    out = paired_difference(psa, psb, a.get("headline_steps", {}), resamples, seed, level)
    if classes is not None:
        out["classes"] = list(classes)
    out.update({"kind": _kind(a["per_scene"]), "a": {"file": names[0], "predictor": a.get("predictor"),
                                                      "poses": a.get("poses")},
                "b": {"file": names[1], "predictor": b.get("predictor"), "poses": b.get("poses")},
                **{k: a.get(k) for k in PROTOCOL_KEYS}, "num_windows": a.get("num_windows")})
    return out
