"""The project's own scene index: pickle-free, versioned JSON that every reader produces.

Everything downstream (windows, evaluation, training) reads only this index, so a new dataset
needs only a converter. Layout (``version`` 1)::

    {
      "format": "occtens-scene-index",
      "version": 1,
      "grid": {GridSpec.to_dict()},            # the dataset's grid, as data
      "label_format": "occ3d" | "waymo",       # how label files are decoded (data/labels.py)
      "root": "/abs/path",                      # label paths are relative to this folder
      "source": {...},                          # free-form provenance (reader, arguments)
      "keyframe_stride": 1,                     # optional, default 1: frames kept from the source
      "splits": {"train": [scene names], "val": [...]},
      "scenes": [
        {"name": "scene-0103",
         "frames": [
           {"token": "...", "timestamp": 1533151603547590,   # integer microseconds
            "label_path": "gts/scene-0103/<token>/labels.npz",
            "ego2global": [[4 x 4]],                           # row-major, ego -> global
            "agents": [ {"label": 4, "center": [x, y, z], "size": [l, w, h], "yaw": 0.3} ]
                      | null}                                  # global frame; null = unknown
         ]}
      ]
    }

``keyframe_stride`` says which of the source's frames the index keeps: 1 = every labelled frame;
N = every N-th frame of each scene, from its first (:meth:`SceneIndex.keyframes`). Occ3D-Waymo
labels every 10 Hz frame, while the 4 -> 6 frame protocol is defined on 2 Hz keyframes, so a Waymo
index for that protocol is written with ``occtens index --source waymo --keyframe-stride 5``;
windows, relative motions, token caches and trajectories then all step by 0.5 s, and every
evaluation report names the stride (``keyframe_stride``) beside its step (``frame_seconds``).

Agent boxes are in the **global** frame: ``center`` metres, ``size`` = (length along the
heading, width, height) metres, ``yaw`` radians about +z, ``label`` a class id of ``grid``.
Frames are in time order within a scene (validated on load and on save).

Validation (:meth:`SceneIndex.problems`, run by every command that loads an index, and listed by
``check-data``) also refuses what would make a later step silently wrong: a pose whose rotation
is not a rotation (``|R R^T - I| > POSE_TOLERANCE`` or ``|det R - 1| > POSE_TOLERANCE``: the warps
invert poses as R^T) or whose translation is beyond ``MAX_POSE_TRANSLATION`` (finite but absurd,
e.g. 1e300 m), fractional timestamps, a scene listed in two splits (evaluated on what it was
trained on), a frame token used twice, negative box sizes, an index without scenes, scene names
that would name files outside an output folder and label paths that leave ``root`` (unless
``OCCTENS_ALLOW_OUTSIDE_ROOT=1``, see occtens.io). ``eval`` also refuses ego jumps
(:func:`check_pose_sanity`), which ``check-data`` lists.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from occtens.grid import GridSpec
from occtens.io import (ALLOW_OUTSIDE_ROOT_ENV, InputFolder, atomic_write_json, escapes_root, name_escapes, read_json,
                        safe_relpath)

__all__ = ["INDEX_FORMAT", "INDEX_VERSION", "POSE_TOLERANCE", "AgentBox", "Frame", "Scene", "SceneIndex",
           "IndexError_", "parse_timestamp", "pose_problems", "input_folders",
           "MAX_POSE_TRANSLATION", "MAX_EGO_SPEED", "pose_sanity_problems", "check_pose_sanity"]

INDEX_FORMAT = "occtens-scene-index"
INDEX_VERSION = 1
LABEL_FORMATS = ("occ3d", "waymo")
# max |R R^T - I| and |det R - 1| of a pose: float64 poses from quaternions are exact to 1e-15, and
# 1e-5 moves a point 50 m away by 0.5 mm (a voxel is 400 mm), while a scaled or sheared R fails
POSE_TOLERANCE = 1e-5
# max |translation| of a pose, metres: 1e8 m (100,000 km) is beyond every Earth coordinate frame (ECEF,
# UTM northings reach 1e7 m), so a larger one is a broken pose or the wrong units; below it float64
# still resolves 15 nm, so the relative motions computed from two such poses stay exact
MAX_POSE_TRANSLATION = 1e8
# max ego speed between consecutive frames, m/s (252 km/h): a faster step is a broken pose or two
# scenes joined, and every window across it gets a meaningless motion
MAX_EGO_SPEED = 70.0


def parse_timestamp(value: Any) -> int:
    """A timestamp in integer microseconds; ValueError for a fraction (never silently truncated)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"timestamp {value!r} is not a number")
    if isinstance(value, (float, np.floating)) and not float(value).is_integer():
        raise ValueError(f"timestamp {value!r} is not a whole number of microseconds")
    return int(value)


def pose_problems(poses: list[np.ndarray]) -> list[str | None]:
    """For each pose, why it is not a rigid ego->global transform with a plausible translation
    (finite, last row [0 0 0 1], R a rotation, |t| <= MAX_POSE_TRANSLATION), or None when it is one
    (vectorised: an index of 34k frames is checked in a fraction of a second)."""
    out: list[str | None] = [f"ego2global is not a finite 4x4 matrix (shape {m.shape})" for m in poses]
    square = [i for i, m in enumerate(poses) if m.shape == (4, 4)]
    if not square:
        return out
    P = np.stack([poses[i] for i in square])
    finite = np.isfinite(P).all(axis=(1, 2))
    P = np.where(finite[:, None, None], P, np.eye(4))  # keep the maths below warning-free
    last_row = np.isclose(P[:, 3], [0.0, 0.0, 0.0, 1.0]).all(axis=1)
    R = P[:, :3, :3]
    ortho = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    far = np.abs(P[:, :3, 3]).max(axis=1)
    for j, i in enumerate(square):
        if not finite[j]:
            continue
        if not last_row[j]:
            out[i] = "ego2global last row is not [0 0 0 1]"
        elif ortho[j] > POSE_TOLERANCE or abs(det[j] - 1.0) > POSE_TOLERANCE:
            out[i] = (f"ego2global rotation is not a rotation (|R R^T - I| = {ortho[j]:.3g}, det R = {det[j]:.6g}; "
                      f"tolerance {POSE_TOLERANCE:g}): scaled, sheared or mirrored")
        elif far[j] > MAX_POSE_TRANSLATION:
            t = ", ".join(f"{v:.6g}" for v in P[j, :3, 3])
            out[i] = (f"ego2global translation [{t}] m is more than {MAX_POSE_TRANSLATION:g} m "
                      "from the origin (no Earth coordinate frame reaches that far): a broken pose or wrong units")
        else:
            out[i] = None
    return out


class IndexError_(ValueError):
    """A scene index that is unreadable or breaks the contract (message names the file)."""


@dataclass(frozen=True)
class AgentBox:
    """One agent's 3D box in the global frame at one frame's timestamp."""

    label: int
    center: tuple[float, float, float]
    size: tuple[float, float, float]  # length (along heading), width, height
    yaw: float

    def to_dict(self) -> dict[str, Any]:
        return {"label": self.label, "center": list(self.center), "size": list(self.size), "yaw": self.yaw}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "AgentBox":
        return cls(
            label=int(d["label"]),
            center=tuple(float(x) for x in d["center"]),  # type: ignore[arg-type]
            size=tuple(float(x) for x in d["size"]),  # type: ignore[arg-type]
            yaw=float(d["yaw"]),
        )


@dataclass
class Frame:
    token: str
    timestamp: int  # microseconds
    label_path: str  # relative to SceneIndex.root (or absolute)
    ego2global: np.ndarray  # (4, 4) float64
    agents: list[AgentBox] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "token": self.token,
            "timestamp": int(self.timestamp),
            "label_path": self.label_path,
            "ego2global": np.asarray(self.ego2global, dtype=np.float64).tolist(),
            "agents": None if self.agents is None else [a.to_dict() for a in self.agents],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Frame":
        agents = d.get("agents")
        return cls(
            token=str(d["token"]),
            timestamp=parse_timestamp(d["timestamp"]),
            label_path=str(d["label_path"]),
            ego2global=np.asarray(d["ego2global"], dtype=np.float64),
            agents=None if agents is None else [AgentBox.from_dict(a) for a in agents],
        )


@dataclass
class Scene:
    name: str
    frames: list[Frame]

    def __len__(self) -> int:
        return len(self.frames)

    def ego2global_array(self) -> np.ndarray:
        """(T, 4, 4) float64 poses of all frames."""
        return np.stack([f.ego2global for f in self.frames]) if self.frames else np.zeros((0, 4, 4))


@dataclass
class SceneIndex:
    grid: GridSpec
    label_format: str
    root: str
    scenes: list[Scene]
    splits: dict[str, list[str]] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)
    keyframe_stride: int = 1  # the index keeps every N-th frame of the source (module docstring)

    # ------------------------------------------------------------------ access
    def scene(self, name: str) -> Scene:
        for s in self.scenes:
            if s.name == name:
                return s
        raise KeyError(f"scene {name!r} is not in the index")

    def split_scenes(self, split: str | None) -> list[Scene]:
        """Scenes of ``split`` in index order; ``None`` means every scene."""
        if split is None:
            return list(self.scenes)
        if split not in self.splits:
            raise KeyError(f"split {split!r} is not in the index; splits: {sorted(self.splits)}")
        names = set(self.splits[split])
        return [s for s in self.scenes if s.name in names]

    def label_file(self, frame: Frame) -> Path:
        """The frame's label file under ``root``; UnsafePathError for a path that leaves it."""
        return safe_relpath(self.root, frame.label_path)

    def iter_frames(self, split: str | None = None) -> Iterator[tuple[Scene, int, Frame]]:
        for s in self.split_scenes(split):
            for i, f in enumerate(s.frames):
                yield s, i, f

    @property
    def num_frames(self) -> int:
        return sum(len(s) for s in self.scenes)

    def keyframes(self, stride: int) -> "SceneIndex":
        """A new index keeping frames 0, stride, 2 * stride, ... of every scene (e.g. 10 Hz -> 2 Hz
        with stride 5); the recorded ``keyframe_stride`` is multiplied, so strides compose."""
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"keyframe stride must be an integer >= 1, got {stride!r}")
        return SceneIndex(
            grid=self.grid,
            label_format=self.label_format,
            root=self.root,
            scenes=[Scene(name=s.name, frames=s.frames[::stride]) for s in self.scenes],
            splits={k: list(v) for k, v in self.splits.items()},
            source=dict(self.source),
            keyframe_stride=self.keyframe_stride * stride,
        )

    # ------------------------------------------------------------------ validation
    def problems(self) -> list[str]:
        """Every structural problem of the index itself (not of the label files)."""
        out: list[str] = []
        if self.label_format not in LABEL_FORMATS:
            out.append(f"label_format {self.label_format!r} is not one of {LABEL_FORMATS}")
        if not self.scenes:
            out.append("index has no scenes")
        if isinstance(self.keyframe_stride, bool) or not isinstance(self.keyframe_stride, int) or self.keyframe_stride < 1:
            out.append(f"keyframe_stride {self.keyframe_stride!r} is not an integer >= 1")
        names = [s.name for s in self.scenes]
        dup_names = _repeated(names)
        if dup_names:
            out.append(f"duplicated scene names: {dup_names}")
        unsafe = [n for n in names if name_escapes(n)]
        if unsafe:
            out.append(f"scene names that would name files outside an output folder: {unsafe[:5]}")
        dup_tokens = _repeated([f.token for s in self.scenes for f in s.frames])
        if dup_tokens:
            out.append(f"frame tokens used more than once: {dup_tokens[:5]}")
        known = set(names)
        for split, members in self.splits.items():
            missing = [m for m in members if m not in known]
            if missing:
                out.append(f"split {split!r} names scenes not in the index: {missing[:5]}")
        shared = _in_several_splits(self.splits)
        if shared:
            out.append(f"{len(shared)} scene(s) listed in more than one split (a scene evaluated on what it was "
                       "trained on): " + ", ".join(f"{n} in {' and '.join(repr(k) for k in ks)}"
                                                   for n, ks in list(shared.items())[:5]))
        outside = [f.label_path for s in self.scenes for f in s.frames if escapes_root(f.label_path)]
        if outside and os.environ.get(ALLOW_OUTSIDE_ROOT_ENV, "") != "1":
            out.append(f"{len(outside)} label path(s) point outside root {self.root}, e.g. {outside[0]!r} "
                       f"(set {ALLOW_OUTSIDE_ROOT_ENV}=1 to allow)")
        for s in self.scenes:
            if not s.frames:
                out.append(f"scene {s.name}: has no frames")
            for i, f in enumerate(s.frames):
                out.extend(f"scene {s.name} frame {i} ({f.token}): {p}" for p in self._frame_problems(s, i, f))
        out.extend(pose_sanity_problems(self, max_speed=None))
        return out

    def _frame_problems(self, s: Scene, i: int, f: Frame) -> list[str]:
        """Time order and agent boxes of frame ``i`` (poses are checked for all frames at once)."""
        out: list[str] = []
        if i > 0:
            prev = s.frames[i - 1]
            if f.timestamp == prev.timestamp:
                out.append(f"duplicated timestamp {f.timestamp} (same as frame {i - 1})")
            elif f.timestamp < prev.timestamp:
                out.append(f"timestamp {f.timestamp} is earlier than frame {i - 1}'s {prev.timestamp} "
                           "(broken time order)")
        for a in f.agents or ():
            if not 0 <= a.label < self.grid.num_classes:
                out.append(f"agent label {a.label} out of range")
            elif not all(math.isfinite(v) for v in (*a.center, *a.size, a.yaw)):
                out.append("agent box has non-finite values")
            elif min(a.size) < 0:
                out.append(f"agent box has a negative size {list(a.size)}")
            else:
                continue
            break  # one message per frame
        return out

    def validate(self, where: str = "index") -> "SceneIndex":
        probs = self.problems()
        if probs:
            raise IndexError_(f"{where}: " + "; ".join(probs))
        return self

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": INDEX_FORMAT,
            "version": INDEX_VERSION,
            "grid": self.grid.to_dict(),
            "label_format": self.label_format,
            "root": self.root,
            "source": self.source,
            "keyframe_stride": self.keyframe_stride,
            "splits": {k: list(v) for k, v in self.splits.items()},
            "scenes": [{"name": s.name, "frames": [f.to_dict() for f in s.frames]} for s in self.scenes],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "index", validate: bool = True) -> "SceneIndex":
        """Parse an index dict; ``validate=False`` keeps its structural problems for ``check-data`` to list."""
        if not isinstance(d, dict) or d.get("format") != INDEX_FORMAT:
            raise IndexError_(f"{where}: not an occtens scene index (format != {INDEX_FORMAT!r})")
        if d.get("version") != INDEX_VERSION:
            raise IndexError_(f"{where}: index version {d.get('version')!r}, this code reads {INDEX_VERSION}")
        try:
            idx = cls(
                grid=GridSpec.from_dict(d["grid"]),
                label_format=str(d["label_format"]),
                root=str(d["root"]),
                scenes=[
                    Scene(name=str(s["name"]), frames=[Frame.from_dict(f) for f in s["frames"]]) for s in d["scenes"]
                ],
                splits={str(k): [str(x) for x in v] for k, v in d.get("splits", {}).items()},
                source=dict(d.get("source", {})),
                keyframe_stride=d.get("keyframe_stride", 1),
            )
        except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as e:
            raise IndexError_(f"{where}: malformed index entry ({type(e).__name__}: {e})") from None
        return idx.validate(where) if validate else idx

    def save(self, path: str | Path) -> Path:
        self.validate(str(path))
        return atomic_write_json(path, self.to_dict(), indent=None)

    @classmethod
    def load(cls, path: str | Path, validate: bool = True) -> "SceneIndex":
        data = read_json(path, "JSON index", IndexError_, missing_msg="index file not found")
        return cls.from_dict(data, str(path), validate)


def pose_sanity_problems(index: SceneIndex, poses: bool = True, max_speed: float | None = MAX_EGO_SPEED) -> list[str]:
    """The pose sanity check every command shares, as ``scene S frame i (token): why`` lines.

    ``poses``: each pose is rigid, finite and within :data:`MAX_POSE_TRANSLATION` of the origin
    (:func:`pose_problems`); ``max_speed`` (m/s, None: skipped): no step between two consecutive
    (sane) poses is faster. :meth:`SceneIndex.problems` runs the per-pose part on every load,
    ``check-data`` lists both parts and every ``eval`` command refuses either
    (:func:`check_pose_sanity`) before it builds a window: a pose that is finite but absurd would
    otherwise give motions and trajectories of inf or noise, and figures of 0 with exit code 0.
    """
    out: list[str] = []
    why = iter(pose_problems([np.asarray(f.ego2global) for s in index.scenes for f in s.frames]))
    for s in index.scenes:
        bad = [next(why) for _ in s.frames]
        if poses:
            out.extend(f"scene {s.name} frame {i} ({f.token}): {w}" for i, (f, w) in enumerate(zip(s.frames, bad)) if w)
        if max_speed is None:
            continue
        for i, (a, b) in enumerate(zip(s.frames, s.frames[1:])):
            dt = (b.timestamp - a.timestamp) / 1e6
            if bad[i] or bad[i + 1] or dt <= 0:
                continue  # a broken pose is reported by itself, time order by SceneIndex.problems
            dist = float(np.hypot(*(np.asarray(b.ego2global)[:2, 3] - np.asarray(a.ego2global)[:2, 3])))
            if dist / dt > max_speed:
                out.append(f"scene {s.name} frame {i + 1} ({b.token}): ego jumps {dist:.1f} m in {dt:.2f} s "
                           f"(> {max_speed:g} m/s; a broken pose or two scenes joined)")
    return out


def check_pose_sanity(index: SceneIndex, where: str = "index", shown: int = 5) -> SceneIndex:
    """:func:`pose_sanity_problems` as one IndexError_ naming ``where``, the first ``shown`` problems
    and how many there are (``check-data`` lists them all); returns ``index`` when there are none."""
    probs = pose_sanity_problems(index)
    if probs:
        more = f"; ... ({len(probs)} in all; `occtens check-data` lists them)" if len(probs) > shown else ""
        raise IndexError_(f"{where}: {len(probs)} pose problem(s): " + "; ".join(probs[:shown]) + more)
    return index


def _in_several_splits(splits: dict[str, list[str]]) -> dict[str, list[str]]:
    """{scene: [its splits]} for every scene listed in more than one split, in first-listed order."""
    where: dict[str, list[str]] = {}
    for split, members in splits.items():
        for name in dict.fromkeys(members):
            where.setdefault(name, []).append(split)
    return {name: ks for name, ks in where.items() if len(ks) > 1}


def _repeated(items: list[str]) -> list[str]:
    """The items that occur more than once, sorted."""
    return sorted(x for x, n in Counter(items).items() if n > 1)


def input_folders(path: str | os.PathLike | None) -> list[InputFolder]:
    """The folders a command given ``path`` reads, which its outputs must stay out of (occtens.io).

    A folder is itself the input (an Occ3D root given to ``check-data``); an index JSON points to
    its ``root`` and, for label paths outside the root (``OCCTENS_ALLOW_OUTSIDE_ROOT=1``), to the
    folder of each such label file. Anything else (a label file, a missing or unreadable file)
    gives none: the command's own load says what is wrong with it. Read without validation, so
    that the check runs before any long work and on an index that will then be refused.
    """
    if path is None:
        return []
    path = Path(path)
    if path.is_dir():
        return [InputFolder(path, "the input folder")]
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return []
    if not isinstance(d, dict) or d.get("format") != INDEX_FORMAT or not isinstance(d.get("root"), str):
        return []
    root = d["root"]
    out = [InputFolder(Path(root), f"the data root of {path}")]
    seen: set[Path] = set()
    try:
        for s in d.get("scenes") or []:
            for f in s.get("frames") or []:
                rel = f.get("label_path")
                if isinstance(rel, str) and escapes_root(rel):
                    folder = safe_relpath(root, rel, allow_outside=True).parent
                    if folder not in seen:
                        seen.add(folder)
                        out.append(InputFolder(folder, f"a label folder of {path}"))
    except (AttributeError, TypeError, ValueError):
        pass  # a malformed index: the root is what is known; its load refuses the rest
    return out
