"""Long-term generation (DESIGN 4): per-step metrics over rollouts far beyond the training window.

A rollout of ``horizon`` frames is generated in chunks of ``chunk`` frames: each chunk is one
``predictor.predict`` call on a sub-window whose history is the last H frames so far (GT history
first, generated frames afterwards) and whose poses are the long window's own (a pose-conditioned
predictor sees the GT ego motion, as in a pose-controlled rollout; others ignore it).

Reported per future step (one accumulator per step over the whole split): ``miou`` / ``iou`` /
``miou_present`` against GT, and the repetition / collapse measures:

- ``consecutive_iou`` / ``consecutive_miou``: IoU between generated frame t and frame t-1 (the
  last history frame for t = 0), beside ``gt_consecutive_iou`` / ``gt_consecutive_miou`` for the GT
  sequence: a generator whose consecutive IoU runs far above the GT's is freezing the scene;
- ``identical_fraction``: the fraction of windows whose frame t equals frame t-1 voxel for voxel
  (a collapsed rollout repeats itself exactly), and ``gt_identical_fraction`` for reference.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch.utils.data import Dataset

from occtens.eval.forecast import check_occ, forecast_report
from occtens.eval.loop import EvalConfig, count_all, iterate_batches
from occtens.eval.metrics import CountAccumulator, SemanticIoU
from occtens.eval.predictors import window_sizes
from occtens.eval.warp import se2_from_poses, traj_from_se2
from occtens.grid import GridSpec

__all__ = ["sub_window", "rollout", "evaluate_longterm"]


def sub_window(batch: dict[str, Any], history_BH: torch.Tensor, start: int, H: int, F: int, free_index: int) -> dict[str, Any]:
    """A batch of H + F frames starting at frame ``start`` of ``batch``, history replaced by ``history_BH``.

    The future labels are free (hidden) and ``traj`` is recomputed from the poses in the new last
    history frame. Agents and masks are not carried.
    """
    e2g = torch.as_tensor(batch["ego2global"], dtype=torch.float64)[:, start : start + H + F]
    labels_shape = (history_BH.shape[0], H + F, *history_BH.shape[2:])
    labels = torch.full(labels_shape, free_index, dtype=torch.uint8)
    labels[:, :H] = history_BH
    rel = torch.as_tensor(batch["rel_motion"])[:, start : start + H + F].clone()
    rel_valid = torch.as_tensor(batch["rel_motion_valid"])[:, start : start + H + F].clone()
    traj = traj_from_se2(se2_from_poses(e2g[:, H - 1 : H], e2g[:, H:]))
    return {
        "labels": labels,
        "rel_motion": rel,
        "rel_motion_valid": rel_valid,
        "traj": traj,
        "traj_valid": torch.ones(traj.shape[:2], dtype=torch.bool),
        "ego2global": e2g,
        "agents": [None] * labels.shape[0],
        "scene": batch.get("scene"),
        "tokens": batch.get("tokens"),
        "start": batch.get("start"),
        "history": H,
        "future": F,
    }


def rollout(predictor: Any, batch: dict[str, Any], grid: GridSpec, chunk: int) -> torch.Tensor:
    """Generate every future frame of ``batch`` in chunks: (B, F_total, X, Y, Z) uint8."""
    H, F_total = window_sizes(batch)
    if chunk < 1:
        raise ValueError(f"rollout: chunk must be >= 1, got {chunk}")
    frames = torch.as_tensor(batch["labels"])[:, :H].clone()  # (B, H, ...) growing with generated frames
    name = getattr(predictor, "name", type(predictor).__name__)
    done = 0
    while done < F_total:
        c = min(chunk, F_total - done)
        sub = sub_window(batch, frames[:, -H:], done, H, c, grid.free_index)
        occ = check_occ(predictor.predict(sub)["occ"], frames.shape[0], c, grid, name).to("cpu")
        frames = torch.cat([frames, occ.to(torch.uint8)], dim=1)
        done += c
    return frames[:, H:]


@torch.no_grad()
def evaluate_longterm(
    predictor: Any,
    dataset: Dataset,
    grid: GridSpec,
    cfg: EvalConfig,
    chunk: int | None = None,
    collate_fn: Callable | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Roll out ``cfg.future`` frames (e.g. 20 = 10 s) per window in chunks; see module docstring."""
    cfg.validate()
    H, F = cfg.history, cfg.future
    chunk = chunk or min(F, 6)
    C, free = grid.num_classes, grid.free_index
    vs_gt = SemanticIoU(C, free, F, grid.class_names)
    consec = SemanticIoU(C, free, F, grid.class_names)
    gt_consec = SemanticIoU(C, free, F, grid.class_names)
    ident = CountAccumulator({"gen": (F,), "gt": (F,)})
    n = 0
    for batch in iterate_batches(dataset, cfg.batch_size, cfg.num_workers, collate_fn, progress, "longterm"):
        labels = torch.as_tensor(batch["labels"])
        gen = rollout(predictor, batch, grid, chunk)  # (B, F, ...)
        gt = labels[:, H:]
        prev_gen = torch.cat([labels[:, H - 1 : H], gen[:, :-1]], dim=1)
        prev_gt = labels[:, H - 1 : -1]
        vs_gt.update_steps(gen, gt)
        consec.update_steps(gen, prev_gen)
        gt_consec.update_steps(gt, prev_gt)
        ident.add("gen", (gen == prev_gen).flatten(2).all(-1).sum(0))
        ident.add("gt", (gt == prev_gt).flatten(2).all(-1).sum(0))
        n += labels.shape[0]
    for a in (vs_gt, consec, gt_consec, ident):
        a.all_reduce()
    total = count_all(n)
    rep = forecast_report(vs_gt, cfg, total, {"predictor": getattr(predictor, "name", type(predictor).__name__),
                                              "chunk": chunk})
    rc, rg = consec.compute(), gt_consec.compute()
    rep.update({
        "consecutive_iou": rc["iou"],
        "consecutive_miou": rc["miou_present"],
        "gt_consecutive_iou": rg["iou"],
        "gt_consecutive_miou": rg["miou_present"],
        "identical_fraction": [int(v) / max(total, 1) for v in ident["gen"].tolist()],
        "gt_identical_fraction": [int(v) / max(total, 1) for v in ident["gt"].tolist()],
    })
    return rep
