"""Shared evaluation plumbing: window datasets per protocol, rank sharding, the batch loop.

Sharding: under torch.distributed each rank takes windows ``rank, rank + W, ...``
(:class:`occtens.distributed.ShardSampler`, no padding: torch's DistributedSampler repeats windows
to even the ranks out, which would count them twice).
Accumulators are all-reduced afterwards, so the result is the single-process result exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import torch
from torch.utils.data import DataLoader, Dataset, Subset
from tqdm import tqdm

from occtens.data.labels import CAMERA_MASK_RULE
from occtens.data.windows import OccWindows, collate_windows
from occtens.distributed import ShardSampler, all_gather_objects, all_reduce_sum, rank_world

__all__ = [
    "PROTOCOLS",
    "EvalConfig",
    "make_windows",
    "PoseWindows",
    "collate_pose_windows",
    "iterate_batches",
    "count_all",
    "headline_indices",
    "index_step_seconds",
    "scene_groups",
    "all_scene_names",
    "input_report",
]

PROTOCOLS = ("occworld", "dome")
# the keyframe interval an evaluation accepts, seconds: the index's own is measured to the
# millisecond (index_step_seconds), and no occupancy dataset labels fewer than one frame a minute;
# outside it (inf, 1e-300) no step falls on 1 / 2 / 3 s and every figure of the report is empty
MIN_STEP_SECONDS = 0.001
MAX_STEP_SECONDS = 60.0


@dataclass
class EvalConfig:
    """What window set is evaluated and how it is loaded."""

    protocol: str = "occworld"
    history: int = 4
    future: int = 6
    camera_mask: bool = False
    batch_size: int = 1
    num_workers: int = 0
    step_seconds: float = 0.5  # keyframe interval (nuScenes / Occ3D: 2 Hz)
    keyframe_stride: int = 1  # the index's: which source frames it keeps (Occ3D-Waymo at 2 Hz: 5)
    label_format: str = "occ3d"  # the index's: names what the camera mask is in reports

    def validate(self) -> "EvalConfig":
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"EvalConfig.protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if self.history < 1:
            raise ValueError(f"EvalConfig.history must be >= 1, got {self.history}")
        if self.future < 1:
            raise ValueError(f"EvalConfig.future must be >= 1, got {self.future}")
        if self.batch_size < 1:
            raise ValueError(f"EvalConfig.batch_size must be >= 1, got {self.batch_size}")
        if self.num_workers < 0:
            raise ValueError(f"EvalConfig.num_workers must be >= 0, got {self.num_workers}")
        if not (math.isfinite(self.step_seconds) and MIN_STEP_SECONDS <= self.step_seconds <= MAX_STEP_SECONDS):
            raise ValueError(f"EvalConfig.step_seconds must be a finite number of seconds within "
                             f"[{MIN_STEP_SECONDS:g}, {MAX_STEP_SECONDS:g}], got {self.step_seconds}")
        if self.keyframe_stride < 1:
            raise ValueError(f"EvalConfig.keyframe_stride must be >= 1, got {self.keyframe_stride}")
        if self.label_format not in CAMERA_MASK_RULE:
            raise ValueError(f"EvalConfig.label_format must be one of {sorted(CAMERA_MASK_RULE)}, "
                             f"got {self.label_format!r}")
        return self

    def headline_ok(self) -> bool:
        """Whether any of the 1 / 2 / 3 s headline horizons falls on a future step (not at 10 Hz
        with 6 future frames: a Waymo index written without a keyframe stride)."""
        return bool(headline_indices(self.future, self.step_seconds))

    @property
    def protocol_name(self) -> str:
        """The protocol as named in outputs, e.g. ``occworld`` or ``dome+camera-mask``."""
        return self.protocol + ("+camera-mask" if self.camera_mask else "")


def make_windows(index: Any, split: str | None, cfg: EvalConfig, load_masks: bool | None = None,
                 input_index: Any = None, input_where: str = "--input-data") -> Dataset:
    """The protocol's window set: every stride-1 window (occworld) or each scene's first (dome).

    ``input_index``: the history frames' labels come from this index (occupancy predicted by another
    model, matched by scene and token; the "-F" rows), targets and masks from ``index``."""

    cfg.validate()
    return OccWindows(
        index,
        split,
        history=cfg.history,
        future=cfg.future,
        stride=1,
        starts="all" if cfg.protocol == "occworld" else "first",
        load_masks=cfg.camera_mask if load_masks is None else load_masks,
        # stride-1 windows share H + F - 1 frames with their neighbour: a small LRU of decoded
        # frames (per loader worker) decodes each label file about once instead of H + F times
        cache=max(32, 3 * (cfg.history + cfg.future)),
        history_index=input_index,
        history_where=input_where,
    )


def iterate_batches(
    dataset: Dataset,
    batch_size: int = 1,
    num_workers: int = 0,
    collate_fn: Callable[[list], dict] | None = None,
    progress: bool = True,
    desc: str = "eval",
) -> Iterator[dict[str, Any]]:
    """This rank's share of ``dataset`` in batches, with a tqdm bar on rank 0."""
    if collate_fn is None:
        collate_fn = collate_windows
    rank, world = rank_world()
    shard = Subset(dataset, list(ShardSampler(len(dataset), world, rank)))
    loader = DataLoader(shard, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate_fn)

    bar = tqdm(total=len(shard), desc=desc, unit="win", disable=not progress or rank != 0, dynamic_ncols=True)
    try:
        for batch in loader:
            yield batch
            bar.update(int(batch["traj"].shape[0]))
    finally:
        bar.close()


def count_all(n: int) -> int:
    """Sum an int over ranks."""
    return int(all_reduce_sum(torch.tensor([n], dtype=torch.int64))[0])


def headline_indices(future: int, step_seconds: float, seconds: tuple[float, ...] = (1.0, 2.0, 3.0)) -> dict[str, int]:
    """{"1s": future index, ...} for the horizons that fall exactly on a future step (1, 3, 5 at 2 Hz)."""
    out: dict[str, int] = {}
    for s in seconds:
        k = round(s / step_seconds) - 1
        if 0 <= k < future and abs((k + 1) * step_seconds - s) < 1e-6:
            out[f"{s:g}s"] = k
    return out


def index_step_seconds(index: Any, override: float | None = None) -> float:
    """The keyframe interval an evaluation of ``index`` uses: ``override`` when given, else the
    median interval of the index's timestamps (0.5 s for an index with no consecutive frames)."""
    if override is not None:
        return float(override)
    import numpy as np

    dts = [b.timestamp - a.timestamp for s in index.scenes for a, b in zip(s.frames, s.frames[1:])]
    if not dts:
        return 0.5
    return round(float(np.median(dts)) / 1e6, 3)


def input_report(input_data: Any, dataset: Any) -> dict[str, Any]:
    """The report keys that say where the history frames came from: ``input`` (``ground truth`` or
    ``predicted occupancy (PATH)``), ``input_data`` (PATH or None) and, for a predicted source,
    ``input_frames_matched`` (distinct history frames of the split's windows matched: the same on every rank)."""
    if input_data is None:
        return {"input": "ground truth", "input_data": None}
    return {"input": f"predicted occupancy ({input_data})", "input_data": str(input_data),
            "input_frames_matched": int(getattr(dataset, "history_matched", 0))}


def report_header(cfg: EvalConfig, num_windows: int) -> dict[str, Any]:
    """The keys every evaluation report starts with: protocol, window sizes, the data's frame step
    (``frame_seconds``, and ``keyframe_stride``: which source frames the index kept), step times,
    headlines, and with the camera mask which label members it is."""
    out = {
        "protocol": cfg.protocol_name,
        "history": cfg.history,
        "future": cfg.future,
        "num_windows": int(num_windows),
        "keyframe_stride": cfg.keyframe_stride,
        "frame_seconds": cfg.step_seconds,
        "step_seconds": [round((k + 1) * cfg.step_seconds, 6) for k in range(cfg.future)],
        "headline_steps": headline_indices(cfg.future, cfg.step_seconds),
    }
    if cfg.camera_mask:
        out["camera_mask_rule"] = CAMERA_MASK_RULE[cfg.label_format]
    return out


class PoseWindows(Dataset):
    """The windows of :class:`occtens.data.windows.OccWindows` without any label file read.

    Planning baselines need only poses, trajectories and agent boxes; this lets them (and the
    planning metric itself) run on an index whose label files are absent, e.g. the one converted
    from the nuScenes fixture pickle. Items follow contract 4 minus ``labels`` / masks, built with
    the same data-layer functions, and the window list is OccWindows' own.
    """

    def __init__(self, index: Any, split: str | None, cfg: EvalConfig, input_index: Any = None,
                 input_where: str = "--input-data"):

        cfg.validate()
        # a predicted-input index is matched (so a report counts its frames) though no label is read
        self._w = OccWindows(index, split, history=cfg.history, future=cfg.future, stride=1,
                             starts="all" if cfg.protocol == "occworld" else "first",
                             history_index=input_index, history_where=input_where)
        self.index = index
        self.history_matched = self._w.history_matched

    def __len__(self) -> int:
        return len(self._w)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self._w.window_meta(i)


def collate_pose_windows(items: list[dict[str, Any]]) -> dict[str, Any]:
    """collate_windows for PoseWindows items: it stacks only the keys present (no labels here)."""

    return collate_windows(items)


def scene_groups(batch: dict[str, Any]) -> list[tuple[str, list[int]]] | None:
    """[(scene, batch rows of that scene), ...] in first-seen order, or None for a batch that does not
    name its windows' scenes (then no per-scene statistics, and no bootstrap interval, are kept)."""
    names = batch.get("scene")
    if names is None:
        return None
    groups: dict[str, list[int]] = {}
    for b, name in enumerate(names):
        groups.setdefault(str(name), []).append(b)
    return list(groups.items())


def all_scene_names(local: Any) -> list[str]:
    """The sorted union over ranks of the scene names each rank evaluated: the one order every
    rank stacks its per-scene counts in before they are all-reduced (and the bootstrap's order)."""
    return sorted({str(n) for names in all_gather_objects(sorted(local)) for n in names})
