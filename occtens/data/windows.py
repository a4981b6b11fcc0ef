"""Torch datasets over the scene index (contract 4): H+F frame windows and single frames.

:class:`OccWindows` yields windows of ``history + future`` consecutive frames of one scene,
starting every ``stride`` frames (``starts="all"``, the OccWorld protocol) or once per scene at its
first frame (``starts="first"``, the DOME protocol). Scenes shorter than a window are skipped.
Item (T = H + F)::

    labels            uint8   (T, X, Y, Z)
    mask_camera/lidar uint8   (T, X, Y, Z)   only with load_masks=True
    rel_motion        float32 (T, 3)  (dx, dy, dtheta) of frame t in frame t-1's ego frame; for the
                                      window's first frame relative to the scene's previous frame
                                      (zeros and rel_motion_valid False at a scene's first frame)
    rel_motion_valid  bool    (T,)
    traj              float32 (F, 2)  positions of the future frames in the ego frame of frame H-1
    traj_valid        bool    (F,)
    ego2global        float64 (T, 4, 4)
    agents            list of T float32 (N_t, 8) [x, y, z, length, width, height, yaw, label] in the
                      ego frame of frame H-1, or None when any frame of the window has no boxes
    scene str, start int, tokens list[str], history int (H), future int (F)

Poses and relative motions are computed once per scene at construction; a ``__getitem__``
decodes the window's npz files (only the keys needed), stacks them and moves the window's agent
boxes into its reference frame (:meth:`OccWindows.window_meta` is the same without any label
file read). The optional cache keeps decoded uint8 arrays
per label file (``cache=True``: unbounded; ``cache=N``: at most N files, least recently used
evicted). It is per process: each DataLoader worker fills its own, and the cache is dropped when
the dataset is pickled to a spawned worker, so workers never share mutable state (memory is
therefore up to ``num_workers`` x the cache size).

Predicted input (the papers' "-F" rows): with ``history_index`` (an index of occupancy predicted
by another model, e.g. from cameras), the ``labels`` of the H history frames are read from it,
matched to the window's frames by scene name and frame token, while the future labels, every mask,
pose and agent box stay the ground truth of ``index``. Every history frame a window needs is
matched at construction (:class:`InputUnmatchedError` names the first one that is not), so an
evaluation never starts on a partial predicted source; ``history_matched`` counts the distinct
frames matched.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from occtens.data.index import Scene, SceneIndex
from occtens.data.labels import LabelFrame, load_labels
from occtens.data.poses import future_trajectory, invert_pose, relative_motions

__all__ = ["OccWindows", "OccFrames", "collate_windows", "collate_frames", "agents_in_frame", "InputUnmatchedError"]


class InputUnmatchedError(ValueError):
    """A history frame of a window that the predicted-input index has no frame for (or a grid mismatch)."""


def agents_in_frame(frame_agents: list, T_ref_global2ego: np.ndarray) -> np.ndarray:
    """Global-frame AgentBoxes -> (N, 8) float32 [x, y, z, l, w, h, yaw, label] in a reference ego frame."""
    if not frame_agents:
        return np.zeros((0, 8), dtype=np.float32)
    centers = np.array([a.center for a in frame_agents], dtype=np.float64)
    sizes = np.array([a.size for a in frame_agents], dtype=np.float64)
    yaws = np.array([a.yaw for a in frame_agents], dtype=np.float64)
    labels = np.array([a.label for a in frame_agents], dtype=np.float64)
    R = T_ref_global2ego[:3, :3]
    c = centers @ R.T + T_ref_global2ego[:3, 3]
    # rotate the heading vector (not just subtract yaws) so tilted poses stay correct
    head = np.stack([np.cos(yaws), np.sin(yaws), np.zeros_like(yaws)], axis=1) @ R.T
    yaw_ego = np.arctan2(head[:, 1], head[:, 0])
    out = np.concatenate([c, sizes, yaw_ego[:, None], labels[:, None]], axis=1)
    return out.astype(np.float32)


class _LabelCache:
    """Decoded label frames keyed by file path; bounded LRU when ``limit`` is an int."""

    def __init__(self, limit: int | None) -> None:
        self.limit = limit
        self.items: OrderedDict[str, LabelFrame] = OrderedDict()

    def get(self, key: str) -> LabelFrame | None:
        v = self.items.get(key)
        if v is not None and self.limit is not None:
            self.items.move_to_end(key)
        return v

    def put(self, key: str, value: LabelFrame) -> None:
        self.items[key] = value
        if self.limit is not None:
            while len(self.items) > self.limit:
                self.items.popitem(last=False)


class _LabelSource:
    """Shared decoding + caching for both datasets."""

    def __init__(self, index: SceneIndex, load_masks: bool, cache: bool | int) -> None:
        self.index = index
        self.load_masks = bool(load_masks)
        if cache is True:
            self._cache_limit: int | None = None
        elif cache is False or cache is None:
            self._cache_limit = 0
        else:
            if int(cache) < 0:
                raise ValueError(f"cache must be a bool or a non-negative int, got {cache!r}")
            self._cache_limit = int(cache)
        self._cache = _LabelCache(self._cache_limit) if self._cache_limit != 0 else None

    def load(self, frame) -> LabelFrame:
        path = str(self.index.label_file(frame))
        if self._cache is not None:
            hit = self._cache.get(path)
            if hit is not None:
                return hit
        lf = load_labels(path, self.index.label_format, self.index.grid, masks=self.load_masks)
        if self._cache is not None:
            self._cache.put(path, lf)
        return lf

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        if state["_cache"] is not None:  # a spawned worker starts with an empty cache of its own
            state["_cache"] = _LabelCache(self._cache_limit)
        return state


class OccWindows(Dataset):
    """Windows of ``history + future`` consecutive frames within scenes (see module docstring)."""

    def __init__(
        self,
        index: SceneIndex,
        split: str | None,
        history: int = 4,
        future: int = 6,
        stride: int = 1,
        starts: str = "all",
        load_masks: bool = False,
        cache: bool | int = False,
        history_index: SceneIndex | None = None,
        history_where: str = "predicted-input index",
    ) -> None:
        if history < 1:
            raise ValueError(f"OccWindows: history must be >= 1, got {history}")
        if future < 0:
            raise ValueError(f"OccWindows: future must be >= 0, got {future}")
        if stride < 1:
            raise ValueError(f"OccWindows: stride must be >= 1, got {stride}")
        if starts not in ("all", "first"):
            raise ValueError(f"OccWindows: starts must be 'all' or 'first', got {starts!r}")
        self.history, self.future, self.stride, self.starts = int(history), int(future), int(stride), starts
        self.split = split
        self._src = _LabelSource(index, load_masks, cache)
        self.scenes: list[Scene] = index.split_scenes(split)
        T = self.history + self.future
        self._poses: list[np.ndarray] = []
        self._rel: list[np.ndarray] = []
        self.windows: list[tuple[int, int]] = []  # (scene position, start frame)
        for si, scene in enumerate(self.scenes):
            P = scene.ego2global_array()
            self._poses.append(P)
            self._rel.append(relative_motions(P).astype(np.float32) if len(P) else np.zeros((0, 3), np.float32))
            if len(scene) < T:
                continue
            if starts == "first":
                self.windows.append((si, 0))
            else:
                self.windows.extend((si, s) for s in range(0, len(scene) - T + 1, self.stride))
        self._hist_src: _LabelSource | None = None
        self._hist_frames: list[dict[int, Any]] = []
        self.history_matched = 0
        if history_index is not None:
            self._match_history(history_index, history_where, cache)

    def _match_history(self, pred: SceneIndex, where: str, cache: bool | int) -> None:
        """Map every history frame of every window to its frame in ``pred`` (same scene, same token)."""
        if pred.grid.to_dict() != self.index.grid.to_dict():
            raise InputUnmatchedError(f"{where}: grid {pred.grid.name!r} {tuple(pred.grid.shape)} differs from the "
                                      f"evaluated index's {self.index.grid.name!r} {tuple(self.index.grid.shape)}")
        by_key = {(s.name, f.token): f for s in pred.scenes for f in s.frames}
        self._hist_frames = [{} for _ in self.scenes]
        for si, start in self.windows:
            scene, found = self.scenes[si], self._hist_frames[si]
            for t in range(start, start + self.history):
                if t in found:
                    continue
                frame = by_key.get((scene.name, scene.frames[t].token))
                if frame is None:
                    raise InputUnmatchedError(
                        f"{where}: no predicted frame for scene {scene.name} frame {t} (token "
                        f"{scene.frames[t].token}), a history frame of the window starting at frame {start}; "
                        f"{sum(map(len, self._hist_frames))} history frame(s) matched before it")
                found[t] = frame
        self.history_matched = sum(map(len, self._hist_frames))
        self._hist_src = _LabelSource(pred, False, cache)

    @property
    def index(self) -> SceneIndex:
        return self._src.index

    @property
    def load_masks(self) -> bool:
        return self._src.load_masks

    def __len__(self) -> int:
        return len(self.windows)

    def window_meta(self, i: int) -> dict[str, Any]:
        """Window ``i`` without reading any label file: every item key except labels / masks.

        For users that need only poses, trajectories and agents (planning baselines, pose-only
        indexes whose label files are absent); ``__getitem__`` is this plus the decoded labels.
        """
        if not -len(self) <= i < len(self):
            raise IndexError(f"OccWindows: window {i} out of range ({len(self)} windows)")
        si, start = self.windows[i]
        scene = self.scenes[si]
        H, F = self.history, self.future
        T = H + F
        frames = scene.frames[start : start + T]
        P = self._poses[si][start : start + T]
        rel = self._rel[si][start : start + T].copy()
        rel_valid = np.ones(T, dtype=bool)
        if start == 0:
            rel[0] = 0.0
            rel_valid[0] = False
        item: dict[str, Any] = {
            "rel_motion": rel,
            "rel_motion_valid": rel_valid,
            "traj": future_trajectory(P, H - 1, F).astype(np.float32),
            "traj_valid": np.ones(F, dtype=bool),
            "ego2global": P.copy(),
        }
        if any(f.agents is None for f in frames):
            item["agents"] = None
        else:
            ref = invert_pose(P[H - 1])
            item["agents"] = [agents_in_frame(f.agents, ref) for f in frames]
        item["scene"] = scene.name
        item["start"] = int(start)
        item["tokens"] = [f.token for f in frames]
        item["history"] = H
        item["future"] = F
        return item

    def __getitem__(self, i: int) -> dict[str, Any]:
        item = self.window_meta(i)
        si, start = self.windows[i]
        frames = self.scenes[si].frames[start : start + self.history + self.future]
        decoded = [self._src.load(f) for f in frames]
        labels = np.empty((len(frames), *self.index.grid.shape), dtype=np.uint8)
        for t, lf in enumerate(decoded):
            labels[t] = lf.semantics
        if self._hist_src is not None:  # the history as the other model predicted it; masks stay the GT's
            for t in range(self.history):
                labels[t] = self._hist_src.load(self._hist_frames[si][start + t]).semantics
        out: dict[str, Any] = {"labels": labels}
        if self.load_masks:
            out["mask_camera"] = np.stack([lf.mask_camera for lf in decoded])
            out["mask_lidar"] = np.stack([lf.mask_lidar for lf in decoded])
        out.update(item)
        return out


class OccFrames(Dataset):
    """Single frames of a split, for tokenizer training: ``{"labels": uint8 (X, Y, Z), "scene", "token"}``."""

    def __init__(self, index: SceneIndex, split: str | None, load_masks: bool = False, cache: bool | int = False) -> None:
        self._src = _LabelSource(index, load_masks, cache)
        self.split = split
        self.items: list[tuple[str, Any]] = [(s.name, f) for s, _, f in index.iter_frames(split)]

    @property
    def index(self) -> SceneIndex:
        return self._src.index

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, Any]:
        scene, frame = self.items[i]
        lf = self._src.load(frame)
        item: dict[str, Any] = {"labels": lf.semantics, "scene": scene, "token": frame.token}
        if self._src.load_masks:
            item["mask_camera"] = lf.mask_camera
            item["mask_lidar"] = lf.mask_lidar
        return item


_STACK_KEYS = ("labels", "mask_camera", "mask_lidar", "rel_motion", "rel_motion_valid", "traj", "traj_valid", "ego2global")


def collate_windows(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack OccWindows items: arrays -> tensors (B, ...); agents/scene/tokens stay lists; start -> (B,) long."""
    if not items:
        raise ValueError("collate_windows: empty batch")
    out: dict[str, Any] = {}
    for k in _STACK_KEYS:
        if k in items[0]:
            out[k] = torch.from_numpy(np.stack([it[k] for it in items]))
    out["agents"] = [it["agents"] for it in items]
    out["scene"] = [it["scene"] for it in items]
    out["tokens"] = [it["tokens"] for it in items]
    out["start"] = torch.tensor([it["start"] for it in items], dtype=torch.long)
    out["history"] = items[0]["history"]
    out["future"] = items[0]["future"]
    return out


def collate_frames(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack OccFrames items: labels (and masks) -> uint8 tensors (B, X, Y, Z); scene/token -> lists."""
    if not items:
        raise ValueError("collate_frames: empty batch")
    out: dict[str, Any] = {}
    for k in ("labels", "mask_camera", "mask_lidar"):
        if k in items[0]:
            out[k] = torch.from_numpy(np.stack([it[k] for it in items]))
    out["scene"] = [it["scene"] for it in items]
    out["token"] = [it["token"] for it in items]
    return out
