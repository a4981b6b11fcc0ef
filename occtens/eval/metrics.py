"""Streaming metric accumulators: integer sums over the whole split, all-reduced across ranks.

Why sums and not means: the literature's occupancy numbers (OccWorld, OccSora, DOME, OccTENS) sum
TP / FP / FN over every voxel of every window of the split *per future step*, then take the IoU
per class, then the mean over classes. A mean of per-batch IoUs is a different (and batch-size
dependent) number. Every accumulator here keeps int64 counts only, so a 2-process run reduces to
exactly the same integers as a 1-process run.

:class:`SemanticIoU` keeps a full (steps, C, C) confusion matrix (rows = ground truth, columns =
prediction); per-class TP/FP/FN and the occupied-vs-free counts are derived from it.

The empty-class rule (``occworld`` protocol): OccWorld's ``multi_step_MeanIou`` scores a class
whose ground-truth count at a step is zero as IoU = 1, *whatever the prediction did* (it tests
``total_seen == 0`` before looking at the false positives). So with zero GT voxels and zero
predictions the IoU is 1, and with zero GT voxels and some false positives it is *also* 1: the
false positives of an absent class are not charged to that class (they still cost the true
classes of those voxels a false negative). We keep that rule for ``miou`` so numbers agree with
the literature, and report beside it ``miou_present`` (the mean over classes with at least one GT
voxel at that step) plus the false-positive voxel counts of the absent classes, so a dataset that
lacks classes cannot flatter a model unnoticed.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from occtens.distributed import all_reduce_sum

__all__ = [
    "SemanticIoU",
    "CodebookUsage",
    "CountAccumulator",
    "to_long_tensor",
]


def to_long_tensor(x: Any) -> torch.Tensor:
    """torch or numpy, any integer dtype -> a flat-able int64 CPU tensor (no copy when already int64)."""
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x)
    return x.detach().to(device="cpu", dtype=torch.int64)


def _as_numpy(x: Any) -> np.ndarray:
    """torch (any device) or numpy -> numpy array in its own dtype (zero-copy for CPU tensors)."""
    if isinstance(x, torch.Tensor):
        x = x.detach()
        if x.dtype == torch.bool:
            x = x.to(torch.uint8)
        return x.cpu().numpy()
    return np.asarray(x)


class SemanticIoU:
    """Confusion-matrix accumulator for semantic occupancy, one matrix per future step (contract 9).

    ``update(pred, gt, step, mask)`` adds every voxel of ``pred`` / ``gt`` (any equal shapes,
    torch or numpy); ``mask`` (same shape, nonzero = counted) restricts the voxels, e.g. to
    ``mask_camera``. Labels must lie in ``[0, num_classes)``; anything else raises ValueError.
    """

    def __init__(self, num_classes: int, free_index: int, steps: int = 1, class_names: Sequence[str] | None = None):
        if num_classes < 2:
            raise ValueError(f"SemanticIoU: num_classes must be >= 2, got {num_classes}")
        if not 0 <= free_index < num_classes:
            raise ValueError(f"SemanticIoU: free_index {free_index} not in [0, {num_classes})")
        if steps < 1:
            raise ValueError(f"SemanticIoU: steps must be >= 1, got {steps}")
        if class_names is not None and len(class_names) != num_classes:
            raise ValueError(f"SemanticIoU: {len(class_names)} class names for {num_classes} classes")
        self.num_classes = int(num_classes)
        self.free_index = int(free_index)
        self.steps = int(steps)
        self.class_names = tuple(class_names) if class_names is not None else tuple(str(c) for c in range(num_classes))
        self.confusion = torch.zeros(self.steps, self.num_classes, self.num_classes, dtype=torch.int64)

    def reset(self) -> None:
        self.confusion.zero_()

    # ------------------------------------------------------------------ accumulation
    def update(self, pred: Any, gt: Any, step: int = 0, mask: Any = None) -> None:
        if not 0 <= step < self.steps:
            raise ValueError(f"SemanticIoU.update: step {step} not in [0, {self.steps})")
        p = _as_numpy(pred)
        g = _as_numpy(gt)
        if p.shape != g.shape:
            raise ValueError(f"SemanticIoU.update: pred shape {tuple(p.shape)} != gt shape {tuple(g.shape)}")
        if not (np.issubdtype(p.dtype, np.integer) and np.issubdtype(g.dtype, np.integer)):
            raise ValueError(f"SemanticIoU.update: labels must be integer arrays, got {p.dtype} / {g.dtype}")
        p = p.reshape(-1)
        g = g.reshape(-1)
        if mask is not None:
            m = _as_numpy(mask)
            if m.size != g.size:
                raise ValueError(f"SemanticIoU.update: mask has {m.size} elements, labels {g.size}")
            m = m.reshape(-1).astype(bool, copy=False)
            p = p[m]
            g = g[m]
        if p.size == 0:
            return
        c = self.num_classes
        lo = min(int(p.min()), int(g.min()))
        hi = max(int(p.max()), int(g.max()))
        if lo < 0 or hi >= c:
            raise ValueError(f"SemanticIoU.update: labels must lie in [0, {c}), found values in [{lo}, {hi}]")
        # the pair index g * C + p in the narrowest integer type that holds C * C (int16 for the
        # 18 Occ3D classes): this is memory bound. numpy on purpose: single-threaded, so it never
        # stalls on OpenMP thread wake-ups when the machine's other cores are busy (torch with 2
        # threads on a loaded 2-core box was ~30x slower than with 1 here)
        dt = np.int16 if c * c < 2**15 else np.int32 if c * c < 2**31 else np.int64
        pair = g.astype(dt) * dt(c) + p.astype(dt)
        self.confusion[step] += torch.from_numpy(np.bincount(pair, minlength=c * c).reshape(c, c).astype(np.int64))

    def update_steps(self, pred_BF: Any, gt_BF: Any, mask_BF: Any = None) -> None:
        """Add a batch of forecasts: axis 1 is the future step (B, F, ...)."""
        f = pred_BF.shape[1]
        if f != self.steps:
            raise ValueError(f"SemanticIoU.update_steps: {f} future steps, accumulator has {self.steps}")
        for t in range(f):
            self.update(pred_BF[:, t], gt_BF[:, t], t, None if mask_BF is None else mask_BF[:, t])

    def all_reduce(self) -> "SemanticIoU":
        all_reduce_sum(self.confusion)
        return self

    def merge_(self, other: "SemanticIoU") -> "SemanticIoU":
        """Add another accumulator's counts (what all_reduce does across ranks, in one process)."""
        if other.confusion.shape != self.confusion.shape:
            raise ValueError("SemanticIoU.merge_: accumulators of different shapes")
        self.confusion += other.confusion
        return self

    # ------------------------------------------------------------------ derived counts
    def tp_fp_fn(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(steps, C) int64 each."""
        conf = self.confusion
        tp = torch.diagonal(conf, dim1=1, dim2=2)
        fp = conf.sum(dim=1) - tp  # predicted c, GT not c
        fn = conf.sum(dim=2) - tp  # GT c, predicted not c
        return tp.clone(), fp, fn

    def occupancy_tp_fp_fn(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(steps,) int64 each: occupied (class != free) vs free."""
        occ = torch.ones(self.num_classes, dtype=torch.bool)
        occ[self.free_index] = False
        conf = self.confusion
        tp = conf[:, occ][:, :, occ].sum(dim=(1, 2))
        fp = conf[:, ~occ][:, :, occ].sum(dim=(1, 2))
        fn = conf[:, occ][:, :, ~occ].sum(dim=(1, 2))
        return tp, fp, fn

    # ------------------------------------------------------------------ results
    def compute(self, classes: Sequence[int] | None = None) -> dict[str, Any]:
        """Per-step IoUs in percent. ``classes`` = the classes averaged (default: all but free).

        Returns ``miou``, ``miou_present``, ``iou`` (occupied vs free), lists of one value per step;
        ``per_class_iou`` {name: [per step]}; ``class_present`` {name: [bool per step]};
        ``gt_voxels`` / ``absent_class_fp`` {name: [int per step]}.
        """
        if classes is None:
            classes = [c for c in range(self.num_classes) if c != self.free_index]
        classes = [int(c) for c in classes]
        tp, fp, fn = self.tp_fp_fn()
        gt_count = tp + fn
        union = tp + fp + fn
        iou_SC = torch.where(gt_count > 0, tp.double() / union.clamp(min=1).double(), torch.ones((), dtype=torch.float64))
        sel = iou_SC[:, classes]
        present = gt_count[:, classes] > 0
        miou = (sel.mean(dim=1) * 100).tolist()
        miou_present = []
        for s in range(self.steps):
            if present[s].any():
                miou_present.append(float(sel[s][present[s]].mean() * 100))
            else:
                miou_present.append(float("nan"))
        otp, ofp, ofn = self.occupancy_tp_fp_fn()
        o_union = otp + ofp + ofn
        iou = torch.where(otp + ofn > 0, otp.double() / o_union.clamp(min=1).double(), torch.ones((), dtype=torch.float64))
        names = self.class_names
        return {
            "miou": [float(v) for v in miou],
            "miou_present": miou_present,
            "iou": [float(v) for v in (iou * 100).tolist()],
            "per_class_iou": {names[c]: [float(v) for v in (iou_SC[:, c] * 100).tolist()] for c in classes},
            "class_present": {names[c]: [bool(v) for v in (gt_count[:, c] > 0).tolist()] for c in classes},
            "gt_voxels": {names[c]: [int(v) for v in gt_count[:, c].tolist()] for c in classes},
            "absent_class_fp": {
                names[c]: [int(fp[s, c]) if gt_count[s, c] == 0 else 0 for s in range(self.steps)] for c in classes
            },
            "voxels": [int(v) for v in self.confusion.sum(dim=(1, 2)).tolist()],
        }


class CountAccumulator:
    """Named int64/float64 sums, all-reduced together (planning L2 sums, collision counts, ...).

    Float sums are reduced in float64; L2 sums from different rank splits may differ in the last
    bits from a single-process run, while every count is exact.
    """

    def __init__(self, shapes: dict[str, tuple[int, ...]], dtype: torch.dtype = torch.int64):
        self.dtype = dtype
        self.values = {k: torch.zeros(s, dtype=dtype) for k, s in shapes.items()}

    def add(self, name: str, value: Any) -> None:
        v = value if isinstance(value, torch.Tensor) else torch.as_tensor(value)
        self.values[name] += v.to(self.dtype)

    def all_reduce(self) -> "CountAccumulator":
        for k in sorted(self.values):  # same order on every rank
            all_reduce_sum(self.values[k])
        return self

    def __getitem__(self, name: str) -> torch.Tensor:
        return self.values[name]


class CodebookUsage:
    """Counts of each code per scale of a multi-scale VQ (tokenizer reconstruction eval).

    ``update(idx_list)`` takes the tokenizer's ``encode`` output (one long tensor per scale, any
    shape); ``compute()`` gives per scale the fraction of the codebook used at least once and the
    perplexity exp(H(p)) of the code histogram (V = every code equally used), plus the same over all
    scales pooled.
    """

    def __init__(self, codebook_size: int, num_scales: int):
        if codebook_size < 1 or num_scales < 1:
            raise ValueError("CodebookUsage: codebook_size and num_scales must be >= 1")
        self.codebook_size = int(codebook_size)
        self.num_scales = int(num_scales)
        self.counts = torch.zeros(self.num_scales, self.codebook_size, dtype=torch.int64)

    def reset(self) -> None:
        self.counts.zero_()

    def update(self, idx_list: Sequence[Any]) -> None:
        if len(idx_list) != self.num_scales:
            raise ValueError(f"CodebookUsage.update: {len(idx_list)} scales, expected {self.num_scales}")
        for k, idx in enumerate(idx_list):
            i = to_long_tensor(idx).reshape(-1)
            if i.numel() == 0:
                continue
            if int(i.min()) < 0 or int(i.max()) >= self.codebook_size:
                raise ValueError(
                    f"CodebookUsage.update: scale {k} has codes outside [0, {self.codebook_size}): "
                    f"[{int(i.min())}, {int(i.max())}]"
                )
            self.counts[k] += torch.bincount(i, minlength=self.codebook_size)

    def all_reduce(self) -> "CodebookUsage":
        all_reduce_sum(self.counts)
        return self

    @staticmethod
    def _stats(counts: torch.Tensor) -> tuple[float, float, int]:
        total = int(counts.sum())
        used = int((counts > 0).sum())
        if total == 0:
            return 0.0, 0.0, 0
        p = counts.double() / total
        nz = p[p > 0]
        perplexity = float(torch.exp(-(nz * nz.log()).sum()))
        return used / counts.numel(), perplexity, used

    def compute(self) -> dict[str, Any]:
        per = [self._stats(self.counts[k]) for k in range(self.num_scales)]
        pooled = self._stats(self.counts.sum(dim=0))
        return {
            "usage": [u for u, _, _ in per],
            "perplexity": [p for _, p, _ in per],
            "codes_used": [n for _, _, n in per],
            "usage_all": pooled[0],
            "perplexity_all": pooled[1],
            "codes_used_all": pooled[2],
            "codebook_size": self.codebook_size,
            "tokens": [int(v) for v in self.counts.sum(dim=1).tolist()],
        }
