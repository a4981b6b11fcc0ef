"""Grid specifications: the geometry and label set of an occupancy dataset, as data.

Every part of the project that needs to know "how big is a frame", "which class is free" or
"what colour is a car" asks a :class:`GridSpec` instead of hard-coding 200 / 16 / 17. A new
dataset is a new spec plus a converter to the scene index, nothing else.

Conventions (docs/architecture.md: Conventions): arrays are indexed ``[x, y, z]`` in the ego frame (x forward, y left,
z up) with the ego at the centre of the x-y plane. The centre of voxel ``i`` along an axis is
``range_min + (i + 0.5) * voxel_size``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "GridSpec",
    "OCC3D_NUSCENES",
    "OCC3D_WAYMO",
    "GRIDS",
    "get_grid",
]


@dataclass(frozen=True)
class GridSpec:
    """Shape, extent and label set of one occupancy dataset.

    ``free_index`` is the class id that means "empty space" in the project's own label arrays
    (17 for Occ3D-nuScenes). ``raw_free_index`` is how free is stored in the dataset's raw files
    when that differs (Occ3D-Waymo stores 23); readers map it to ``free_index`` on load.
    """

    name: str
    shape: tuple[int, int, int]
    voxel_size: tuple[float, float, float]
    range_min: tuple[float, float, float]
    class_names: tuple[str, ...]
    free_index: int
    palette: tuple[tuple[int, int, int], ...]
    raw_free_index: int | None = None
    # classes that never move on their own (used by warps, controllability, synthetic world)
    static_classes: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        if len(self.shape) != 3 or any(int(s) <= 0 for s in self.shape):
            raise ValueError(f"GridSpec {self.name}: shape must be 3 positive ints, got {self.shape}")
        if len(self.voxel_size) != 3 or any(v <= 0 for v in self.voxel_size):
            raise ValueError(f"GridSpec {self.name}: voxel_size must be 3 positive floats")
        if len(self.range_min) != 3:
            raise ValueError(f"GridSpec {self.name}: range_min must have 3 entries")
        if len(self.palette) != len(self.class_names):
            raise ValueError(
                f"GridSpec {self.name}: palette has {len(self.palette)} colours for "
                f"{len(self.class_names)} classes"
            )
        if not 0 <= self.free_index < len(self.class_names):
            raise ValueError(f"GridSpec {self.name}: free_index {self.free_index} out of range")
        if len(self.class_names) > 255:
            raise ValueError(f"GridSpec {self.name}: labels are uint8, at most 255 classes")
        for c in self.static_classes:
            if not 0 <= c < len(self.class_names):
                raise ValueError(f"GridSpec {self.name}: static class {c} out of range")

    # ------------------------------------------------------------------ compatibility
    def mismatch(self, other: "GridSpec") -> str | None:
        """Why labels on ``other`` cannot feed a model built for this grid (shape, class count,
        free index), or None when they can."""
        if tuple(other.shape) != tuple(self.shape):
            return f"shape {tuple(other.shape)} vs {tuple(self.shape)}"
        if other.num_classes != self.num_classes or other.free_index != self.free_index:
            return f"{other.num_classes} classes (free {other.free_index}) vs {self.num_classes} (free {self.free_index})"
        return None

    def check_fits(self, data_grid: "GridSpec", where: str, model: str = "the model", hint: str = "") -> None:
        """Raise ValueError naming ``where`` when data on ``data_grid`` does not fit this (a model's) grid."""
        bad = self.mismatch(data_grid)
        if bad:
            raise ValueError(f"{where}: data grid {data_grid.name} does not fit {model} (grid {self.name}: {bad}){hint}")

    # ------------------------------------------------------------------ derived geometry
    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def occupied_classes(self) -> tuple[int, ...]:
        """Class ids that are not free: the classes averaged by mIoU."""
        return tuple(c for c in range(self.num_classes) if c != self.free_index)

    @property
    def range_max(self) -> tuple[float, float, float]:
        return tuple(m + n * v for m, n, v in zip(self.range_min, self.shape, self.voxel_size))  # type: ignore[return-value]

    def voxel_centers(self, axis: int) -> np.ndarray:
        """Metric coordinate of every voxel centre along ``axis`` (0 = x, 1 = y, 2 = z)."""
        n = self.shape[axis]
        return self.range_min[axis] + (np.arange(n, dtype=np.float64) + 0.5) * self.voxel_size[axis]

    def metric_to_index(self, xyz: np.ndarray) -> np.ndarray:
        """(..., 3) metric ego coordinates -> (..., 3) integer voxel indices (floor; may be out of grid)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        return np.floor((xyz - np.asarray(self.range_min)) / np.asarray(self.voxel_size)).astype(np.int64)

    def palette_array(self) -> np.ndarray:
        """(num_classes, 3) uint8 colour table."""
        return np.asarray(self.palette, dtype=np.uint8)

    def class_id(self, name: str) -> int:
        try:
            return self.class_names.index(name)
        except ValueError:
            raise KeyError(f"GridSpec {self.name} has no class {name!r}; classes: {self.class_names}") from None

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "shape": list(self.shape),
            "voxel_size": list(self.voxel_size),
            "range_min": list(self.range_min),
            "class_names": list(self.class_names),
            "free_index": self.free_index,
            "palette": [list(c) for c in self.palette],
            "raw_free_index": self.raw_free_index,
            "static_classes": list(self.static_classes),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "GridSpec":
        return cls(
            name=str(d["name"]),
            shape=tuple(int(s) for s in d["shape"]),  # type: ignore[arg-type]
            voxel_size=tuple(float(v) for v in d["voxel_size"]),  # type: ignore[arg-type]
            range_min=tuple(float(v) for v in d["range_min"]),  # type: ignore[arg-type]
            class_names=tuple(str(c) for c in d["class_names"]),
            free_index=int(d["free_index"]),
            palette=tuple(tuple(int(x) for x in c) for c in d["palette"]),  # type: ignore[misc]
            raw_free_index=None if d.get("raw_free_index") is None else int(d["raw_free_index"]),
            static_classes=tuple(int(c) for c in d.get("static_classes", ())),
        )


OCC3D_NUSCENES = GridSpec(
    name="occ3d-nuscenes",
    shape=(200, 200, 16),
    voxel_size=(0.4, 0.4, 0.4),
    range_min=(-40.0, -40.0, -1.0),
    class_names=(
        "others",
        "barrier",
        "bicycle",
        "bus",
        "car",
        "construction_vehicle",
        "motorcycle",
        "pedestrian",
        "traffic_cone",
        "trailer",
        "truck",
        "driveable_surface",
        "other_flat",
        "sidewalk",
        "terrain",
        "manmade",
        "vegetation",
        "free",
    ),
    free_index=17,
    # the colours the Occ3D / OccWorld visualisations use, so renders look familiar
    palette=(
        (0, 0, 0),
        (255, 120, 50),
        (255, 192, 203),
        (255, 255, 0),
        (0, 150, 245),
        (0, 255, 255),
        (200, 180, 0),
        (255, 0, 0),
        (255, 240, 150),
        (135, 60, 0),
        (160, 32, 240),
        (255, 0, 255),
        (139, 137, 137),
        (75, 0, 75),
        (150, 240, 80),
        (230, 230, 250),
        (0, 175, 0),
        (255, 255, 255),
    ),
    static_classes=(1, 8, 11, 12, 13, 14, 15, 16),
)

OCC3D_WAYMO = GridSpec(
    name="occ3d-waymo",
    shape=(200, 200, 16),
    voxel_size=(0.4, 0.4, 0.4),
    range_min=(-40.0, -40.0, -1.0),
    class_names=(
        "GENERALOBJECT",
        "VEHICLE",
        "PEDESTRIAN",
        "SIGN",
        "CYCLIST",
        "TRAFFIC_LIGHT",
        "POLE",
        "CONSTRUCTION_CONE",
        "BICYCLE",
        "MOTORCYCLE",
        "BUILDING",
        "VEGETATION",
        "TREE_TRUNK",
        "ROAD",
        "WALKABLE",
        "FREE",
    ),
    free_index=15,
    palette=(
        (0, 0, 0),
        (0, 150, 245),
        (255, 0, 0),
        (255, 240, 150),
        (255, 192, 203),
        (255, 120, 50),
        (139, 137, 137),
        (255, 200, 0),
        (200, 180, 0),
        (160, 32, 240),
        (230, 230, 250),
        (0, 175, 0),
        (135, 60, 0),
        (255, 0, 255),
        (75, 0, 75),
        (255, 255, 255),
    ),
    raw_free_index=23,
    static_classes=(3, 5, 6, 7, 10, 11, 12, 13, 14),
)

GRIDS: dict[str, GridSpec] = {g.name: g for g in (OCC3D_NUSCENES, OCC3D_WAYMO)}


def get_grid(name: str) -> GridSpec:
    """Look up a built-in grid spec by name (``occ3d-nuscenes`` or ``occ3d-waymo``)."""
    try:
        return GRIDS[name]
    except KeyError:
        raise KeyError(f"unknown grid {name!r}; known: {sorted(GRIDS)}") from None
