"""SemanticIoU with the free class *not* last (not only the default layout).

Every other metric test puts the free class at the last index (as Occ3D's 17 of 18 does), so code
that took "the last class" for "the free class" would pass them all. Here free is class 0.
"""

from __future__ import annotations

import numpy as np
import pytest

from occtens.eval.metrics import SemanticIoU


def test_free_class_first_by_hand():
    # free = 0, classes a = 1, b = 2. GT [free, a, b, b], prediction [a, a, free, b]
    acc = SemanticIoU(3, free_index=0, class_names=("free", "a", "b"))
    acc.update(np.array([1, 1, 0, 2]), np.array([0, 1, 2, 2]))
    r = acc.compute()
    # a: TP 1 (voxel 1), FP 1 (voxel 0) -> 1/2; b: TP 1 (voxel 3), FN 1 (voxel 2) -> 1/2
    assert r["per_class_iou"] == {"a": [50.0], "b": [50.0]}
    assert r["miou"] == [50.0]
    # occupied vs free: GT occupied at 1, 2, 3; predicted at 0, 1, 3 -> TP 2, FP 1, FN 1 -> 1/2
    assert r["iou"] == [50.0]
    assert r["gt_voxels"] == {"a": [1], "b": [2]}


def test_free_class_in_the_middle_against_an_independent_formula():
    rng = np.random.default_rng(5)
    C, free = 5, 2
    pred = rng.integers(0, C, size=(4, 6, 6))
    gt = rng.integers(0, C, size=(4, 6, 6))
    acc = SemanticIoU(C, free_index=free)
    acc.update(pred, gt)
    r = acc.compute()
    ious = [np.sum((pred == c) & (gt == c)) / np.sum((pred == c) | (gt == c)) for c in range(C) if c != free]
    assert r["miou"][0] == pytest.approx(100 * np.mean(ious))
    assert sorted(r["per_class_iou"]) == ["0", "1", "3", "4"]
    po, go = pred != free, gt != free
    assert r["iou"][0] == pytest.approx(100 * np.sum(po & go) / np.sum(po | go))
