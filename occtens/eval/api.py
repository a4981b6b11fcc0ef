"""``occtens eval forecast|planning`` from Python: :func:`evaluate` a predictor over a scene index.

The same window sets (:func:`occtens.eval.loop.make_windows`), the same evaluation loops
(:func:`occtens.eval.forecast.evaluate_forecast`, :func:`occtens.eval.planning.evaluate_planning`)
and the same report dicts as the CLI writes to FILE.json; only the arguments come from Python.

``windows`` picks what is evaluated: ``None`` every window of the protocol, an int N a
deterministic subset (:func:`spread_positions`: N windows spread evenly over the split, the
first included), or explicit ``(scene, start)`` pairs (e.g. a subset recorded earlier, found
again in an index that holds only some of the scenes). Every report says which it was
(``"windows"``: ``"all"`` or the pairs), so a figure is never read as the whole split's when
it is a subset's.

Asked for forecasting and planning together, the predictor runs once per window: the planning
pass scores the trajectories the forecasting pass produced (a predictor's output is a function
of its window: the world model's sampling generator is seeded per call), which halves the cost
of a world model's evaluation.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from torch.utils.data import Dataset, Subset

from occtens.data.index import check_pose_sanity
from occtens.eval.batch import pose_kind
from occtens.eval.forecast import evaluate_forecast
from occtens.eval.loop import EvalConfig, PoseWindows, collate_pose_windows, index_step_seconds, make_windows
from occtens.eval.planning import evaluate_planning

__all__ = ["TASKS", "evaluate", "spread_positions", "select_windows"]

TASKS = ("forecast", "planning")


def spread_positions(total: int, n: int) -> list[int]:
    """``n`` of ``range(total)`` spread evenly, the first included: ``floor(i * total / n)``.

    All of them when ``n >= total``. Deterministic, so a subset named by its size is one set.
    """
    if n < 1:
        raise ValueError(f"a subset needs n >= 1, got {n}")
    if n >= total:
        return list(range(total))
    return [i * total // n for i in range(n)]


def select_windows(dataset: Any, windows: int | Sequence[Sequence[Any]] | None) -> tuple[Dataset, Any]:
    """(the windows of ``dataset`` to evaluate, their record for the report: ``"all"`` or [[scene, start], ...]).

    ``dataset`` is an :class:`~occtens.data.windows.OccWindows` (or :class:`PoseWindows`); an
    explicit pair that is not one of its windows is refused, naming it.
    """
    if windows is None:
        return dataset, "all"
    base = getattr(dataset, "_w", dataset)  # PoseWindows wraps its OccWindows
    keys = [(base.scenes[si].name, int(start)) for si, start in base.windows]
    if isinstance(windows, int):
        pos = spread_positions(len(keys), windows)
    else:
        where = {k: i for i, k in enumerate(keys)}
        pos = []
        for w in windows:
            scene, start = str(w[0]), int(w[1])
            if (scene, start) not in where:
                raise ValueError(f"window ({scene!r}, start {start}) is not in split {base.split!r} "
                                 f"({len(keys)} windows of {base.history}+{base.future} frames)")
            pos.append(where[(scene, start)])
    return Subset(dataset, pos), [[keys[p][0], keys[p][1]] for p in pos]


class _Replay:
    """The predictor for the planning pass after a forecasting pass: it records each window's
    trajectory while forecasting (:meth:`record`) and gives it back when planning, so the
    predictor runs once per window. Declares the predictor's pose kind, so planning sees the
    same view of each window."""

    needs_occupancy = False  # the planning pass reads no label file

    def __init__(self, predictor: Any) -> None:
        self.inner = predictor
        self.name = getattr(predictor, "name", type(predictor).__name__)
        self.poses = pose_kind(predictor)
        self._traj: dict[tuple[str, int], torch.Tensor] = {}

    def record(self, batch: dict[str, Any], out: dict[str, torch.Tensor]) -> None:
        if "traj" in out:
            for b, (scene, start) in enumerate(zip(batch["scene"], batch["start"].tolist())):
                self._traj[(scene, int(start))] = torch.as_tensor(out["traj"][b])

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        keys = list(zip(batch["scene"], batch["start"].tolist()))
        if not self._traj:  # a predictor without trajectories: evaluate_planning says so
            return {}
        missing = [k for k in keys if k not in self._traj]
        if missing:
            raise RuntimeError(f"planning window {missing[0]} was not forecast first")
        return {"traj": torch.stack([self._traj[k] for k in keys])}


def _window_sizes(predictor: Any, history: int | None, future: int | None) -> tuple[int, int]:
    """The window a world model was trained for (its config's history / future), else 4 + 6."""
    cfg = getattr(getattr(predictor, "model", None), "cfg", None)
    h = history if history is not None else getattr(cfg, "history", 4)
    f = future if future is not None else getattr(cfg, "future", 6)
    return int(h), int(f)


def evaluate(predictor: Any, index: Any, tasks: Sequence[str] = ("forecast",), *, split: str = "val",
             windows: int | Sequence[Sequence[Any]] | None = None, protocol: str = "occworld",
             history: int | None = None, future: int | None = None, camera_mask: bool = False,
             batch_size: int = 1, step_seconds: float | None = None, progress: bool = False) -> dict[str, dict[str, Any]]:
    """Evaluate ``predictor`` on ``split`` of ``index`` (a :class:`~occtens.data.index.SceneIndex`):
    ``{task: report}`` for each of ``tasks`` ("forecast", "planning"), the reports of
    ``occtens eval forecast|planning`` plus ``"split"`` and ``"windows"`` (module docstring).

    ``history`` / ``future`` default to the world model's own (4 + 6 for a baseline);
    ``step_seconds`` to the index's median keyframe interval, as on the command line.
    """
    tasks = tuple(tasks)
    if not tasks or set(tasks) - set(TASKS) or len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks must be distinct names from {TASKS}, got {tasks}")
    H, F = _window_sizes(predictor, history, future)
    check_pose_sanity(index)  # as `occtens eval`: no figure from finite but absurd poses or ego jumps
    cfg = EvalConfig(protocol=protocol, history=H, future=F, camera_mask=camera_mask, batch_size=batch_size,
                     step_seconds=index_step_seconds(index, step_seconds)).validate()
    reports: dict[str, dict[str, Any]] = {}
    planner = predictor
    if "forecast" in tasks:
        ds, record = select_windows(make_windows(index, split, cfg), windows)
        _nonempty(ds, split, cfg)
        replay = _Replay(predictor) if "planning" in tasks else None
        reports["forecast"] = evaluate_forecast(predictor, ds, index.grid, cfg, progress=progress,
                                                on_batch=replay.record if replay else None)
        reports["forecast"].update({"split": split, "windows": record})
        planner = replay or predictor
    if "planning" in tasks:
        if getattr(planner, "needs_occupancy", True):
            ds, collate = make_windows(index, split, cfg, load_masks=False), None
        else:  # pose-only planners, and the replay of the forecasting pass: no label file is read
            ds, collate = PoseWindows(index, split, cfg), collate_pose_windows
        ds, record = select_windows(ds, windows)
        _nonempty(ds, split, cfg)
        reports["planning"] = evaluate_planning(planner, ds, cfg, collate_fn=collate, progress=progress)
        reports["planning"].update({"split": split, "windows": record})
    return {t: reports[t] for t in tasks}


def _nonempty(ds: Dataset, split: str, cfg: EvalConfig) -> None:
    if len(ds) == 0:
        raise ValueError(f"split {split!r} has no window of {cfg.history}+{cfg.future} frames")
