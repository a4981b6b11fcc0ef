"""Loader throughput: frames per second of npz decode + window assembly (``benchmarks/bench_loader.py``,
``benchmarks/bench_data.py``).

A "frame" is one decoded label frame delivered inside a window (a window of H + F frames counts
H + F), the unit the loader's frames/s target is stated in. With DataLoader workers, timing starts
at the first batch: worker start-up (fork, imports) is not loader throughput.
"""

from __future__ import annotations

import time

import torch
from torch.utils.data import DataLoader, Subset

from occtens.data.windows import OccWindows, collate_windows

__all__ = ["loader_throughput"]


def loader_throughput(ds: OccWindows, workers: int, batch: int, max_windows: int) -> tuple[float, int, float | None]:
    """``(frames/s, windows read, frames per CPU-second or None)`` over the first ``max_windows`` windows of
    ``ds``: in this process (``workers == 0``, where the CPU-second figure, which does not depend on other
    load on the machine, is given too) or through a DataLoader with ``workers`` workers and ``batch``."""
    n = min(len(ds), max_windows)
    sub = Subset(ds, list(range(n)))
    T = ds.history + ds.future
    if workers == 0:
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(n):
            sub[i]
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        return n * T / dt, n, n * T / cpu
    dl = DataLoader(sub, batch_size=batch, num_workers=workers, collate_fn=collate_windows, persistent_workers=False)
    it = iter(dl)
    first = next(it)
    t0 = time.perf_counter()
    done = 0
    for b in it:
        if b["labels"].dtype != torch.uint8:
            raise TypeError(f"loader_throughput: labels arrive as {b['labels'].dtype}, not uint8")
        done += len(b["scene"])
    return done * T / (time.perf_counter() - t0), done + len(first["scene"]), None
