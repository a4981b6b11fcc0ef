"""Pose controllability (docs/evaluation.md): does the generated scene move as the commanded ego motion says?

For each window and each command (the GT future motion, or a perturbation of it: a turn, a lane
change) the predictor generates F frames under the commanded motions (``predict_controlled``).
The command is the only future motion it is given: its view of the batch is the history only
(:func:`occtens.eval.batch.hide_future`), whatever pose kind it declares, and the report says
``"poses": "commanded"``. A world model can follow only the motions its motion tokenizer holds: the
commanded values outside that range (its ``predict_controlled`` returns them as ``"clipped"``) are
counted per command and component (``clipped_values``, ``clipped_commands`` in all) and the report
then says ``"poses": "commanded (clipped)"``.
Frame f is compared with frame f-1 (the last history frame for f = 0) *warped by the commanded
motion of step f*: if the generator obeys the command, the static world (road, buildings,
vegetation, ...) of frame f is the previous static world seen from the new pose. Only BEV cells
whose warped source lies inside the previous grid count (elsewhere the previous frame cannot say
what should be there).

Scores per command and future step: ``static_miou`` (mean IoU over the grid's static classes that
occur, in percent; classes absent from the reference are left out, not scored 100) and
``static_iou`` (IoU of the static-class region, all static classes merged), and
``static_miou_wrong`` (the same frames against the previous frame warped by each *other* command,
pooled: an obedient generator scores far lower there than under its own command, one that ignores
the command about the same). A predictor that also
returns a trajectory is scored on how far it is from the commanded one (``traj_l2``).

The baselines bracket the metric: ``ego-warp-*`` under any command is a perfectly obedient,
static-world generator (100 % for whole-voxel motions, slightly less otherwise, from resampling
twice), and ``copy-last`` ignores the command (low whenever the commanded motion is not zero).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch
from torch.utils.data import Dataset

from occtens.eval.baselines import poses_from_motion
from occtens.eval.batch import hide_future, window_sizes
from occtens.eval.forecast import check_occ
from occtens.eval.loop import EvalConfig, count_all, iterate_batches, report_header
from occtens.eval.metrics import CountAccumulator, SemanticIoU
from occtens.data.warp import se2_from_motion, traj_from_se2, warp_labels
from occtens.grid import GridSpec

__all__ = [
    "gt_command",
    "turn_command",
    "lane_change_command",
    "COMMANDS",
    "static_consistency_update",
    "evaluate_controllability",
]


def gt_command(batch: dict[str, Any]) -> torch.Tensor:
    """(B, F, 3) the GT relative motions of future frames 1..F."""
    H, F = window_sizes(batch)
    return torch.as_tensor(batch["rel_motion"], dtype=torch.float64)[:, H : H + F].clone()


def turn_command(batch: dict[str, Any], yaw_per_step: float) -> torch.Tensor:
    """GT motion plus a constant extra yaw rate (radians per step; + = left)."""
    m = gt_command(batch)
    m[..., 2] += yaw_per_step
    return m


def lane_change_command(batch: dict[str, Any], lateral_m: float) -> torch.Tensor:
    """GT motion plus a smooth lateral offset reaching ``lateral_m`` (+ = left) at the last step.

    The offset profile is a smoothstep over the F steps; its increments are added to each step's
    dy (a small-angle approximation: the heading change of the manoeuvre itself is not modelled).
    """
    m = gt_command(batch)
    F = m.shape[1]
    s = torch.arange(F + 1, dtype=torch.float64) / F
    prof = lateral_m * (3 * s**2 - 2 * s**3)
    m[..., 1] += (prof[1:] - prof[:-1])[None]
    return m


COMMANDS: dict[str, Callable[[dict[str, Any]], torch.Tensor]] = {
    "gt": gt_command,
    "turn-left": lambda b: turn_command(b, 0.1),
    "turn-right": lambda b: turn_command(b, -0.1),
    "lane-change-left": lambda b: lane_change_command(b, 3.5),
    "lane-change-right": lambda b: lane_change_command(b, -3.5),
}


def _static_binary(labels: torch.Tensor, grid: GridSpec) -> torch.Tensor:
    lut = torch.zeros(256, dtype=torch.uint8)
    lut[list(grid.static_classes)] = 1
    return lut[labels.long()]


def static_consistency_update(
    sem: SemanticIoU, region: SemanticIoU | None, last_BXYZ: torch.Tensor, occ_BF: torch.Tensor,
    motion_BF3: torch.Tensor, grid: GridSpec,
) -> None:
    """Add one batch: generated frames vs the previous frame warped by the step motion ``motion_BF3`` (the
    commanded one, or another command's for the wrong-command reference; ``region=None``: semantic only)."""
    B, F = occ_BF.shape[:2]
    prev = torch.cat([last_BXYZ[:, None], occ_BF[:, :-1]], dim=1)  # (B, F, X, Y, Z)
    steps = se2_from_motion(torch.as_tensor(motion_BF3))  # (B, F, 3, 3)
    warped, valid = warp_labels(prev.reshape(B * F, *grid.shape), steps.reshape(B * F, 1, 3, 3), grid)
    warped = warped.reshape(B, F, *grid.shape)
    valid = valid.reshape(B, F, *grid.shape[:2], 1).expand(-1, -1, -1, -1, grid.shape[2])
    sem.update_steps(occ_BF, warped, valid)
    if region is not None:
            region.update_steps(_static_binary(occ_BF, grid), _static_binary(warped, grid), valid)


def _check_controllable(predictor: Any, grid: GridSpec) -> None:
    """Refuse, before any work, a predictor that cannot be steered or a grid with no static classes."""
    if not hasattr(predictor, "predict_controlled"):
        raise ValueError(f"predictor {getattr(predictor, 'name', predictor)!r} has no predict_controlled: "
                         f"it cannot be steered by a trajectory")
    if not grid.static_classes:
        raise ValueError(f"grid {grid.name} declares no static classes: controllability needs them")


@dataclass
class _CommandCounts:
    """What :func:`evaluate_controllability` accumulates per command, kept together for its helpers.

    ``accs[key]``: (semantic, static-region) IoU under the command's own warp; ``wrong[key]``: the
    same frames against every other command's warp; ``traj_acc`` / ``traj_n``: summed trajectory
    L2 and its count per step; ``clip_n``: commanded values the predictor could not follow.
    """

    accs: dict[str, tuple[SemanticIoU, SemanticIoU]]
    wrong: dict[str, SemanticIoU]
    traj_acc: CountAccumulator
    traj_n: CountAccumulator
    clip_n: CountAccumulator

    @classmethod
    def new(cls, commands: dict[str, Any], grid: GridSpec, F: int) -> "_CommandCounts":
        """Empty counts for ``commands`` over ``F`` future steps."""
        static_names = tuple(grid.class_names)
        accs = {k: (SemanticIoU(grid.num_classes, grid.free_index, F, static_names),
                    SemanticIoU(2, 0, F, ("other", "static"))) for k in commands}
        # the same frames against every *other* command's warp: an obedient generator agrees with its own command
        # much more than with a wrong one, a generator that ignores the command about equally
        wrong = {k: SemanticIoU(grid.num_classes, grid.free_index, F, static_names) for k in commands}
        traj_acc = CountAccumulator({k: (F,) for k in commands}, dtype=torch.float64)
        traj_n = CountAccumulator({k: (F,) for k in commands})
        clip_n = CountAccumulator({k: (3,) for k in commands})  # commanded values the predictor could not follow
        return cls(accs, wrong, traj_acc, traj_n, clip_n)


def _score_batch(predictor: Any, batch: dict[str, Any], commands: dict[str, Callable[[dict[str, Any]], torch.Tensor]],
                 counts: _CommandCounts, grid: GridSpec, F: int, name: str) -> int:
    """Generate one batch under every command and add it to ``counts``; returns the batch size."""
    H, _ = window_sizes(batch)
    hidden = hide_future(batch)
    last = torch.as_tensor(batch["labels"])[:, H - 1]
    B = last.shape[0]
    motions = {key: make(batch) for key, make in commands.items()}
    for key, motion in motions.items():
        out = predictor.predict_controlled(hidden, motion)
        occ = check_occ(out["occ"], B, F, grid, name).to("cpu")
        if "clipped" in out:
            counts.clip_n.add(key, torch.as_tensor(out["clipped"]).reshape(-1, 3).sum(0))
        static_consistency_update(counts.accs[key][0], counts.accs[key][1], last, occ, motion, grid)
        for other, other_motion in motions.items():
            if other != key:
                static_consistency_update(counts.wrong[key], None, last, occ, other_motion, grid)
        if "traj" in out:
            want = traj_from_se2(poses_from_motion(motion)).double()
            d = (torch.as_tensor(out["traj"]).to("cpu", torch.float64) - want).norm(dim=-1)
            counts.traj_acc.add(key, d.sum(0))
            counts.traj_n.add(key, torch.full((F,), B))
    return B


def _command_entry(counts: _CommandCounts, key: str, grid: GridSpec) -> dict[str, Any]:
    """One command's block of the report (its counts already all-reduced)."""
    sem, region = counts.accs[key]
    rs = sem.compute(classes=grid.static_classes)
    rw = counts.wrong[key].compute(classes=grid.static_classes)
    tp, fp, fn = (x[:, 1] for x in region.tp_fp_fn())
    union = tp + fp + fn
    static_iou = [float("nan") if int(u) == 0 else 100.0 * int(t) / int(u) for t, u in zip(tp, union)]
    cnt = counts.traj_n[key]
    return {
        "static_miou": rs["miou_present"],
        "static_iou": static_iou,
        "static_miou_mean": float(np.nanmean(rs["miou_present"])),
        "static_iou_mean": float(np.nanmean(static_iou)),
        "static_miou_wrong": rw["miou_present"],
        "static_miou_wrong_mean": float(np.nanmean(rw["miou_present"])),
        "traj_l2": None if int(cnt.sum()) == 0 else (counts.traj_acc[key] / cnt.clamp(min=1)).tolist(),
        "clipped_values": dict(zip(("dx", "dy", "dtheta"), counts.clip_n[key].tolist())),
    }


@torch.no_grad()
def evaluate_controllability(
    predictor: Any,
    dataset: Dataset,
    grid: GridSpec,
    cfg: EvalConfig,
    commands: dict[str, Callable[[dict[str, Any]], torch.Tensor]] | None = None,
    collate_fn: Callable | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Score ``predictor.predict_controlled`` under each command (module docstring)."""
    _check_controllable(predictor, grid)
    cfg.validate()
    commands = dict(COMMANDS if commands is None else commands)
    F = cfg.future
    counts = _CommandCounts.new(commands, grid, F)
    n = 0
    name = getattr(predictor, "name", type(predictor).__name__)
    for batch in iterate_batches(dataset, cfg.batch_size, cfg.num_workers, collate_fn, progress, "control"):
        n += _score_batch(predictor, batch, commands, counts, grid, F, name)
    report: dict[str, Any] = report_header(cfg, count_all(n))
    counts.clip_n.all_reduce()
    clipped = sum(int(counts.clip_n[k].sum()) for k in commands)
    report.update({"predictor": name, "poses": "commanded (clipped)" if clipped else "commanded",
                   "clipped_commands": clipped,
                   "static_classes": [grid.class_names[c] for c in grid.static_classes], "commands": {}})
    counts.traj_acc.all_reduce()
    counts.traj_n.all_reduce()
    for key, (sem, region) in counts.accs.items():
        sem.all_reduce()
        region.all_reduce()
        counts.wrong[key].all_reduce()
        report["commands"][key] = _command_entry(counts, key, grid)
    return report
