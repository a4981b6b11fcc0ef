"""Training logs: metric windows reduced as sums / counts, a resumable CSV, TensorBoard.

- :class:`MetricWindow` accumulates ``sum`` and ``count`` per metric over the steps between two
  log lines, on the device and without host syncs; :meth:`MetricWindow.reduce` all-reduces the
  sums and counts across ranks once, then divides: the logged value is the mean over every
  sample (or voxel) of every rank, never a mean of per-rank means.
- :class:`CsvLog` writes ``metrics.csv`` (one row per logged step and split, columns the union of
  every metric seen). On resume it first drops the rows logged after the checkpoint the run
  resumes from, so a step never appears twice.
- :class:`TensorBoardLog` wraps ``torch.utils.tensorboard.SummaryWriter`` with ``purge_step`` on
  resume, which hides the events written after the checkpoint for the same reason.
"""

from __future__ import annotations

import csv
import io
import math
import numbers
from pathlib import Path
from typing import Any, Mapping

import torch

from occtens.distributed import all_gather_objects, all_reduce_sum
from occtens.io import atomic_write_text

__all__ = ["MetricWindow", "CsvLog", "TensorBoardLog", "metric_sum_count"]


def metric_sum_count(value: Any, default_count: float) -> tuple[torch.Tensor | float, float | torch.Tensor]:
    """A stage's metric value -> (sum, count).

    A scalar (tensor or number) is a mean over the rank's batch, weighted by ``default_count``
    (the per-rank batch size); a ``(sum, count)`` pair is taken as is, for metrics whose natural
    denominator is not the batch (voxel accuracy, codebook usage per scale, ...).
    """
    if isinstance(value, tuple):
        if len(value) != 2:
            raise ValueError(f"a metric given as a tuple must be (sum, count), got {len(value)} items")
        s, c = value
        return (s.detach().float() if isinstance(s, torch.Tensor) else float(s)), (
            c.detach().float() if isinstance(c, torch.Tensor) else float(c)
        )
    if isinstance(value, torch.Tensor):
        if value.numel() != 1:
            raise ValueError(f"a metric must be a scalar or a (sum, count) pair, got a tensor of shape {tuple(value.shape)}")
        return value.detach().float().reshape(()) * default_count, float(default_count)
    if isinstance(value, numbers.Number):
        return float(value) * default_count, float(default_count)
    raise ValueError(f"a metric must be a number, a scalar tensor or a (sum, count) pair, got {type(value).__name__}")


class MetricWindow:
    """Sums and counts of named metrics since the last :meth:`reduce`."""

    def __init__(self) -> None:
        self.sums: dict[str, Any] = {}
        self.counts: dict[str, Any] = {}

    def add(self, metrics: Mapping[str, Any], default_count: float) -> None:
        for k, v in metrics.items():
            s, c = metric_sum_count(v, default_count)
            self.sums[k] = self.sums.get(k, 0.0) + s
            self.counts[k] = self.counts.get(k, 0.0) + c

    def reduce(self, device: torch.device, clear: bool = True) -> dict[str, float]:
        """All-reduce sums and counts over ranks, return the means; ``clear`` empties the window.

        Every rank must call it. Ranks may hold different keys (e.g. a validation shard with no
        batches): the key sets are merged first, a key a rank lacks counts 0 there.
        """
        keys = sorted(set().union(*all_gather_objects(sorted(self.sums))))
        if not keys:
            return {}

        def col(d: dict[str, Any]) -> torch.Tensor:
            return torch.stack(
                [torch.as_tensor(d.get(k, 0.0), dtype=torch.float64, device=device).reshape(()) for k in keys]
            )

        sums, counts = col(self.sums), col(self.counts)
        packed = all_reduce_sum(torch.cat([sums, counts]))
        vals = packed.cpu().tolist()
        n = len(keys)
        if clear:
            self.sums.clear()
            self.counts.clear()
        return {k: (vals[i] / vals[n + i] if vals[n + i] else math.nan) for i, k in enumerate(keys)}

    # the window is part of a checkpoint, so that the first log line after a resume equals the
    # uninterrupted run's
    def state_dict(self) -> dict[str, Any]:
        def plain(x: Any) -> Any:
            return x.detach().cpu() if isinstance(x, torch.Tensor) else float(x)

        return {"sums": {k: plain(v) for k, v in self.sums.items()}, "counts": {k: plain(v) for k, v in self.counts.items()}}

    def load_state_dict(self, state: Mapping[str, Any], device: torch.device) -> None:
        def back(x: Any) -> Any:
            return x.to(device) if isinstance(x, torch.Tensor) else float(x)

        self.sums = {k: back(v) for k, v in state.get("sums", {}).items()}
        self.counts = {k: back(v) for k, v in state.get("counts", {}).items()}


_FIXED = ("step", "split")


class CsvLog:
    """``metrics.csv``: rows ``step, split, <metrics...>``, appended; safe to reopen on resume."""

    def __init__(self, path: str | Path, resume_step: int | None = None) -> None:
        self.path = Path(path)
        self.columns: list[str] = list(_FIXED)
        self.rows: list[dict[str, str]] = []
        if self.path.is_file():
            if resume_step is None:
                raise ValueError(f"{self.path}: already exists and the run is not resuming")
            self._load()
            kept = [r for r in self.rows if _row_step(r, self.path) <= resume_step]
            if len(kept) != len(self.rows):
                self.rows = kept
                self._rewrite()

    def _load(self) -> None:
        text = self.path.read_text()
        reader = csv.DictReader(io.StringIO(text))
        if reader.fieldnames is None or list(reader.fieldnames[:2]) != list(_FIXED):
            raise ValueError(f"{self.path}: not a metrics log (expected columns starting with step, split)")
        self.columns = list(reader.fieldnames)
        self.rows = [dict(r) for r in reader]

    def _rewrite(self) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.columns, restval="", lineterminator="\n")
        w.writeheader()
        w.writerows(self.rows)
        atomic_write_text(self.path, buf.getvalue())

    def log(self, step: int, split: str, metrics: Mapping[str, float]) -> None:
        row = {"step": str(int(step)), "split": split}
        row.update({k: _fmt(v) for k, v in metrics.items()})
        new = [k for k in metrics if k not in self.columns]
        self.rows.append(row)
        if new or not self.path.is_file():
            self.columns.extend(new)
            self._rewrite()  # the header changes: rewrite the whole (small) file atomically
        else:
            buf = io.StringIO()
            csv.DictWriter(buf, fieldnames=self.columns, restval="", lineterminator="\n").writerow(row)
            with open(self.path, "a") as f:
                f.write(buf.getvalue())


def _row_step(row: Mapping[str, str], path: Path) -> int:
    try:
        return int(row["step"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: a row has no integer step: {dict(row)}") from None


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)
    return str(v)


class TensorBoardLog:
    """Scalars to ``RUN_DIR/tb`` (rank 0 only); ``purge_step`` drops events past the resume point."""

    def __init__(self, log_dir: str | Path, resume_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter  # imported lazily: it pulls in tensorboard

        self.writer = SummaryWriter(
            log_dir=str(log_dir), purge_step=(resume_step + 1) if resume_step is not None else None
        )

    def log(self, step: int, split: str, metrics: Mapping[str, float]) -> None:
        for k, v in metrics.items():
            if isinstance(v, numbers.Number) and math.isfinite(float(v)):
                self.writer.add_scalar(f"{split}/{k}", float(v), global_step=int(step))

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()
