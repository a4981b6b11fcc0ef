"""``occtens eval forecast|planning`` from Python: :func:`evaluate` a predictor over a scene index.

The same window sets (:func:`occtens.eval.loop.make_windows`), the same evaluation loops
(:func:`occtens.eval.forecast.evaluate_forecast`, :func:`occtens.eval.planning.evaluate_planning`)
and the same report dicts as the CLI writes to FILE.json; only the arguments come from Python.

:class:`EvalOptions` says what is evaluated. Its ``windows``: ``None`` every window of the
protocol, an int N a deterministic subset (:func:`spread_positions`: N windows spread evenly over
the split, the first included), or explicit ``(scene, start)`` pairs (e.g. a subset recorded
earlier, found again in an index that holds only some of the scenes). Every report says which it
was (``"windows"``: ``"all"`` or the pairs), so a figure is never read as the whole split's when
it is a subset's.

Asked for forecasting and planning together, the predictor runs once per window: the planning
pass scores the trajectories the forecasting pass produced (a :class:`Replay`; a predictor's
output is a function of its window: the world model's sampling generator is seeded per call),
which halves the cost of a world model's evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import torch
from torch.utils.data import Dataset, Subset

from occtens.data.index import check_pose_sanity
from occtens.eval.batch import pose_kind
from occtens.eval.forecast import evaluate_forecast
from occtens.eval.loop import EvalConfig, PoseWindows, collate_pose_windows, index_step_seconds, make_windows
from occtens.eval.planning import evaluate_planning

__all__ = ["TASKS", "EvalOptions", "Replay", "evaluate", "window_config", "spread_positions", "select_windows"]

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


class Replay:
    """A predictor that gives back, window by window, what another predictor output in an earlier
    pass over the same windows, so that a second evaluation of them costs no second generation.

    :meth:`record` (an ``on_batch`` of :func:`~occtens.eval.forecast.evaluate_forecast`) keeps
    ``out[source]`` of each window as output ``key``, for each ``key: source`` of ``outputs``
    (default: the trajectory); :meth:`predict` stacks them again. An output no window recorded is
    left out (a predictor without trajectories: the planning evaluation says so); a window that was
    not recorded is refused. Declares the predictor's pose kind, so an evaluation sees the same
    view of each window.
    """

    def __init__(self, predictor: Any, outputs: Mapping[str, str] | None = None, *, name: str | None = None,
                 needs_occupancy: bool = False) -> None:
        self.inner = predictor
        self.outputs = dict(outputs or {"traj": "traj"})
        self.name = name or getattr(predictor, "name", type(predictor).__name__)
        self.poses = pose_kind(predictor)
        self.needs_occupancy = needs_occupancy  # False: planning reads no label file
        self._kept: dict[str, dict[tuple[str, int], torch.Tensor]] = {key: {} for key in self.outputs}

    def record(self, batch: dict[str, Any], out: dict[str, Any]) -> None:
        windows = list(zip(batch["scene"], batch["start"].tolist()))
        for key, source in self.outputs.items():
            if source in out:
                for b, (scene, start) in enumerate(windows):
                    self._kept[key][(scene, int(start))] = torch.as_tensor(out[source][b])

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        windows = list(zip(batch["scene"], batch["start"].tolist()))
        got = {}
        for key, kept in self._kept.items():
            if not kept:
                continue
            missing = [w for w in windows if w not in kept]
            if missing:
                raise RuntimeError(f"window {missing[0]} was not recorded by the earlier pass ({key!r})")
            got[key] = torch.stack([kept[w] for w in windows])
        return got


def window_config(predictor: Any, index: Any) -> EvalConfig:
    """The config :func:`evaluate` uses when given none, as ``occtens eval`` defaults: the window a
    world model was trained for (its config's history / future; 4 + 6 for a baseline), the index's
    median keyframe interval, its keyframe stride and label format (which the report's header
    records, as ``occtens eval`` writes them), the OccWorld protocol, batches of 1."""
    cfg = getattr(getattr(predictor, "model", None), "cfg", None)
    history, future = int(getattr(cfg, "history", 4)), int(getattr(cfg, "future", 6))
    return EvalConfig(history=history, future=future, step_seconds=index_step_seconds(index),
                      keyframe_stride=index.keyframe_stride, label_format=index.label_format).validate()


@dataclass
class EvalOptions:
    """What :func:`evaluate` runs: the tasks, which windows of which split (module docstring), and
    the window config: None is :func:`window_config` (the predictor's window, the index's step).

    A separate record rather than more :class:`EvalConfig` fields: an EvalConfig always names a
    window (its defaults 4 + 6 at 0.5 s would override the model's own), and the split, the subset
    and the tasks are this function's choice, not how a window set is loaded.
    """

    tasks: Sequence[str] = ("forecast",)
    split: str = "val"
    windows: int | Sequence[Sequence[Any]] | None = None
    config: EvalConfig | None = None
    progress: bool = False

    def validate(self) -> "EvalOptions":
        tasks = tuple(self.tasks)
        if not tasks or set(tasks) - set(TASKS) or len(set(tasks)) != len(tasks):
            raise ValueError(f"tasks must be distinct names from {TASKS}, got {tasks}")
        return self


def evaluate(predictor: Any, index: Any, options: EvalOptions | None = None) -> dict[str, dict[str, Any]]:
    """Evaluate ``predictor`` on a split of ``index`` (a :class:`~occtens.data.index.SceneIndex`):
    ``{task: report}`` for each task of ``options`` ("forecast", "planning"), the reports of
    ``occtens eval forecast|planning`` plus ``"split"`` and ``"windows"`` (module docstring).
    ``options`` None: forecasting on every val window, in the predictor's own window.
    """
    opts = (options or EvalOptions()).validate()
    tasks = tuple(opts.tasks)
    check_pose_sanity(index)  # as `occtens eval`: no figure from finite but absurd poses or ego jumps
    cfg = (opts.config or window_config(predictor, index)).validate()
    reports: dict[str, dict[str, Any]] = {}
    planner = predictor
    if "forecast" in tasks:
        ds, record = select_windows(make_windows(index, opts.split, cfg), opts.windows)
        _nonempty(ds, opts.split, cfg)
        replay = Replay(predictor) if "planning" in tasks else None
        reports["forecast"] = evaluate_forecast(predictor, ds, index.grid, cfg, progress=opts.progress,
                                                on_batch=replay.record if replay else None)
        reports["forecast"].update({"split": opts.split, "windows": record})
        planner = replay or predictor
    if "planning" in tasks:
        reports["planning"] = _planning(planner, index, cfg, opts)
    return {t: reports[t] for t in tasks}


def _planning(planner: Any, index: Any, cfg: EvalConfig, opts: EvalOptions) -> dict[str, Any]:
    """The planning report of ``planner`` on the windows of ``opts``, read without label files
    where the planner needs none (pose-only planners, the replay of a forecasting pass)."""
    if getattr(planner, "needs_occupancy", True):
        ds, collate = make_windows(index, opts.split, cfg, load_masks=False), None
    else:
        ds, collate = PoseWindows(index, opts.split, cfg), collate_pose_windows
    ds, record = select_windows(ds, opts.windows)
    _nonempty(ds, opts.split, cfg)
    report = evaluate_planning(planner, ds, cfg, collate_fn=collate, progress=opts.progress)
    report.update({"split": opts.split, "windows": record})
    return report


def _nonempty(ds: Dataset, split: str, cfg: EvalConfig) -> None:
    if len(ds) == 0:
        raise ValueError(f"split {split!r} has no window of {cfg.history}+{cfg.future} frames")
