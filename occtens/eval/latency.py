"""Latency measurement (docs/evaluation.md): median over repeated runs after warm-up, per stage and in total.

The world model reports its 6-frame forecast at batch 1 split into encoding, generation and
decoding. This module knows nothing of the model: it times a sequence of named stage callables,
each taking the previous stage's output, synchronising the GPU around every stage (asynchronous
CUDA launches would otherwise be charged to whichever stage happens to wait).

It is the one timer of the package and of ``benchmarks/``: :func:`time_call` (one callable's median)
and :func:`compare_calls` (an old and a new path, alternately) are :func:`time_stages` with one and
two stages, so every figure is the same statistic over the same warm-up rule.
"""

from __future__ import annotations

import statistics
import time
from typing import Any, Callable, Sequence

import torch

__all__ = ["time_stages", "time_call", "compare_calls"]


def _sync(device: torch.device | str | None) -> None:
    if device is not None and torch.device(device).type == "cuda" and torch.cuda.is_available():
        torch.cuda.synchronize(device)


def time_stages(
    stages: Sequence[tuple[str, Callable[[Any], Any]]],
    inputs: Any,
    warmup: int = 3,
    repeats: int = 10,
    device: torch.device | str | None = None,
    grad: bool = False,
) -> dict[str, Any]:
    """Run ``stages`` in order on ``inputs`` ``warmup + repeats`` times; median seconds per stage.

    Returns ``{"median_s": {stage: s, ..., "total": s}, "runs_s": {stage: [...]}, "cpu_median_s": {...},
    "repeats", "warmup"}``. ``total`` is the median of the per-run sums (not the sum of medians).
    ``cpu_median_s`` is the same for this process's CPU seconds (``time.process_time``): on a shared
    machine the wall clock also counts the time the scheduler gives to other processes, CPU time misses
    what a virtual machine's host spends on this process, so a comparison reads both. The stages run
    without autograd unless ``grad`` (a timed training step needs its backward pass).
    """
    with torch.set_grad_enabled(grad):
        return _time_stages(stages, inputs, warmup, repeats, device)


def _time_stages(stages: Sequence[tuple[str, Callable[[Any], Any]]], inputs: Any, warmup: int, repeats: int,
                 device: torch.device | str | None) -> dict[str, Any]:
    if repeats < 1 or warmup < 0:
        raise ValueError(f"time_stages: repeats must be >= 1 and warmup >= 0, got {repeats}, {warmup}")
    if not stages:
        raise ValueError("time_stages: no stages")
    names = [n for n, _ in stages]
    if len(set(names)) != len(names) or "total" in names:
        raise ValueError(f"time_stages: stage names must be unique and not 'total': {names}")
    runs: dict[str, list[float]] = {n: [] for n in names}
    cpu_runs: dict[str, list[float]] = {n: [] for n in names}
    totals: list[float] = []
    cpu_totals: list[float] = []
    for i in range(warmup + repeats):
        x = inputs
        per: dict[str, float] = {}
        cpu: dict[str, float] = {}
        for name, fn in stages:
            _sync(device)
            t0, c0 = time.perf_counter(), time.process_time()
            x = fn(x)
            _sync(device)
            per[name], cpu[name] = time.perf_counter() - t0, time.process_time() - c0
        if i >= warmup:
            for n in names:
                runs[n].append(per[n])
                cpu_runs[n].append(cpu[n])
            totals.append(sum(per.values()))
            cpu_totals.append(sum(cpu.values()))
    med = {n: statistics.median(v) for n, v in runs.items()}
    med["total"] = statistics.median(totals)
    cpu_med = {n: statistics.median(v) for n, v in cpu_runs.items()}
    cpu_med["total"] = statistics.median(cpu_totals)
    return {"median_s": med, "runs_s": runs, "cpu_median_s": cpu_med, "repeats": repeats, "warmup": warmup}


def time_call(fn: Callable[[], Any], repeats: int, warmup: int = 1, device: torch.device | str | None = None,
              grad: bool = False) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls after ``warmup``: :func:`time_stages` with one stage."""
    return time_stages([("call", lambda _: fn())], None, warmup, repeats, device, grad)["median_s"]["call"]


def compare_calls(old_fn: Callable[[], Any], new_fn: Callable[[], Any], repeats: int,
                  device: torch.device | str | None = None) -> dict[str, tuple[float, float]]:
    """Median wall and CPU seconds of an old and a new path: ``{"wall": (old, new), "cpu": (old, new)}``.

    :func:`time_stages` with the two as stages, so they run alternately (old, new, old, new, ...)
    after one warm-up each: a change in the machine's load falls on both paths alike.
    """
    r = time_stages([("old", lambda _: old_fn()), ("new", lambda _: new_fn())], None, 1, repeats, device)
    return {k: (r[m]["old"], r[m]["new"]) for k, m in (("wall", "median_s"), ("cpu", "cpu_median_s"))}
