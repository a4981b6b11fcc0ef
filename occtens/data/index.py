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

Agent boxes are in the **global** frame: ``center`` metres, ``size`` = (length along the
heading, width, height) metres, ``yaw`` radians about +z, ``label`` a class id of ``grid``.
Frames are in time order within a scene (validated on load and on save).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from occtens.grid import GridSpec
from occtens.io import atomic_write_json, read_json

__all__ = ["INDEX_FORMAT", "INDEX_VERSION", "AgentBox", "Frame", "Scene", "SceneIndex", "IndexError_"]

INDEX_FORMAT = "occtens-scene-index"
INDEX_VERSION = 1
LABEL_FORMATS = ("occ3d", "waymo")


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
            timestamp=int(d["timestamp"]),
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
        p = Path(frame.label_path)
        return p if p.is_absolute() else Path(self.root) / p

    def iter_frames(self, split: str | None = None) -> Iterator[tuple[Scene, int, Frame]]:
        for s in self.split_scenes(split):
            for i, f in enumerate(s.frames):
                yield s, i, f

    @property
    def num_frames(self) -> int:
        return sum(len(s) for s in self.scenes)

    # ------------------------------------------------------------------ validation
    def problems(self) -> list[str]:
        """Every structural problem of the index itself (not of the label files)."""
        out: list[str] = []
        if self.label_format not in LABEL_FORMATS:
            out.append(f"label_format {self.label_format!r} is not one of {LABEL_FORMATS}")
        names = [s.name for s in self.scenes]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            out.append(f"duplicated scene names: {dup}")
        known = set(names)
        for split, members in self.splits.items():
            missing = [m for m in members if m not in known]
            if missing:
                out.append(f"split {split!r} names scenes not in the index: {missing[:5]}")
        for s in self.scenes:
            if not s.frames:
                out.append(f"scene {s.name}: has no frames")
            for i, f in enumerate(s.frames):
                m = np.asarray(f.ego2global)
                if m.shape != (4, 4) or not np.all(np.isfinite(m)):
                    out.append(f"scene {s.name} frame {i} ({f.token}): ego2global is not a finite 4x4 matrix")
                elif not np.allclose(m[3], [0, 0, 0, 1]):
                    out.append(f"scene {s.name} frame {i} ({f.token}): ego2global last row is not [0 0 0 1]")
                if i > 0:
                    prev = s.frames[i - 1]
                    if f.timestamp == prev.timestamp:
                        out.append(
                            f"scene {s.name} frame {i} ({f.token}): duplicated timestamp {f.timestamp} "
                            f"(same as frame {i - 1})"
                        )
                    elif f.timestamp < prev.timestamp:
                        out.append(
                            f"scene {s.name} frame {i} ({f.token}): timestamp {f.timestamp} is earlier "
                            f"than frame {i - 1}'s {prev.timestamp} (broken time order)"
                        )
                if f.agents is not None:
                    for a in f.agents:
                        if not 0 <= a.label < self.grid.num_classes:
                            out.append(f"scene {s.name} frame {i}: agent label {a.label} out of range")
                            break
                        if not all(math.isfinite(v) for v in (*a.center, *a.size, a.yaw)):
                            out.append(f"scene {s.name} frame {i}: agent box has non-finite values")
                            break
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
            "splits": {k: list(v) for k, v in self.splits.items()},
            "scenes": [{"name": s.name, "frames": [f.to_dict() for f in s.frames]} for s in self.scenes],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "index") -> "SceneIndex":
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
            )
        except (KeyError, TypeError, ValueError) as e:
            raise IndexError_(f"{where}: malformed index entry ({type(e).__name__}: {e})") from None
        return idx.validate(where)

    def save(self, path: str | Path) -> Path:
        self.validate(str(path))
        return atomic_write_json(path, self.to_dict(), indent=None)

    @classmethod
    def load(cls, path: str | Path) -> "SceneIndex":
        data = read_json(path, "JSON index", IndexError_, missing_msg="index file not found")
        return cls.from_dict(data, str(path))
