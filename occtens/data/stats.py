"""Dataset statistics that tell a realistic occupancy world from a tidy one (docs/datasets.md's table).

Every statistic is a pure function of one frame's arrays (``frame_*``) or of an index's poses and
agent boxes (``motion_*``), so real and synthetic data are measured by the same code and the
numbers can be put side by side (``occtens data stats``). A frame statistic returns NaN when the
frame has nothing to measure (no car, no manmade column pair); the dataset value is the mean over
the frames where it is defined, with the per-frame minimum and maximum beside it.

Definitions (classes by name through the grid, so a grid with other ids works):

- ``occupied_pct``: non-free voxels, % of the grid.
- ``empty_columns_pct``: (x, y) columns without any non-free voxel, % of columns.
- ``ground_columns_pct``: columns holding any ground class (driveable_surface, other_flat,
  sidewalk, terrain), % of columns.
- ``isolated_pct``: occupied voxels whose 26 neighbours are all free (outside the grid counts as
  free), % of occupied voxels.
- ``lonely_class_pct``: occupied voxels with no 6-neighbour of the same class, % of occupied.
- ``manmade_top_diff_pct`` / ``vegetation_top_diff_pct``: over 4-neighbouring column pairs that
  both hold the class, % whose highest voxel of that class is at a different level.
- ``vehicle_small_pct``: 26-connected components of each vehicle class (bicycle, bus, car,
  construction_vehicle, motorcycle, trailer, truck), % with fewer than 20 voxels.
- ``car_height_m``: median z extent (metres) of the frame's car components of at least 20
  voxels (the fragments are counted by the row above; their extent says nothing about cars).
- ``lidar_visible_pct`` / ``camera_visible_pct``: occupied voxels inside mask_lidar /
  mask_camera, % of occupied.
- ``road_levels``: z levels that hold the lowest driveable voxel of at least 1 % of the
  columns with driveable surface (1 = a flat road, more = the road climbs across the frame).
- ``ego_yaw_rate_p90_dps``: 90th percentile of |yaw change| / time between consecutive frames of
  a scene, deg/s; ``ego_speed_median_mps`` and ``ego_stopped_pct`` (speed < 0.3 m/s) likewise.
- ``pedestrians_moving_pct``: pedestrian boxes whose nearest pedestrian box of the next frame
  (within 3 m; boxes carry no track ids) is more than 0.3 m/s away, % of the matched ones.

The spread: a pooled mean hides how much one scene or one world differs from the
next, so an index's report also holds every statistic's min / median / max over its scenes (a
scene's value: the mean over its measured frames, its own motion rows), and ``world_stats``
measures freshly generated small synthetic worlds, one seed each, whose means ``spread`` summarises.
``REAL_BAND`` is the real range a look-alike dataset's *mean* must fall in (``band_misses``;
``occtens data stats --check``); a single scene may leave it (a parking lot is not a boulevard).
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from occtens.grid import GridSpec

from .index import SceneIndex
from .labels import load_labels

__all__ = [
    "FRAME_STATS", "MOTION_STATS", "StatRow", "StatsReport", "frame_stats", "motion_stats", "index_stats",
    "label_files_stats", "format_table", "components", "reference_band",
    "REAL_REFERENCE", "REAL_BAND", "WORLD_SIZE", "spread", "band_misses", "world_stats", "format_spread",
    "format_worlds",
]

GROUND = ("driveable_surface", "other_flat", "sidewalk", "terrain")
VEHICLES = ("bicycle", "bus", "car", "construction_vehicle", "motorcycle", "trailer", "truck")
SMALL_PIECE = 20  # voxels: a vehicle component smaller than this is a fragment
ROAD_LEVEL_MIN_SHARE = 0.01
MOVING_SPEED = 0.3  # m/s
MATCH_RADIUS = 3.0  # m between consecutive frames (a walker covers ~0.7 m in 0.5 s)

_OFFS26 = [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)]
_OFFS6 = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]


@dataclass(frozen=True)
class StatRow:
    key: str
    title: str
    unit: str  # "%", "m", "levels", "deg/s", "m/s"


def _pct(num: float, den: float) -> float:
    return 100.0 * num / den if den > 0 else math.nan


def _shifted(a: np.ndarray, off: tuple[int, int, int], fill) -> np.ndarray:
    """``a`` shifted so that out[p] = a[p + off], with ``fill`` beyond the grid."""
    out = np.full_like(a, fill)
    src = tuple(slice(max(o, 0), a.shape[d] + min(o, 0)) for d, o in enumerate(off))
    dst = tuple(slice(max(-o, 0), a.shape[d] + min(-o, 0)) for d, o in enumerate(off))
    out[dst] = a[src]
    return out


def occupied_pct(sem: np.ndarray, grid: GridSpec) -> float:
    return _pct(float((sem != grid.free_index).sum()), sem.size)


def empty_columns_pct(sem: np.ndarray, grid: GridSpec) -> float:
    cols = (sem != grid.free_index).any(-1)
    return _pct(float((~cols).sum()), cols.size)


def ground_columns_pct(sem: np.ndarray, grid: GridSpec) -> float:
    ids = [grid.class_id(n) for n in GROUND]
    cols = np.isin(sem, ids).any(-1)
    return _pct(float(cols.sum()), cols.size)


def isolated_pct(sem: np.ndarray, grid: GridSpec) -> float:
    occ = sem != grid.free_index
    any_nb = np.zeros_like(occ)
    for off in _OFFS26:
        any_nb |= _shifted(occ, off, False)
    return _pct(float((occ & ~any_nb).sum()), float(occ.sum()))


def lonely_class_pct(sem: np.ndarray, grid: GridSpec) -> float:
    occ = sem != grid.free_index
    same = np.zeros_like(occ)
    for off in _OFFS6:
        same |= _shifted(sem, off, grid.free_index) == sem
    return _pct(float((occ & ~same).sum()), float(occ.sum()))


def top_diff_pct(sem: np.ndarray, grid: GridSpec, name: str) -> float:
    """Over 4-neighbouring column pairs that both hold class ``name``: % with different tops."""
    has = sem == grid.class_id(name)
    Z = sem.shape[-1]
    top = np.where(has.any(-1), Z - 1 - np.argmax(has[..., ::-1], -1), -1)
    diff = pairs = 0
    for a, b in ((top[1:], top[:-1]), (top[:, 1:], top[:, :-1])):
        both = (a >= 0) & (b >= 0)
        pairs += int(both.sum())
        diff += int((both & (a != b)).sum())
    return _pct(diff, pairs)


def components(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """26-connected components of a boolean (X, Y, Z) mask.

    Returns (coords (N, 3) of the True voxels, component id (N,) in 0..C-1). Label propagation
    over the neighbour pairs with pointer jumping: the ids converge in a few passes, no SciPy."""
    coords = np.argwhere(mask)
    n = len(coords)
    if n == 0:
        return coords, np.zeros(0, np.int64)
    X, Y, Z = mask.shape
    key = (coords[:, 0] * (Y + 2) + coords[:, 1]) * (Z + 2) + coords[:, 2]  # argwhere order: sorted
    ei, ej = [], []
    for off in _OFFS26[13:]:  # half of the 26 offsets: each pair once
        k2 = key + (off[0] * (Y + 2) + off[1]) * (Z + 2) + off[2]
        pos = np.searchsorted(key, k2)
        ok = pos < n
        ok[ok] = key[pos[ok]] == k2[ok]
        ok &= np.all((coords + off >= 0) & (coords + off < (X, Y, Z)), 1)
        ei.append(np.nonzero(ok)[0])
        ej.append(pos[ok])
    i, j = np.concatenate(ei), np.concatenate(ej)
    lab = np.arange(n)
    while True:
        new = lab.copy()
        np.minimum.at(new, i, lab[j])
        np.minimum.at(new, j, lab[i])
        new = new[new]
        if np.array_equal(new, lab):
            break
        lab = new
    return coords, np.unique(lab, return_inverse=True)[1]


def vehicle_small_pct(sem: np.ndarray, grid: GridSpec) -> float:
    small = total = 0
    for name in VEHICLES:
        _, comp = components(sem == grid.class_id(name))
        if len(comp):
            sizes = np.bincount(comp)
            small += int((sizes < SMALL_PIECE).sum())
            total += len(sizes)
    return _pct(small, total)


def car_height_m(sem: np.ndarray, grid: GridSpec) -> float:
    coords, comp = components(sem == grid.class_id("car"))
    keep = np.bincount(comp)[comp] >= SMALL_PIECE if len(comp) else comp.astype(bool)
    if not keep.any():
        return math.nan
    coords, comp = coords[keep], np.unique(comp[keep], return_inverse=True)[1]
    kz = coords[:, 2]
    lo = np.full(comp.max() + 1, np.iinfo(np.int64).max)
    hi = np.full(comp.max() + 1, -1)
    np.minimum.at(lo, comp, kz)
    np.maximum.at(hi, comp, kz)
    return float(np.median(hi - lo + 1) * grid.voxel_size[2])


def visible_pct(sem: np.ndarray, mask: np.ndarray | None, grid: GridSpec) -> float:
    if mask is None:
        return math.nan
    occ = sem != grid.free_index
    return _pct(float((occ & (mask > 0)).sum()), float(occ.sum()))


def road_levels(sem: np.ndarray, grid: GridSpec) -> float:
    road = sem == grid.class_id("driveable_surface")
    cols = road.any(-1)
    if not cols.any():
        return math.nan
    lowest = np.argmax(road, -1)[cols]
    share = np.bincount(lowest, minlength=sem.shape[-1]) / len(lowest)
    return float((share >= ROAD_LEVEL_MIN_SHARE).sum())


FrameFn = Callable[[np.ndarray, "np.ndarray | None", "np.ndarray | None", GridSpec], float]
FRAME_STATS: tuple[tuple[StatRow, FrameFn], ...] = (
    (StatRow("occupied_pct", "occupied voxels (non-free)", "%"), lambda s, ml, mc, g: occupied_pct(s, g)),
    (StatRow("empty_columns_pct", "columns with no occupied voxel", "%"), lambda s, ml, mc, g: empty_columns_pct(s, g)),
    (StatRow("ground_columns_pct", "columns with any ground class", "%"), lambda s, ml, mc, g: ground_columns_pct(s, g)),
    (StatRow("isolated_pct", "isolated occupied voxels (26 nbrs free), % of occ", "%"), lambda s, ml, mc, g: isolated_pct(s, g)),
    (StatRow("lonely_class_pct", "occupied with no same-class 6-neighbour", "%"), lambda s, ml, mc, g: lonely_class_pct(s, g)),
    (StatRow("manmade_top_diff_pct", "manmade: nbr columns, top height differs", "%"),
     lambda s, ml, mc, g: top_diff_pct(s, g, "manmade")),
    (StatRow("vegetation_top_diff_pct", "vegetation: nbr columns, top height differs", "%"),
     lambda s, ml, mc, g: top_diff_pct(s, g, "vegetation")),
    (StatRow("vehicle_small_pct", "vehicle pieces < 20 voxels, % of components", "%"),
     lambda s, ml, mc, g: vehicle_small_pct(s, g)),
    (StatRow("car_height_m", "car height (median z extent)", "m"), lambda s, ml, mc, g: car_height_m(s, g)),
    (StatRow("lidar_visible_pct", "occupied voxels lidar-visible", "%"), lambda s, ml, mc, g: visible_pct(s, ml, g)),
    (StatRow("camera_visible_pct", "occupied voxels camera-visible", "%"), lambda s, ml, mc, g: visible_pct(s, mc, g)),
    (StatRow("road_levels", "road surface levels in a frame", "levels"), lambda s, ml, mc, g: road_levels(s, g)),
)

MOTION_STATS: tuple[StatRow, ...] = (
    StatRow("ego_yaw_rate_p90_dps", "ego yaw rate, 90th percentile", "deg/s"),
    StatRow("ego_speed_median_mps", "ego speed, median", "m/s"),
    StatRow("ego_stopped_pct", "ego stopped (< 0.3 m/s), % of steps", "%"),
    StatRow("pedestrians_moving_pct", "pedestrians moving", "%"),
)


def frame_stats(sem: np.ndarray, mask_lidar: np.ndarray | None, mask_camera: np.ndarray | None, grid: GridSpec) -> dict[str, float]:
    """Every frame statistic of one frame (NaN where the frame has nothing to measure)."""
    return {row.key: float(fn(sem, mask_lidar, mask_camera, grid)) for row, fn in FRAME_STATS}


def _yaw(T: np.ndarray) -> np.ndarray:
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])


def ego_step_motion(xy_T2: np.ndarray, yaw_T: np.ndarray, dt: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T-1,) |yaw rate| (deg/s) and (T-1,) speed (m/s) of one ego track's steps, ``dt`` seconds each
    (a scalar or (T-1,)). The synthetic generator holds its ego drives to the real range with the
    same definition (``synthetic.traffic``), so what it checks is what this module measures."""
    rate = np.degrees(np.abs(np.diff(np.unwrap(yaw_T)))) / dt
    speed = np.hypot(*np.diff(xy_T2, axis=0).T) / dt
    return rate, speed


def ego_motion_rows(rate: np.ndarray, speed: np.ndarray) -> dict[str, float]:
    """The ego rows of the statistics table from pooled steps (NaN without a step)."""
    has = len(rate) > 0
    return {"ego_yaw_rate_p90_dps": float(np.percentile(rate, 90)) if has else math.nan,
            "ego_speed_median_mps": float(np.median(speed)) if has else math.nan}


def _ego_steps(index: SceneIndex) -> tuple[np.ndarray, np.ndarray]:
    """(|yaw rate| deg/s, speed m/s) of every consecutive frame pair within a scene."""
    rates, speeds = [], []
    for s in index.scenes:
        if len(s) < 2:
            continue
        T = s.ego2global_array()
        rate, speed = ego_step_motion(T[:, :2, 3], _yaw(T), np.diff([f.timestamp for f in s.frames]) / 1e6)
        rates.append(rate)
        speeds.append(speed)
    if not rates:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(rates), np.concatenate(speeds)


def pedestrians_moving_pct(index: SceneIndex) -> float:
    ped = index.grid.class_id("pedestrian")
    moving = matched = 0
    for s in index.scenes:
        for a, b in zip(s.frames[:-1], s.frames[1:]):
            if a.agents is None or b.agents is None:
                continue
            pa = np.array([x.center[:2] for x in a.agents if x.label == ped]).reshape(-1, 2)
            pb = np.array([x.center[:2] for x in b.agents if x.label == ped]).reshape(-1, 2)
            if not len(pa) or not len(pb):
                continue
            d = np.hypot(*(pa[:, None, :] - pb[None, :, :]).transpose(2, 0, 1)).min(1)
            ok = d < MATCH_RADIUS
            matched += int(ok.sum())
            moving += int((d[ok] / ((b.timestamp - a.timestamp) / 1e6) > MOVING_SPEED).sum())
    return _pct(moving, matched)


def motion_stats(index: SceneIndex) -> dict[str, float]:
    """The pose and agent rows of an index (NaN where the index has no frame pairs / boxes)."""
    rate, speed = _ego_steps(index)
    return {
        **ego_motion_rows(rate, speed),
        "ego_stopped_pct": _pct(float((speed < MOVING_SPEED).sum()), len(speed)),
        "pedestrians_moving_pct": pedestrians_moving_pct(index),
    }


@dataclass
class StatsReport:
    """Per statistic: the mean over frames where it is defined, and the per-frame min / max;
    for an index also the min / median / max of the per-scene values over ``scenes`` scenes."""

    name: str
    frames: int  # label frames measured
    value: dict[str, float] = field(default_factory=dict)
    lo: dict[str, float] = field(default_factory=dict)
    hi: dict[str, float] = field(default_factory=dict)
    note: str = ""
    scenes: int = 0  # scenes behind the spread below (0: a bare label file, no spread)
    scene_lo: dict[str, float] = field(default_factory=dict)
    scene_median: dict[str, float] = field(default_factory=dict)
    scene_hi: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        rows = [r for r, _ in FRAME_STATS] + list(MOTION_STATS)
        nan = math.nan
        return {
            "name": self.name, "frames": self.frames, "scenes": self.scenes, "note": self.note,
            "stats": {
                r.key: {"title": r.title, "unit": r.unit, **({"value": _json(self.value.get(r.key, nan)),
                                                             "min": _json(self.lo.get(r.key, nan)),
                                                             "max": _json(self.hi.get(r.key, nan)),
                                                             "scene_min": _json(self.scene_lo.get(r.key, nan)),
                                                             "scene_median": _json(self.scene_median.get(r.key, nan)),
                                                             "scene_max": _json(self.scene_hi.get(r.key, nan))})}
                for r in rows
            },
        }


def _json(v: float) -> float | None:
    return None if not math.isfinite(v) else round(v, 4)


def _report(name: str, per_frame: list[dict[str, float]], motion: dict[str, float], note: str = "") -> StatsReport:
    rep = StatsReport(name, len(per_frame), note=note)
    for row, _ in FRAME_STATS:
        v = np.array([f[row.key] for f in per_frame], dtype=np.float64)
        v = v[np.isfinite(v)]
        rep.value[row.key] = float(v.mean()) if len(v) else math.nan
        rep.lo[row.key] = float(v.min()) if len(v) else math.nan
        rep.hi[row.key] = float(v.max()) if len(v) else math.nan
    for k, v in motion.items():
        rep.value[k] = rep.lo[k] = rep.hi[k] = v
    return rep


def _sample(n: int, max_frames: int | None) -> list[int]:
    """``max_frames`` frame positions spread evenly over ``n`` (all when None or >= n)."""
    if max_frames is None or max_frames >= n:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, max_frames).round().astype(int).tolist()))


def index_stats(index: SceneIndex, name: str, max_frames: int | None = None) -> StatsReport:
    """Frame statistics over (an even sample of) the index's label files, motion rows from all poses.

    An index whose label files are all absent (poses only, e.g. an info pickle converted without
    the occupancy release) gets its motion rows and a note; one with some files missing is
    broken and raises the reader's error for the first missing file."""
    frames = [(s, f) for s, _, f in index.iter_frames()]
    exists = [index.label_file(f).is_file() for _, f in frames]
    note = ""
    per_frame: list[dict[str, float]] = []
    by_scene: dict[int, list[dict[str, float]]] = {}  # id(scene) -> its measured frames
    if frames and not any(exists):
        note = f"no label files under {index.root}: motion rows only"
    else:
        for i in _sample(len(frames), max_frames):
            lab = load_labels(index.label_file(frames[i][1]), index.label_format, index.grid)
            per_frame.append(frame_stats(lab.semantics, lab.mask_lidar, lab.mask_camera, index.grid))
            by_scene.setdefault(id(frames[i][0]), []).append(per_frame[-1])
    rep = _report(name, per_frame, motion_stats(index), note)
    _scene_spread(rep, index, by_scene)
    return rep


def _scene_spread(rep: StatsReport, index: SceneIndex, by_scene: dict[int, list[dict[str, float]]]) -> None:
    """Fill ``rep``'s per-scene min / median / max: a frame row's scene value is the mean over the
    scene's measured frames (a scene none of whose frames was sampled has none), a motion row's is
    the row of the scene alone."""
    per_scene: list[dict[str, float]] = []
    for s in index.scenes:
        vals: dict[str, float] = {}
        measured = by_scene.get(id(s), [])
        for row, _ in FRAME_STATS:
            v = [f[row.key] for f in measured if math.isfinite(f[row.key])]
            vals[row.key] = float(np.mean(v)) if v else math.nan
        vals.update(motion_stats(replace(index, scenes=[s], splits={})))
        per_scene.append(vals)
    rep.scenes = len(per_scene)
    for key in rep.value:
        rep.scene_lo[key], rep.scene_median[key], rep.scene_hi[key] = spread([p[key] for p in per_scene])


def label_files_stats(paths: Sequence[str | Path], grid: GridSpec, label_format: str = "occ3d") -> list[StatsReport]:
    """One report per bare label file (no poses: the motion rows are NaN)."""
    out = []
    for p in paths:
        lab = load_labels(p, label_format, grid)
        fs = frame_stats(lab.semantics, lab.mask_lidar, lab.mask_camera, grid)
        out.append(_report(Path(p).name, [fs], {r.key: math.nan for r in MOTION_STATS}))
    return out


def reference_band(values: Sequence[float]) -> tuple[float, float]:
    """The range a statistic of a look-alike dataset should fall in, given reference values
    (e.g. the real frames): their span widened on each side by half its width or a quarter of
    its midpoint, whichever is wider (4.9 and 6.1 % occupied give 3.5-7.5 %)."""
    lo, hi = float(min(values)), float(max(values))
    pad = max((hi - lo) / 2, abs(lo + hi) / 8)
    return lo - pad, hi + pad


# The real values behind the README's statistics table, as this module measures them: the frame
# rows of the two real Occ3D-nuScenes fixture frames (tests/fixtures/nuscenes/occ3d_frame_{a,b}_
# labels.npz), the motion rows of the fixture pickle's 81 keyframes (nuscenes_mini_infos_val.pkl).
# Constants, so that ``--check`` works where the fixtures are not (a wheel); a test recomputes
# them from the fixtures. ``ego_stopped_pct`` is 0 on the fixture and not in the table: no band.
REAL_REFERENCE: dict[str, tuple[float, ...]] = {
    "occupied_pct": (6.1081, 4.8605),
    "empty_columns_pct": (61.0325, 55.6325),
    "ground_columns_pct": (28.5625, 35.2325),
    "isolated_pct": (0.2200, 0.5272),
    "lonely_class_pct": (0.5858, 1.8742),
    "manmade_top_diff_pct": (46.1282, 44.5889),
    "vegetation_top_diff_pct": (68.5648, 57.9952),
    "vehicle_small_pct": (42.8571, 71.7949),
    "car_height_m": (2.6, 1.6),
    "lidar_visible_pct": (92.3718, 97.3479),
    "camera_visible_pct": (58.4877, 74.4302),
    "road_levels": (1.0, 6.0),
    "ego_yaw_rate_p90_dps": (21.1286,),
    "ego_speed_median_mps": (4.8860,),
    "pedestrians_moving_pct": (70.9629,),
}
# The real range of each statistic (the real span widened, ``reference_band``).
REAL_BAND: dict[str, tuple[float, float]] = {k: reference_band(v) for k, v in REAL_REFERENCE.items()}

# One small synthetic world of ``world_stats`` (what a user's first ``occtens synth``
# with other sizes gives; the spread between such worlds is what a default-set mean hides).
WORLD_SIZE: dict[str, int] = {"train_scenes": 1, "val_scenes": 1, "frames": 12}


def spread(values: Sequence[float]) -> tuple[float, float, float]:
    """(min, median, max) of the finite ``values`` (NaN, NaN, NaN when none is)."""
    v = np.asarray([x for x in values if math.isfinite(x)], np.float64)
    if not len(v):
        return math.nan, math.nan, math.nan
    return float(v.min()), float(np.median(v)), float(v.max())


def band_misses(values: dict[str, float], band: dict[str, tuple[float, float]] | None = None) -> list[tuple[str, float, float, float]]:
    """(key, value, lo, hi) of every statistic whose value lies outside its band (REAL_BAND by
    default). A NaN value (nothing to measure: no car, no poses) is not a miss; the tables show it
    as "-"."""
    band = REAL_BAND if band is None else band
    out = []
    for row in [r for r, _ in FRAME_STATS] + list(MOTION_STATS):
        v = values.get(row.key, math.nan)
        if row.key in band and math.isfinite(v) and not band[row.key][0] <= v <= band[row.key][1]:
            out.append((row.key, v, *band[row.key]))
    return out


def world_stats(seed: int, max_frames: int | None = None, size: dict[str, int] | None = None) -> StatsReport:
    """The report of one freshly generated synthetic world (``WORLD_SIZE`` unless ``size``),
    named ``seed N``; it is written to a temporary folder that is removed afterwards."""
    from occtens.data.readers.occ3d import read_occ3d
    from occtens.data.synthetic import SynthConfig, generate_dataset

    with tempfile.TemporaryDirectory(prefix="occtens-stats-") as d:
        generate_dataset(d, SynthConfig(seed=seed, workers=1, **(size or WORLD_SIZE)))
        return index_stats(read_occ3d(d), f"seed {seed}", max_frames)


def _fmt(v: float, unit: str) -> str:
    if not math.isfinite(v):
        return "-"
    return f"{v:.2f}" if unit in ("%", "m") and abs(v) < 10 else f"{v:.1f}"


def format_table(reports: Sequence[StatsReport], ranges: bool = False) -> str:
    """A markdown table, one column per report (with the per-frame range when ``ranges``)."""
    head = "| statistic | " + " | ".join(r.name for r in reports) + " |"
    lines = [head, "|---|" + "---|" * len(reports)]
    for row in [r for r, _ in FRAME_STATS] + list(MOTION_STATS):
        cells = []
        for rep in reports:
            v = rep.value.get(row.key, math.nan)
            cell = _fmt(v, row.unit)
            if ranges and rep.frames > 1 and math.isfinite(v) and row not in MOTION_STATS:
                cell += f" ({_fmt(rep.lo[row.key], row.unit)}-{_fmt(rep.hi[row.key], row.unit)})"
            cells.append(cell)
        lines.append(f"| {row.title} ({row.unit}) | " + " | ".join(cells) + " |")
    notes = [f"{r.name}: {r.note}" for r in reports if r.note]
    return "\n".join(lines + notes)


def _band_cell(key: str, unit: str) -> str:
    if key not in REAL_BAND:
        return "-"
    lo, hi = REAL_BAND[key]
    return f"{_fmt(lo, unit)} .. {_fmt(hi, unit)}"


def format_spread(rep: StatsReport) -> str:
    """One index's statistics across its scenes: the pooled mean, the per-scene min / median /
    max and the real range (``OUT`` marks a mean outside it; a scene may leave it)."""
    lines = [f"{rep.name}: spread over {rep.scenes} scenes",
             "| statistic | mean | scene min | scene median | scene max | real range |", "|---|---|---|---|---|---|"]
    for row in [r for r, _ in FRAME_STATS] + list(MOTION_STATS):
        v = rep.value.get(row.key, math.nan)
        out = " OUT" if band_misses({row.key: v}) else ""
        cells = [_fmt(v, row.unit) + out] + [_fmt(d.get(row.key, math.nan), row.unit)
                                              for d in (rep.scene_lo, rep.scene_median, rep.scene_hi)]
        lines.append(f"| {row.title} ({row.unit}) | " + " | ".join(cells) + f" | {_band_cell(row.key, row.unit)} |")
    return "\n".join(lines)


def format_worlds(reports: Sequence[StatsReport]) -> str:
    """The means of several worlds (one report each): their min / median / max, the real range
    and the worlds whose mean leaves it, with the value."""
    lines = [f"{len(reports)} worlds: spread of the world means",
             "| statistic | world min | world median | world max | real range | out of range |", "|---|---|---|---|---|---|"]
    for row in [r for r, _ in FRAME_STATS] + list(MOTION_STATS):
        vals = [r.value.get(row.key, math.nan) for r in reports]
        outs = [f"{r.name}: {_fmt(v, row.unit)}" for r, v in zip(reports, vals) if band_misses({row.key: v})]
        cells = [_fmt(x, row.unit) for x in spread(vals)]
        lines.append(f"| {row.title} ({row.unit}) | " + " | ".join(cells)
                     + f" | {_band_cell(row.key, row.unit)} | {', '.join(outs) or '-'} |")
    return "\n".join(lines)

