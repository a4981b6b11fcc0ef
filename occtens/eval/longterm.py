"""Long-term generation (docs/evaluation.md): per-step metrics over rollouts far beyond the training window.

A rollout of ``horizon`` frames is generated in chunks of ``chunk`` frames: each chunk is one
``predictor.predict`` call on a sub-window whose history is the last H frames so far (GT history
first, generated frames afterwards). The poses follow the rule of every evaluation
(:mod:`occtens.eval.batch`): a ``"ground-truth"`` predictor's sub-windows carry the GT poses,
future included; a ``"predicted"`` one's carry history poses only, and those of generated frames
are its own, composed from the ``motion`` it returned (standing still, ``rel_motion_valid``
False, when it returns none). Frame tokens and agents are not carried: a later chunk's history is
generated, not the GT frames the tokens name.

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

from occtens.eval.baselines import poses_from_motion
from occtens.eval.batch import hide_future, pose_kind, window_sizes
from occtens.eval.forecast import check_occ, forecast_report
from occtens.eval.loop import EvalConfig, count_all, iterate_batches
from occtens.eval.metrics import CountAccumulator, SemanticIoU
from occtens.data.warp import se2_from_poses, traj_from_se2
from occtens.grid import GridSpec

__all__ = ["sub_window", "rollout", "evaluate_longterm"]


def sub_window(history_BH: torch.Tensor, ego2global_BT: torch.Tensor, rel_motion_BT: torch.Tensor,
               rel_valid_BT: torch.Tensor, future: int, scene: Any = None, start: Any = None) -> dict[str, Any]:
    """A predictor's batch of H history frames (``history_BH``) and ``future`` frames to generate.

    The poses hold the H history frames, or H + ``future`` frames when the future poses are given
    (then ``traj`` is derived from them, in the last history frame's ego frame).
    """
    H = history_BH.shape[1]
    e2g = ego2global_BT.to(torch.float64)
    sub: dict[str, Any] = {"labels": history_BH, "ego2global": e2g, "rel_motion": rel_motion_BT,
                           "rel_motion_valid": rel_valid_BT, "history": H, "future": int(future)}
    if e2g.shape[1] == H + future:
        traj = traj_from_se2(se2_from_poses(e2g[:, H - 1 : H], e2g[:, H:]))
        sub.update({"traj": traj, "traj_valid": torch.ones(traj.shape[:2], dtype=torch.bool)})
    if scene is not None:
        sub["scene"] = scene
    if start is not None:
        sub["start"] = start
    return sub


def _planar_4x4(T_BF33: torch.Tensor) -> torch.Tensor:
    """(B, F, 3, 3) SE(2) -> (B, F, 4, 4) planar transforms (as ``data.poses.motion_to_matrix``)."""
    out = torch.eye(4, dtype=torch.float64).expand(*T_BF33.shape[:2], 4, 4).clone()
    out[..., :2, :2] = T_BF33[..., :2, :2]
    out[..., :2, 3] = T_BF33[..., :2, 2]
    return out


def _own_motion(out: dict[str, Any], B: int, F: int, name: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The predictor's ``motion`` output ((B, F, 3), valid) or standing still (zeros, not valid)."""
    if "motion" not in out:
        return torch.zeros(B, F, 3, dtype=torch.float64), torch.zeros(B, F, dtype=torch.bool)
    m = torch.as_tensor(out["motion"]).to("cpu", torch.float64)
    if tuple(m.shape) != (B, F, 3) or not bool(torch.isfinite(m).all()):
        raise ValueError(f"predictor {name!r} returned motion of shape {tuple(m.shape)} (finite: "
                         f"{bool(torch.isfinite(m).all())}), expected finite {(B, F, 3)}")
    return m, torch.ones(B, F, dtype=torch.bool)


def rollout(predictor: Any, batch: dict[str, Any], grid: GridSpec, chunk: int) -> torch.Tensor:
    """Generate every future frame of ``batch`` in chunks: (B, F_total, X, Y, Z) uint8."""
    H, F_total = window_sizes(batch)
    if chunk < 1:
        raise ValueError(f"rollout: chunk must be >= 1, got {chunk}")
    gt_poses = pose_kind(predictor) == "ground-truth"
    gt_e2g = torch.as_tensor(batch["ego2global"], dtype=torch.float64)
    gt_rel = torch.as_tensor(batch["rel_motion"], dtype=torch.float64)
    gt_valid = torch.as_tensor(batch["rel_motion_valid"], dtype=torch.bool)
    frames = torch.as_tensor(batch["labels"])[:, :H].clone()  # (B, H, ...) growing with generated frames
    # the pose track of the frames so far: GT history, then the rollout's own poses
    e2g, rel, valid = gt_e2g[:, :H], gt_rel[:, :H], gt_valid[:, :H]
    name = getattr(predictor, "name", type(predictor).__name__)
    B = frames.shape[0]
    done = 0
    while done < F_total:
        c = min(chunk, F_total - done)
        fut = slice(H + done, H + done + c)
        poses = [e2g[:, -H:], rel[:, -H:], valid[:, -H:]]
        if gt_poses:
            poses = [torch.cat([p, g[:, fut]], dim=1) for p, g in zip(poses, (gt_e2g, gt_rel, gt_valid))]
        start = batch["start"] + done if "start" in batch else None
        sub = sub_window(frames[:, -H:], *poses, c, batch.get("scene"), start)
        out = predictor.predict(hide_future(sub, keep_future_poses=gt_poses))
        occ = check_occ(out["occ"], B, c, grid, name).to("cpu")
        frames = torch.cat([frames, occ.to(torch.uint8)], dim=1)
        if gt_poses:
            step_e2g, step_rel, step_valid = gt_e2g[:, fut], gt_rel[:, fut], gt_valid[:, fut]
        else:
            step_rel, step_valid = _own_motion(out, B, c, name)
            step_e2g = e2g[:, -1:] @ _planar_4x4(poses_from_motion(step_rel))
        e2g, rel, valid = torch.cat([e2g, step_e2g], 1), torch.cat([rel, step_rel], 1), torch.cat([valid, step_valid], 1)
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
                                              "poses": pose_kind(predictor), "chunk": chunk})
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
