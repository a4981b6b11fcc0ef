"""Tokenizer reconstruction evaluation (docs/evaluation.md): mIoU / IoU of decode(encode(x)) and codebook usage.

:func:`evaluate_recon` streams a split's frames through encode -> indices_to_fhat -> decode_labels
and accumulates integer confusion counts (:class:`occtens.eval.metrics.SemanticIoU`, one step)
and per-scale code counts (:class:`CodebookUsage`); under torchrun each rank takes every
world-th frame and the sums are all-reduced, so the numbers do not depend on the world size.
``occtens eval recon`` (occtens/eval/cli.py) is the thin CLI over it.
"""

from __future__ import annotations

import time
from typing import Any

import torch
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from occtens.data.windows import collate_frames
from occtens.distributed import ShardSampler, rank_world
from occtens.eval.metrics import CodebookUsage, SemanticIoU

__all__ = ["evaluate_recon"]


@torch.no_grad()
def evaluate_recon(model, frames, batch_size: int = 1, num_workers: int = 0, device: str | torch.device = "cpu",
                   camera_mask: bool = False, max_frames: int | None = None, progress: bool = False) -> dict[str, Any]:
    """Reconstruction metrics of ``model`` (a SceneTokenizer) over ``frames`` (an OccFrames dataset).

    Returns ``miou``, ``miou_present``, ``iou`` (percent, floats), ``per_class_iou`` {name: percent},
    ``class_present`` {name: bool}, ``classes_present`` / ``classes_absent`` (the names, in class
    order), ``gt_voxels`` / ``pred_voxels`` {name: voxels of the class in the ground truth / in
    the reconstruction}, ``absent_class_fp`` {name: voxels predicted as a class the ground truth
    does not hold}, ``codebook_usage`` (per-scale usage fraction, perplexity, codes used),
    ``num_frames``, ``seconds``. A class absent from the frames scores 100 in ``per_class_iou``
    and ``miou`` (the metric's convention); ``miou_present`` leaves them out.
    ``camera_mask`` counts only voxels with ``mask_camera`` = 1 (the dataset must load masks).
    ``max_frames`` evaluates the first N frames (a quick look; the full split is the number).
    """
    n = len(frames)
    if max_frames is not None:
        n = min(n, int(max_frames))
    if n == 0:
        raise ValueError("evaluate_recon: no frames to evaluate (empty split?)")
    rank, world = rank_world()
    mine = list(ShardSampler(n, world, rank))
    grid = model.cfg.grid_spec()
    iou = SemanticIoU(grid.num_classes, grid.free_index, steps=1, class_names=grid.class_names)
    usage = CodebookUsage(model.cfg.codebook_size, len(model.cfg.scales))
    loader = DataLoader(Subset(frames, mine), batch_size=batch_size, shuffle=False, num_workers=num_workers,
                        collate_fn=collate_frames)
    model = model.to(device).eval()
    t0 = time.perf_counter()
    it = loader
    if progress and rank == 0:
        it = tqdm(loader, desc="recon", unit="batch")
    for batch in it:
        labels = batch["labels"].to(device)
        idx = model.encode(labels)
        pred = model.decode_labels(model.indices_to_fhat(idx))
        mask = None
        if camera_mask:
            if "mask_camera" not in batch:
                raise ValueError("evaluate_recon: camera_mask needs frames loaded with load_masks=True")
            mask = batch["mask_camera"]
        iou.update(pred.cpu(), labels.cpu(), step=0, mask=mask)
        usage.update([i.cpu() for i in idx])
    iou.all_reduce()
    usage.all_reduce()
    return _recon_report(iou, usage, grid, n, camera_mask, time.perf_counter() - t0)


def _recon_report(iou: SemanticIoU, usage: CodebookUsage, grid: Any, num_frames: int, camera_mask: bool,
                  seconds: float) -> dict[str, Any]:
    """The report of :func:`evaluate_recon` from its all-reduced counts."""
    res = iou.compute()
    tp, fp, _ = iou.tp_fp_fn()
    return {
        "miou": res["miou"][0],
        "miou_present": res["miou_present"][0],
        "iou": res["iou"][0],
        "per_class_iou": {k: v[0] for k, v in res["per_class_iou"].items()},
        "class_present": {k: v[0] for k, v in res["class_present"].items()},
        "classes_present": [k for k, v in res["class_present"].items() if v[0]],
        "classes_absent": [k for k, v in res["class_present"].items() if not v[0]],
        "gt_voxels": {k: v[0] for k, v in res["gt_voxels"].items()},
        "absent_class_fp": {k: v[0] for k, v in res["absent_class_fp"].items()},
        "pred_voxels": {name: int(tp[0, c] + fp[0, c]) for c, name in enumerate(grid.class_names)
                        if c != grid.free_index},
        "codebook_usage": usage.compute(),
        "num_frames": num_frames,
        "voxels": res["voxels"][0],
        "camera_mask": bool(camera_mask),
        "seconds": seconds,
    }
