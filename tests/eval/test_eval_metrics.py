"""SemanticIoU / CodebookUsage pinned to hand-computed values; streaming equals one-shot."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from occtens.eval.metrics import CodebookUsage, SemanticIoU


def test_three_voxel_case_by_hand():
    # classes 0, 1 and free = 2. GT [0, 1, free], prediction [0, 0, free]
    acc = SemanticIoU(3, free_index=2, class_names=("a", "b", "free"))
    acc.update(np.array([0, 0, 2]), np.array([0, 1, 2]))
    r = acc.compute()
    # class a: TP 1 (voxel 0), FP 1 (voxel 1), FN 0 -> 1/2 ; class b: TP 0, FN 1 -> 0
    assert r["per_class_iou"]["a"] == [50.0]
    assert r["per_class_iou"]["b"] == [0.0]
    assert r["miou"] == [25.0]
    assert r["miou_present"] == [25.0]
    # occupied vs free: both voxels 0 and 1 are occupied in GT and prediction
    assert r["iou"] == [100.0]
    assert "free" not in r["per_class_iou"]


def test_empty_class_rule_occworld():
    # classes 0, 1, 2 and free = 3; GT has only class 0 (and free); class 1 is predicted once
    acc = SemanticIoU(4, free_index=3, class_names=("a", "b", "c", "free"))
    acc.update(torch.tensor([0, 1, 3, 3], dtype=torch.uint8), torch.tensor([0, 0, 3, 3], dtype=torch.uint8))
    r = acc.compute()
    assert r["per_class_iou"]["a"] == [50.0]  # TP 1, FN 1
    # OccWorld's multi_step_MeanIou: total_seen == 0 -> IoU 1, false positives notwithstanding
    assert r["per_class_iou"]["b"] == [100.0]
    assert r["per_class_iou"]["c"] == [100.0]  # no GT, no prediction
    assert r["miou"][0] == pytest.approx((50 + 100 + 100) / 3)
    assert r["miou_present"] == [50.0]
    assert r["class_present"] == {"a": [True], "b": [False], "c": [False]}
    assert r["absent_class_fp"] == {"a": [0], "b": [1], "c": [0]}
    assert r["iou"] == [100.0]


def test_occupied_vs_free_iou_by_hand():
    acc = SemanticIoU(3, free_index=2)
    # GT occupied at voxels 0, 1; predicted occupied at voxels 0, 2 -> TP 1, FN 1, FP 1 -> 1/3
    acc.update(np.array([1, 2, 0, 2]), np.array([0, 1, 2, 2]))
    r = acc.compute()
    assert r["iou"][0] == pytest.approx(100 / 3)
    # per class: 0: TP 0 (GT v0, pred v2) -> FP 1 FN 1 -> 0 ; 1: pred v0, GT v1 -> 0
    assert r["miou"] == [0.0]


def test_no_occupied_gt_scores_one():
    acc = SemanticIoU(3, free_index=2)
    acc.update(np.array([2, 2]), np.array([2, 2]))
    assert acc.compute()["iou"] == [100.0]


def test_mask_restricts_voxels():
    acc = SemanticIoU(3, free_index=2)
    acc.update(np.array([0, 0, 1]), np.array([0, 1, 1]), mask=np.array([1, 0, 1], dtype=np.uint8))
    r = acc.compute()
    assert r["miou"] == [100.0] and r["voxels"] == [2]


def _independent_iou(pred: np.ndarray, gt: np.ndarray, c: int) -> float:
    inter = np.sum((pred == c) & (gt == c))
    union = np.sum((pred == c) | (gt == c))
    return 1.0 if np.sum(gt == c) == 0 else inter / union


def test_matches_independent_formula_and_streaming_equals_one_shot():
    rng = np.random.default_rng(0)
    C, free, F = 6, 5, 3
    pred = rng.integers(0, C, size=(7, F, 5, 4, 3)).astype(np.uint8)
    gt = rng.integers(0, C, size=(7, F, 5, 4, 3)).astype(np.uint8)
    gt[gt == 3] = 4  # class 3 absent from GT at every step
    one = SemanticIoU(C, free, steps=F)
    one.update_steps(pred, gt)
    stream = SemanticIoU(C, free, steps=F)
    for b in range(7):  # window by window, and split one window in two halves
        for t in range(F):
            stream.update(pred[b, t, :2], gt[b, t, :2], t)
            stream.update(torch.from_numpy(pred[b, t, 2:]), torch.from_numpy(gt[b, t, 2:]), t)
    assert torch.equal(one.confusion, stream.confusion)
    assert one.compute() == stream.compute()
    r = one.compute()
    for t in range(F):
        ious = [_independent_iou(pred[:, t], gt[:, t], c) for c in range(C) if c != free]
        assert r["miou"][t] == pytest.approx(100 * np.mean(ious))
        present = [_independent_iou(pred[:, t], gt[:, t], c) for c in range(C) if c != free and c != 3]
        assert r["miou_present"][t] == pytest.approx(100 * np.mean(present))
        po, go = pred[:, t] != free, gt[:, t] != free
        assert r["iou"][t] == pytest.approx(100 * np.sum(po & go) / np.sum(po | go))
    # merge_ of two halves equals the whole (what all_reduce does across ranks)
    a, b = SemanticIoU(C, free, steps=F), SemanticIoU(C, free, steps=F)
    a.update_steps(pred[:3], gt[:3])
    b.update_steps(pred[3:], gt[3:])
    assert torch.equal(a.merge_(b).confusion, one.confusion)


def test_bad_labels_raise():
    acc = SemanticIoU(3, free_index=2)
    with pytest.raises(ValueError, match="labels must lie"):
        acc.update(np.array([0, 3]), np.array([0, 1]))
    with pytest.raises(ValueError, match="shape"):
        acc.update(np.array([0, 1]), np.array([0, 1, 1]))
    with pytest.raises(ValueError, match="step"):
        acc.update(np.array([0]), np.array([0]), step=1)


def test_codebook_usage_by_hand():
    cu = CodebookUsage(codebook_size=4, num_scales=2)
    cu.update([torch.tensor([[3]]), torch.tensor([[0, 1], [1, 1]])])
    cu.update([torch.tensor([[3]]), torch.tensor([[2, 1], [0, 1]])])
    r = cu.compute()
    # scale 0: code 3 only; scale 1: counts [2, 5, 1, 0]
    assert r["usage"] == [0.25, 0.75]
    assert r["perplexity"][0] == pytest.approx(1.0)
    p = np.array([2, 5, 1]) / 8
    assert r["perplexity"][1] == pytest.approx(math.exp(-(p * np.log(p)).sum()))
    assert r["codes_used_all"] == 4 and r["usage_all"] == 1.0
    assert r["tokens"] == [2, 8]
    with pytest.raises(ValueError, match="outside"):
        cu.update([torch.tensor([4]), torch.tensor([0])])
