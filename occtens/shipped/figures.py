"""The figures of shipped weights: one set measured with the existing evaluation code, and the
comparison of a re-measurement with the recorded set (:data:`TOLERANCE`)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

from torch.utils.data import Subset

from occtens.data.index import SceneIndex
from occtens.data.windows import OccFrames
from occtens.eval.api import EvalOptions, evaluate, spread_positions
from occtens.eval.recon import evaluate_recon
from occtens.pretrained import MANIFEST_FILE, ShippedWeightsError
from occtens.runs import WorldRun

__all__ = ["TOLERANCE", "evaluate_figures", "compare_figures", "check_figure_set"]

# |re-measured - recorded| allowed per figure (mIoU / IoU in percentage points, L2 in metres).
# On one machine the figures repeat exactly (float32, greedy decoding, the sampling generator
# seeded per call); another CPU or thread count can sum in another order and flip a near-tie
# between two codes or two pose bins, which moves a subset's figures by far less than these.
TOLERANCE: dict[str, dict[str, float]] = {
    "recon": {"miou": 0.2, "iou": 0.2},
    "forecast": {f"{m}_{h}": 0.5 for m in ("miou", "iou") for h in ("1s", "2s", "3s")},
    "planning": {f"l2_at_{h}": 0.05 for h in ("1s", "2s", "3s")},
}
# recorded beside the checked figures (not compared: a subset's rates move in steps of 1 / windows)
_INFO = {"forecast": ("miou_avg", "iou_avg", "miou_present_avg"),
         "planning": ("l2_at_avg", "collision_box_1s", "collision_box_2s", "collision_box_3s")}


def _frame_subset(frames: OccFrames, spec: int | Sequence[Sequence[Any]] | None) -> tuple[Any, Any]:
    """(the frames to reconstruct, their record): all, ``spread_positions`` of N, or [scene, token] pairs."""
    keys = [(scene, frame.token) for scene, frame in frames.items]
    if spec is None:
        return frames, "all"
    if isinstance(spec, int):
        pos = spread_positions(len(keys), spec)
    else:
        where = {k: i for i, k in enumerate(keys)}
        missing = [tuple(k) for k in spec if tuple(k) not in where]
        if missing:
            raise ValueError(f"frame {missing[0]} is not in split {frames.split!r}")
        pos = [where[tuple(k)] for k in spec]
    return Subset(frames, pos), [list(keys[p]) for p in pos]


def evaluate_figures(folder: str | Path, index: SceneIndex, split: str = "val",
                     windows: int | Sequence[Sequence[Any]] | None = None,
                     frames: int | Sequence[Sequence[Any]] | None = None, device: str = "cpu",
                     progress: bool = False) -> dict[str, Any]:
    """One figure set of the world model in ``folder`` on ``split`` of ``index``: the tokenizer's
    reconstruction of ``frames``, forecasting and planning (its own poses, greedy) on ``windows``
    (each None = all, an int N = the spread subset, or the recorded pairs)."""
    t0 = time.perf_counter()
    predictor = WorldRun(folder).predictor(index.grid, device=device)
    opts = EvalOptions(tasks=("forecast", "planning"), split=split, windows=windows, progress=progress)
    reps = evaluate(predictor, index, opts)
    fc, pl = reps["forecast"], reps["planning"]
    ds, frame_record = _frame_subset(OccFrames(index, split), frames)
    rec = evaluate_recon(predictor.tokenizer, ds, device=device, progress=progress)
    return {
        "split": split,
        "windows": fc["windows"],
        "num_windows": fc["num_windows"],
        "frames": frame_record,
        "num_frames": rec["num_frames"],
        "protocol": fc["protocol"],
        "history": fc["history"],
        "future": fc["future"],
        "poses": fc["poses"],
        # a horizon beyond the model's future (e.g. 3 s of a 3-step model) is None
        "recon": {k: rec[k] for k in TOLERANCE["recon"]},
        "forecast": {k: fc.get(k) for k in (*TOLERANCE["forecast"], *_INFO["forecast"])},
        "planning": {k: pl.get(k) for k in (*TOLERANCE["planning"], *_INFO["planning"])},
        "seconds": round(time.perf_counter() - t0, 1),
    }


def compare_figures(recorded: dict[str, Any], measured: dict[str, Any],
                    tolerance: dict[str, dict[str, float]]) -> list[str]:
    """Every checked figure of ``measured`` that is further from ``recorded`` than ``tolerance``
    (or missing), as one line each; empty when they agree."""
    problems = []
    for group, tol in tolerance.items():
        if not isinstance(tol, dict):  # the manifest's "rule" line
            continue
        for key, t in tol.items():
            a = recorded.get(group, {}).get(key)
            b = measured.get(group, {}).get(key)
            if a is None or b is None:
                if a != b:
                    problems.append(f"{group}.{key}: recorded {a}, measured {b}")
            elif abs(float(a) - float(b)) > float(t) + 1e-9:  # inclusive: 1.0 vs 0.95 is within 0.05
                problems.append(f"{group}.{key}: recorded {a:.4f}, measured {b:.4f} (tolerance {t})")
    return problems


def check_figure_set(manifest: dict[str, Any]) -> dict[str, Any]:
    """The figure set the slow test re-measures: the one with the fewest windows."""
    sets = manifest.get("figures") or []
    if not sets:
        raise ShippedWeightsError(f"{MANIFEST_FILE}: records no figures")
    return min(sets, key=lambda s: s["num_windows"])
