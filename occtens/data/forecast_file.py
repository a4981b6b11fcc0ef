"""The forecast file (contract 6): one npz holding a prediction, optionally its GT and history.

Evaluations and the world model write it; ``occtens render`` reads it to draw GT-vs-prediction
panels. Keys::

    pred       (F, X, Y, Z) uint8   predicted future labels
    gt         (F, X, Y, Z) uint8   optional ground-truth future
    history    (H, X, Y, Z) uint8   optional input frames (the last one is "t0")
    traj_pred  (F, 2) float32       optional predicted ego positions (m) in the t0 ego frame
    traj_gt    (F, 2) float32       optional GT ego positions
    grid       str (0-d)            GridSpec.to_dict() as JSON, so the file is self-describing
    meta       str (0-d)            optional JSON object (model, scene, start, dt, ...)

Strings are stored as numpy unicode scalars, so the file loads with ``allow_pickle=False``.
Writes are atomic (temp file + fsync + rename).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from occtens.grid import OCC3D_NUSCENES, GridSpec, get_grid
from occtens.io import atomic_save_npz

__all__ = ["Forecast", "ForecastError", "save_forecast", "load_forecast", "is_forecast_file"]

_LABEL_KEYS = ("pred", "gt", "history")
_TRAJ_KEYS = ("traj_pred", "traj_gt")


class ForecastError(ValueError):
    """A forecast file (or the arrays for one) that breaks contract 6; the message names the file."""


@dataclass
class Forecast:
    """The contents of a forecast file (arrays as numpy; optional ones are ``None``)."""

    pred: np.ndarray  # (F, X, Y, Z) uint8
    grid: GridSpec
    gt: np.ndarray | None = None  # (F, X, Y, Z) uint8
    history: np.ndarray | None = None  # (H, X, Y, Z) uint8
    traj_pred: np.ndarray | None = None  # (F, 2) float32
    traj_gt: np.ndarray | None = None  # (F, 2) float32
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def num_future(self) -> int:
        return int(self.pred.shape[0])


def _as_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor, possibly on an accelerator
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _check_labels(a: np.ndarray, key: str, grid: GridSpec, where: str, strict_dtype: bool) -> np.ndarray:
    if a.ndim != 4 or tuple(a.shape[1:]) != tuple(grid.shape):
        extra = " (save one sample per file: index the batch first)" if a.ndim == 5 else ""
        raise ForecastError(
            f"{where}: '{key}' must have shape (T, {', '.join(map(str, grid.shape))}) for grid {grid.name}, "
            f"got {a.shape}{extra}"
        )
    if strict_dtype and a.dtype != np.uint8:
        raise ForecastError(f"{where}: '{key}' must be uint8, got {a.dtype}")
    if not np.issubdtype(a.dtype, np.integer):
        raise ForecastError(f"{where}: '{key}' must hold integer class ids, got dtype {a.dtype}")
    if a.size:
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or hi >= grid.num_classes:
            raise ForecastError(
                f"{where}: '{key}' has class id {hi if hi >= grid.num_classes else lo} outside "
                f"0..{grid.num_classes - 1} of grid {grid.name}"
            )
    return a.astype(np.uint8, copy=False)


def _check_traj(a: np.ndarray, key: str, F: int, where: str) -> np.ndarray:
    if a.shape != (F, 2):
        raise ForecastError(f"{where}: '{key}' must have shape ({F}, 2) (one x, y per future step), got {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise ForecastError(f"{where}: '{key}' must be finite numbers")
    return a.astype(np.float32, copy=False)


def _validate(fc: Forecast, where: str, strict_dtype: bool) -> Forecast:
    fc.pred = _check_labels(fc.pred, "pred", fc.grid, where, strict_dtype)
    F = fc.pred.shape[0]
    if F == 0:
        raise ForecastError(f"{where}: 'pred' has no future steps")
    if fc.gt is not None:
        fc.gt = _check_labels(fc.gt, "gt", fc.grid, where, strict_dtype)
        if fc.gt.shape != fc.pred.shape:
            raise ForecastError(f"{where}: 'gt' shape {fc.gt.shape} differs from 'pred' shape {fc.pred.shape}")
    if fc.history is not None:
        fc.history = _check_labels(fc.history, "history", fc.grid, where, strict_dtype)
    if fc.traj_pred is not None:
        fc.traj_pred = _check_traj(fc.traj_pred, "traj_pred", F, where)
    if fc.traj_gt is not None:
        fc.traj_gt = _check_traj(fc.traj_gt, "traj_gt", F, where)
    return fc


def save_forecast(
    path: str | Path,
    pred: Any,
    gt: Any = None,
    history: Any = None,
    grid: GridSpec | str = OCC3D_NUSCENES,
    traj_pred: Any = None,
    traj_gt: Any = None,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write one forecast (arrays or CPU/GPU tensors) atomically; returns the path.

    Label arrays may be any integer dtype with ids inside the grid; they are stored as uint8.
    ``meta`` is free-form JSON (e.g. ``{"model": "copy-last", "scene": ..., "dt": 0.5}``).
    """
    path = Path(path)
    where = str(path)
    if isinstance(grid, str):
        grid = get_grid(grid)
    fc = Forecast(
        pred=_as_numpy(pred),
        grid=grid,
        gt=None if gt is None else _as_numpy(gt),
        history=None if history is None else _as_numpy(history),
        traj_pred=None if traj_pred is None else _as_numpy(traj_pred),
        traj_gt=None if traj_gt is None else _as_numpy(traj_gt),
        meta=dict(meta or {}),
    )
    _validate(fc, where, strict_dtype=False)
    try:
        meta_json = json.dumps(fc.meta)
    except (TypeError, ValueError) as e:
        raise ForecastError(f"{where}: meta is not JSON-serialisable ({e})") from None
    arrays: dict[str, np.ndarray] = {"pred": fc.pred, "grid": np.array(json.dumps(grid.to_dict())), "meta": np.array(meta_json)}
    for k in ("gt", "history", "traj_pred", "traj_gt"):
        v = getattr(fc, k)
        if v is not None:
            arrays[k] = v
    return atomic_save_npz(path, **arrays)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: forecast file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
        raise ForecastError(f"{path}: not a readable npz file ({type(e).__name__}: {e})") from None


def is_forecast_file(path: str | Path) -> bool:
    """True when ``path`` is an npz with a ``pred`` entry (cheap: reads only the zip directory)."""
    try:
        with zipfile.ZipFile(path) as z:
            return "pred.npy" in z.namelist()
    except (zipfile.BadZipFile, OSError):
        return False


def load_forecast(path: str | Path) -> Forecast:
    """Read and validate a forecast file; errors name the file and the missing or bad key."""
    path = Path(path)
    where = str(path)
    d = _read_npz(path)
    for k in ("pred", "grid"):
        if k not in d:
            raise ForecastError(f"{where}: missing key '{k}' (a forecast file has {sorted(d)}; see contract 6)")
    try:
        grid = GridSpec.from_dict(json.loads(str(d["grid"])))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ForecastError(f"{where}: 'grid' is not a GridSpec JSON string ({type(e).__name__}: {e})") from None
    meta: dict[str, Any] = {}
    if "meta" in d:
        try:
            meta = json.loads(str(d["meta"]))
        except json.JSONDecodeError as e:
            raise ForecastError(f"{where}: 'meta' is not JSON ({e})") from None
        if not isinstance(meta, dict):
            raise ForecastError(f"{where}: 'meta' must be a JSON object")
    fc = Forecast(
        pred=d["pred"],
        grid=grid,
        gt=d.get("gt"),
        history=d.get("history"),
        traj_pred=d.get("traj_pred"),
        traj_gt=d.get("traj_gt"),
        meta=meta,
    )
    return _validate(fc, where, strict_dtype=True)
