"""Latency measurement (docs/evaluation.md): median over repeated runs after warm-up, per stage and in total.

The world model reports its 6-frame forecast at batch 1 split into encoding, generation and
decoding. This module knows nothing of the model: it times a sequence of named stage callables,
each taking the previous stage's output, synchronising the GPU around every stage (asynchronous
CUDA launches would otherwise be charged to whichever stage happens to wait).
"""

from __future__ import annotations

import statistics
import time
from typing import Any, Callable, Sequence

import torch

__all__ = ["time_stages"]


def _sync(device: torch.device | str | None) -> None:
    if device is not None and torch.device(device).type == "cuda" and torch.cuda.is_available():
        torch.cuda.synchronize(device)


@torch.no_grad()
def time_stages(
    stages: Sequence[tuple[str, Callable[[Any], Any]]],
    inputs: Any,
    warmup: int = 3,
    repeats: int = 10,
    device: torch.device | str | None = None,
) -> dict[str, Any]:
    """Run ``stages`` in order on ``inputs`` ``warmup + repeats`` times; median seconds per stage.

    Returns ``{"median_s": {stage: s, ..., "total": s}, "runs_s": {stage: [...]}, "repeats", "warmup"}``.
    ``total`` is the median of the per-run sums (not the sum of medians).
    """
    if repeats < 1 or warmup < 0:
        raise ValueError(f"time_stages: repeats must be >= 1 and warmup >= 0, got {repeats}, {warmup}")
    if not stages:
        raise ValueError("time_stages: no stages")
    names = [n for n, _ in stages]
    if len(set(names)) != len(names) or "total" in names:
        raise ValueError(f"time_stages: stage names must be unique and not 'total': {names}")
    runs: dict[str, list[float]] = {n: [] for n in names}
    totals: list[float] = []
    for i in range(warmup + repeats):
        x = inputs
        per: dict[str, float] = {}
        for name, fn in stages:
            _sync(device)
            t0 = time.perf_counter()
            x = fn(x)
            _sync(device)
            per[name] = time.perf_counter() - t0
        if i >= warmup:
            for n in names:
                runs[n].append(per[n])
            totals.append(sum(per.values()))
    med = {n: statistics.median(v) for n, v in runs.items()}
    med["total"] = statistics.median(totals)
    return {"median_s": med, "runs_s": runs, "repeats": repeats, "warmup": warmup}
