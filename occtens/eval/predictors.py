"""The one interface every forecaster / planner is evaluated through (contract 5).

A predictor sees a collated batch of windows (``occtens.data.windows.collate_windows``) whose
first H frames are the history. The evaluations hand it the batch with the future labels (and
masks) *hidden* (overwritten with free, see :func:`hide_future`), so a predictor cannot read the
answer by mistake; the future poses stay available because the GT-pose baselines and pose-control
need them by definition. H and F are read from the batch: F = ``traj.shape[1]``, H = T - F.

``predict(batch) -> {"occ": uint8 (B, F, X, Y, Z), "traj": float32 (B, F, 2) (optional)}``.

A predictor that can be steered (pose control, DESIGN 4) also has
``predict_controlled(batch, motion_BF3) -> same dict``, where ``motion_BF3`` are the commanded
relative motions (dx, dy, dtheta) of future frames 1..F, each in the previous frame's ego frame.

A predictor with ``needs_occupancy = False`` (the pose-only planners) is evaluated for planning
on pose-only windows (:class:`occtens.eval.loop.PoseWindows`: no label file is read); every other
predictor gets the full windows.

A trained world model plugs in through ``occtens.world.load_predictor(run_dir, grid) ->
Predictor``: ``load_predictor`` below calls it for a folder argument.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch

from occtens.grid import GridSpec

__all__ = [
    "Predictor",
    "ControllablePredictor",
    "window_sizes",
    "hide_future",
    "BASELINE_NAMES",
    "make_baseline",
    "load_predictor",
]


@runtime_checkable
class Predictor(Protocol):
    name: str

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]: ...


@runtime_checkable
class ControllablePredictor(Predictor, Protocol):
    def predict_controlled(self, batch: dict[str, Any], motion_BF3: torch.Tensor) -> dict[str, torch.Tensor]: ...


def window_sizes(batch: dict[str, Any]) -> tuple[int, int]:
    """(H, F) of a collated batch: from its ``history`` / ``future`` entries, else F from ``traj``
    (B, F, 2) and H = T - F."""
    F = int(batch["future"]) if "future" in batch else int(batch["traj"].shape[1])
    if "history" in batch:
        return int(batch["history"]), F
    T = int((batch["labels"] if "labels" in batch else batch["ego2global"]).shape[1])
    if not 0 < F < T:
        raise ValueError(f"batch has T={T} frames and F={F} future steps: need 0 < F < T")
    return T - F, F


def hide_future(batch: dict[str, Any], free_index: int) -> dict[str, Any]:
    """Shallow copy of ``batch`` with future labels overwritten by free and masks dropped."""
    out = dict(batch)
    if "labels" not in batch:
        return out
    H, _ = window_sizes(batch)
    labels = batch["labels"].clone()
    labels[:, H:] = free_index
    out["labels"] = labels
    out.pop("mask_camera", None)
    out.pop("mask_lidar", None)
    return out


def _baselines() -> dict[str, Any]:
    from occtens.eval import baselines as b

    return {
        "copy-last": b.CopyLast,
        "ego-warp-gt": b.EgoWarpGT,
        "ego-warp-cv": b.EgoWarpCV,
        "cv-planner": b.ConstantVelocityPlanner,
        "gt-traj": b.GroundTruthPlanner,
    }


BASELINE_NAMES = ("copy-last", "ego-warp-gt", "ego-warp-cv", "cv-planner", "gt-traj")


def make_baseline(name: str, grid: GridSpec) -> Predictor:
    table = _baselines()
    if name not in table:
        raise ValueError(f"unknown baseline {name!r}; baselines: {', '.join(BASELINE_NAMES)}")
    return table[name](grid)


def load_predictor(name_or_path: str, grid: GridSpec) -> Predictor:
    """A baseline by name, or a trained world model from its run folder.

    The world model plugs in through ``occtens.world.load_predictor(path, grid)`` once that area
    provides it; until then a folder gives a clear error.
    """
    if name_or_path in BASELINE_NAMES:
        return make_baseline(name_or_path, grid)
    path = Path(name_or_path)
    if not path.is_dir():
        raise ValueError(
            f"--predictor {name_or_path!r} is neither a baseline name nor a checkpoint folder; "
            f"baselines: {', '.join(BASELINE_NAMES)}"
        )
    try:
        import occtens.world as world

        loader = getattr(world, "load_predictor")
    except (ImportError, AttributeError):
        raise ValueError(
            f"{path}: loading a world-model checkpoint needs occtens.world.load_predictor, which this "
            f"install does not provide yet; baselines: {', '.join(BASELINE_NAMES)}"
        ) from None
    return loader(path, grid)
