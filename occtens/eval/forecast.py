"""4D occupancy forecasting evaluation (docs/evaluation.md): the OccWorld protocol and its variants.

``evaluate_forecast`` runs a predictor over a window set, accumulates one confusion matrix per
future step over the whole split (this rank's share, then all-reduced) and returns the report
dict that ``occtens eval forecast`` writes as JSON.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

import torch
from torch.utils.data import Dataset

from occtens.data.forecast_file import save_forecast
from occtens.distributed import all_reduce_sum
from occtens.eval.batch import pose_kind, predictor_view, window_sizes
from occtens.eval.bootstrap import DEFAULT_RESAMPLES, bootstrap_ci
from occtens.eval.loop import EvalConfig, all_scene_names, count_all, iterate_batches, report_header, scene_groups
from occtens.eval.metrics import SemanticIoU
from occtens.eval.predictors import Predictor
from occtens.grid import GridSpec
from occtens.io import safe_component

__all__ = ["EMPTY_CLASS_RULE", "evaluate_forecast", "forecast_report", "check_occ", "ExampleSaver",
           "scene_statistics"]

EMPTY_CLASS_RULE = (
    "occworld: a class with no ground-truth voxels at a step scores IoU 100 in 'miou' (as OccWorld's "
    "multi_step_MeanIou), even if it was predicted; 'miou_present' averages only the classes with GT "
    "voxels; 'absent_class_fp' counts the predicted voxels of absent classes"
)


def check_occ(occ: Any, B: int, F: int, grid: GridSpec, who: str) -> torch.Tensor:
    occ = torch.as_tensor(occ)
    want = (B, F, *grid.shape)
    if tuple(occ.shape) != want:
        raise ValueError(f"predictor {who!r} returned occ of shape {tuple(occ.shape)}, expected {want}")
    return occ


def _mean(vals: list[float]) -> float | None:
    vals = [v for v in vals if v is not None and not math.isnan(v)]
    return float(sum(vals) / len(vals)) if vals else None


def scene_statistics(names: list[str], windows: torch.Tensor, conf_SFCC: torch.Tensor, free_index: int,
                     class_names: tuple[str, ...]) -> dict[str, Any]:
    """The report's ``"per_scene"`` block (occtens.eval.bootstrap): per scene, future step and
    averaged class the intersection (TP), union (TP + FP + FN) and GT (TP + FN) voxel counts, and
    the same for occupied vs free, from each scene's (F, C, C) confusion matrices."""
    conf = conf_SFCC.to(torch.int64)
    C = conf.shape[-1]
    classes = [c for c in range(C) if c != free_index]
    tp = torch.diagonal(conf, dim1=-2, dim2=-1)
    gt, pred = conf.sum(-1), conf.sum(-2)  # rows = ground truth, columns = prediction
    occ = torch.ones(C, dtype=torch.bool)
    occ[free_index] = False
    o_tp = conf[:, :, occ][:, :, :, occ].sum((-2, -1))
    o_gt, o_pred = conf[:, :, occ].sum((-2, -1)), conf[:, :, :, occ].sum((-2, -1))
    return {
        "scenes": list(names),
        "windows": [int(v) for v in windows.tolist()],
        "classes": [class_names[c] for c in classes],
        "intersection": tp[..., classes].tolist(),
        "union": (gt + pred - tp)[..., classes].tolist(),
        "gt": gt[..., classes].tolist(),
        "occ_intersection": o_tp.tolist(),
        "occ_union": (o_gt + o_pred - o_tp).tolist(),
        "occ_gt": o_gt.tolist(),
    }


def forecast_report(acc: SemanticIoU, cfg: EvalConfig, num_windows: int, extra: dict[str, Any] | None = None,
                    per_scene: dict[str, Any] | None = None, resamples: int = DEFAULT_RESAMPLES,
                    ci_seed: int = 0) -> dict[str, Any]:
    """The JSON report: per-step lists, the 1/2/3 s headline values and their averages; with
    ``per_scene`` counts also those and (``resamples`` > 0) the scene-bootstrap intervals ``"ci"``."""
    res = acc.compute()
    out = report_header(cfg, num_windows)
    heads = out["headline_steps"]
    out.update({"camera_mask": cfg.camera_mask, "miou": res["miou"], "iou": res["iou"],
                "miou_present": res["miou_present"]})
    for key in ("miou", "iou", "miou_present"):
        for name, k in heads.items():
            out[f"{key}_{name}"] = res[key][k]
        out[f"{key}_avg"] = _mean([res[key][k] for k in heads.values()])
    out["per_class_iou"] = res["per_class_iou"]
    out["class_present"] = res["class_present"]
    out["gt_voxels"] = res["gt_voxels"]
    out["absent_class_fp"] = res["absent_class_fp"]
    out["voxels_counted"] = res["voxels"]
    out["empty_class_rule"] = EMPTY_CLASS_RULE
    if per_scene is not None:
        if resamples > 0:
            out["ci"] = bootstrap_ci(per_scene, heads, resamples, ci_seed)
        out["per_scene"] = per_scene
    if extra:
        out.update(extra)
    return out


def _eval_mask(batch: dict[str, Any], cfg: EvalConfig, H: int) -> torch.Tensor | None:
    """The future frames' camera masks when the evaluation counts only camera-visible voxels, else None."""
    if not cfg.camera_mask:
        return None
    if "mask_camera" not in batch:
        raise ValueError("camera-mask evaluation needs windows loaded with load_masks=True")
    return batch["mask_camera"][:, H:]


def _pool_scenes(acc: SemanticIoU, scene_acc: dict[str, SemanticIoU], scene_n: dict[str, int], named: bool,
                 grid: GridSpec) -> dict[str, Any] | None:
    """Fold the per-scene counts into ``acc`` (summed over ranks) and return the ``per_scene`` block.

    With every batch named, each rank stacks its scenes in one shared order so the per-scene
    counts can be summed over ranks; otherwise the counts are only merged (no ``per_scene``).
    """
    if not named:
        for a in scene_acc.values():
            acc.merge_(a)
        acc.all_reduce()
        return None
    names = all_scene_names(scene_acc)
    conf = torch.zeros(len(names), *acc.confusion.shape, dtype=torch.int64)
    wins = torch.zeros(len(names), dtype=torch.int64)
    for i, name in enumerate(names):
        if name in scene_acc:
            conf[i], wins[i] = scene_acc[name].confusion, scene_n[name]
    all_reduce_sum(conf)
    all_reduce_sum(wins)
    acc.confusion += conf.sum(0)
    if names:
        return scene_statistics(names, wins, conf, grid.free_index, grid.class_names)
    return None


@torch.no_grad()
def evaluate_forecast(
    predictor: Predictor,
    dataset: Dataset,
    grid: GridSpec,
    cfg: EvalConfig,
    collate_fn: Callable[[list], dict] | None = None,
    progress: bool = True,
    on_batch: Callable[[dict[str, Any], dict[str, torch.Tensor]], None] | None = None,
    resamples: int = DEFAULT_RESAMPLES,
    ci_seed: int = 0,
) -> dict[str, Any]:
    """Forecast every window of ``dataset`` (this rank's share) and score it; see module docstring.

    ``on_batch(batch, prediction)`` is called after each batch (e.g. to save example forecasts).
    Counts are kept per scene (the report's ``per_scene``), so ``resamples`` scene-bootstrap
    resamples drawn from ``ci_seed`` give every headline figure its 95 % interval (0: none).
    """
    cfg.validate()
    H, F = cfg.history, cfg.future

    def new_acc() -> SemanticIoU:
        return SemanticIoU(grid.num_classes, grid.free_index, steps=F, class_names=grid.class_names)

    acc = new_acc()
    scene_acc: dict[str, SemanticIoU] = {}
    scene_n: dict[str, int] = {}
    named = True  # every batch names its windows' scenes
    n = 0
    for batch in iterate_batches(dataset, cfg.batch_size, cfg.num_workers, collate_fn, progress, "forecast"):
        labels = batch["labels"]
        B, T = labels.shape[:2]
        if T != H + F:
            raise ValueError(f"dataset windows have {T} frames, the evaluation expects history {H} + future {F}")
        out = predictor.predict(predictor_view(batch, predictor))
        occ = check_occ(out["occ"], B, F, grid, getattr(predictor, "name", type(predictor).__name__))
        mask = _eval_mask(batch, cfg, H)
        groups = scene_groups(batch) if named else None
        if groups is None:
            named = False
            acc.update_steps(occ, labels[:, H:], mask)
        else:
            for name, rows in groups:
                sel = slice(None) if len(rows) == B else torch.as_tensor(rows)
                scene_acc.setdefault(name, new_acc()).update_steps(occ[sel], labels[sel][:, H:],
                                                                    None if mask is None else mask[sel])
                scene_n[name] = scene_n.get(name, 0) + len(rows)
        if on_batch is not None:
            on_batch(batch, out)
        n += B
    per_scene = _pool_scenes(acc, scene_acc, scene_n, named, grid)
    return forecast_report(acc, cfg, count_all(n), {"predictor": getattr(predictor, "name", type(predictor).__name__),
                                                    "poses": pose_kind(predictor)},
                           per_scene=per_scene, resamples=resamples, ci_seed=ci_seed)


class ExampleSaver:
    """``on_batch`` hook writing the first ``limit`` windows (of this rank) as forecast files (contract 6).

    One ``<scene>_<start>.npz`` per window under ``folder`` with ``pred``, ``gt``, ``history`` and
    the trajectories, so ``occtens render`` can show what a number means.
    """

    def __init__(self, folder: Any, limit: int, grid: GridSpec, predictor_name: str, step_seconds: float):

        self.folder = Path(folder)
        self.limit = int(limit)
        self.grid = grid
        self.name = predictor_name
        self.dt = step_seconds
        self.saved: list[str] = []

    def __call__(self, batch: dict[str, Any], out: dict[str, torch.Tensor]) -> None:

        H, _ = window_sizes(batch)
        for b in range(batch["labels"].shape[0]):
            if len(self.saved) >= self.limit:
                return
            scene, start = batch["scene"][b], int(batch["start"][b])
            path = self.folder / f"{safe_component(scene)}_{start:04d}.npz"
            save_forecast(
                path, out["occ"][b], gt=batch["labels"][b, H:], history=batch["labels"][b, :H], grid=self.grid,
                traj_pred=None if "traj" not in out else out["traj"][b], traj_gt=batch["traj"][b],
                meta={"model": self.name, "scene": scene, "start": start, "dt": self.dt},
            )
            self.saved.append(str(path))
