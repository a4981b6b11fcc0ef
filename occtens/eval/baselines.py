"""Baseline predictors: what a world model must beat, behind the Predictor interface.

(docs/architecture.md: Baselines and ablations)

- ``CopyLast``: every future frame = the last history frame (a static world, a static ego).
- ``EgoWarpGT``: the last history frame re-rendered from each GT future ego pose (the world is
  static, the ego moves exactly as it did): the ceiling of "static world" forecasting.
- ``EgoWarpCV``: the same warp with the ego motion extrapolated at constant velocity.
- ``ConstantVelocityPlanner``: the CV trajectory (planning), with copy-last occupancy.
- ``GroundTruthPlanner``: the GT trajectory, an oracle used to check the planning metrics.

Constant velocity means the last history step's rigid motion (dx, dy, dtheta) repeated every
future step: constant speed and yaw rate in the ego frame. The last step is frame H-1 in frame
H-2 (with H = 1, the scene's previous frame, per contract 4); where ``rel_motion_valid`` says there
is no previous frame the ego is taken as standing still.

Every predictor is batched and vectorized. The GT-pose baselines declare ``poses =
"ground-truth"`` (knowing the future poses is their definition), so the harness leaves those in
their view of the batch (:mod:`occtens.eval.batch`); the others see the history only.
:data:`BASELINES` is the one table of names.
"""

from __future__ import annotations

from typing import Any

import torch

from occtens.eval.batch import window_sizes
from occtens.data.warp import se2_from_motion, se2_from_poses, se2_power, traj_from_se2, warp_labels
from occtens.grid import GridSpec

__all__ = [
    "CopyLast",
    "EgoWarpGT",
    "EgoWarpCV",
    "ConstantVelocityPlanner",
    "GroundTruthPlanner",
    "BASELINES",
    "BASELINE_NAMES",
    "cv_step_motion",
    "cv_future_poses",
    "gt_future_poses",
    "poses_from_motion",
]


def gt_future_poses(batch: dict[str, Any]) -> torch.Tensor:
    """(B, F, 3, 3): GT pose of each future frame in the last history frame's ego frame."""
    H, F = window_sizes(batch)
    e2g = torch.as_tensor(batch["ego2global"], dtype=torch.float64)  # (B, T, 4, 4)
    if e2g.shape[1] < H + F:
        raise ValueError(f"the batch holds {e2g.shape[1]} of {H + F} poses: the future poses are hidden from "
                         f"a predictor that does not declare poses = 'ground-truth'")
    return se2_from_poses(e2g[:, H - 1 : H], e2g[:, H : H + F])


def cv_step_motion(batch: dict[str, Any]) -> torch.Tensor:
    """(B, 3) float64: the last history motion (zero where there is no previous frame)."""
    H, _ = window_sizes(batch)
    motion = torch.as_tensor(batch["rel_motion"], dtype=torch.float64)[:, H - 1]  # (B, 3)
    valid = torch.as_tensor(batch["rel_motion_valid"], dtype=torch.bool)[:, H - 1]
    return torch.where(valid[:, None], motion, torch.zeros_like(motion))


def cv_future_poses(batch: dict[str, Any]) -> torch.Tensor:
    """(B, F, 3, 3): the last history motion repeated F times (constant velocity and yaw rate)."""
    _, F = window_sizes(batch)
    return se2_power(se2_from_motion(cv_step_motion(batch)), F)


def _cv_motion(batch: dict[str, Any]) -> torch.Tensor:
    """(B, F, 3) the constant-velocity motions of future frames 1..F (the ``motion`` output)."""
    _, F = window_sizes(batch)
    return cv_step_motion(batch)[:, None].expand(-1, F, -1)


def poses_from_motion(motion_BF3: torch.Tensor) -> torch.Tensor:
    """(B, F, 3) per-step motions -> (B, F, 3, 3) cumulative poses in the last history frame."""
    steps = se2_from_motion(motion_BF3)  # (B, F, 3, 3)
    out = []
    acc = None
    for f in range(steps.shape[1]):
        acc = steps[:, f] if acc is None else acc @ steps[:, f]
        out.append(acc)
    return torch.stack(out, dim=1)


def _last_history(batch: dict[str, Any]) -> torch.Tensor:
    H, _ = window_sizes(batch)
    return torch.as_tensor(batch["labels"])[:, H - 1]


class CopyLast:
    name = "copy-last"

    def __init__(self, grid: GridSpec):
        self.grid = grid

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        _, F = window_sizes(batch)
        last = _last_history(batch)
        return {"occ": last[:, None].expand(-1, F, -1, -1, -1)}

    def predict_controlled(self, batch: dict[str, Any], motion_BF3: torch.Tensor) -> dict[str, torch.Tensor]:
        """Ignores the command: the reference point of the controllability metric."""
        return self.predict(batch)


class _EgoWarp:
    name = "ego-warp"

    def __init__(self, grid: GridSpec):
        self.grid = grid

    def _poses(self, batch: dict[str, Any]) -> torch.Tensor:
        raise NotImplementedError

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        T = self._poses(batch)
        occ, _ = warp_labels(_last_history(batch), T, self.grid)
        return {"occ": occ, "traj": traj_from_se2(T)}

    def predict_controlled(self, batch: dict[str, Any], motion_BF3: torch.Tensor) -> dict[str, torch.Tensor]:
        """Warp by the commanded motion: a perfectly obedient, static-world generator."""
        T = poses_from_motion(torch.as_tensor(motion_BF3))
        occ, _ = warp_labels(_last_history(batch), T, self.grid)
        return {"occ": occ, "traj": traj_from_se2(T)}


class EgoWarpGT(_EgoWarp):
    name = "ego-warp-gt"
    poses = "ground-truth"

    def _poses(self, batch: dict[str, Any]) -> torch.Tensor:
        return gt_future_poses(batch)


class EgoWarpCV(_EgoWarp):
    name = "ego-warp-cv"

    def _poses(self, batch: dict[str, Any]) -> torch.Tensor:
        return cv_future_poses(batch)

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        return {**super().predict(batch), "motion": _cv_motion(batch)}


class ConstantVelocityPlanner:
    """The CV trajectory; occupancy = copy-last when the batch carries labels."""

    name = "cv-planner"
    needs_occupancy = False  # planning runs on pose-only windows (no label file read)

    def __init__(self, grid: GridSpec):
        self.grid = grid
        self._occ = CopyLast(grid)

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        out = self._occ.predict(batch) if "labels" in batch else {}
        out["traj"] = traj_from_se2(cv_future_poses(batch))
        out["motion"] = _cv_motion(batch)
        return out


class GroundTruthPlanner:
    """Oracle: returns the GT trajectory (checks the planning metric: L2 0, collisions excluded)."""

    name = "gt-traj"
    poses = "ground-truth"
    needs_occupancy = False

    def __init__(self, grid: GridSpec):
        self.grid = grid
        self._occ = CopyLast(grid)

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        out = self._occ.predict(batch) if "labels" in batch else {}
        out["traj"] = torch.as_tensor(batch["traj"], dtype=torch.float32).clone()
        return out


BASELINES: dict[str, type] = {
    "copy-last": CopyLast,
    "ego-warp-gt": EgoWarpGT,
    "ego-warp-cv": EgoWarpCV,
    "cv-planner": ConstantVelocityPlanner,
    "gt-traj": GroundTruthPlanner,
}
BASELINE_NAMES = tuple(BASELINES)
