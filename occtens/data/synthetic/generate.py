"""Generate a synthetic dataset in exactly the Occ3D-nuScenes release layout (contract 1).

::

    OUT/annotations.json                       splits, per-scene time-ordered frames, ego poses
    OUT/gts/<scene>/<token>/labels.npz         semantics, mask_lidar, mask_camera (200,200,16) uint8
    OUT/agents.json                            agent boxes per frame, global frame
    OUT/perception/...                         the same layout with perception-noised semantics

Determinism: every random draw comes from ``SeedSequence([seed, split, scene])``; tokens are
hashes of (seed, split, scene, frame); npz files are written with fixed zip timestamps (numpy's
``savez`` stamps the current time into the archive, which would break byte identity). So the same
config gives byte-identical files, with any number of workers.

The ego pose written to ``annotations.json`` is rounded first and the frame is rendered from the
rounded pose, so labels and poses agree exactly.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import time
import zipfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from occtens.grid import OCC3D_NUSCENES, GridSpec
from occtens.io import atomic_write_bytes, atomic_write_json

from .config import SynthConfig
from .frames import LIDAR, AgentPose, FrameRenderer
from .lidar import Scanner, scan_scene
from .network import Network, make_network
from .noise import perceive
from .traffic import Trajectories, simulate_world
from .world import RES, WorldRaster, paint_world

__all__ = [
    "SynthSummary", "SceneResult", "generate_dataset", "generate_scene", "scene_name", "scene_rngs", "frame_token", "npz_bytes",
]

# the seed-tree branch of each kind of scene: SeedSequence([seed, SPLITS[kind], scene]). "unseen" (val
# scenes of `occtens synth --unseen`) is a branch no train split of any seed draws from
SPLITS = {"train": 1, "val": 2, "unseen": 3}
TRAIN_BRANCHES = ("train",)  # the branches a training split is ever drawn from
AGENT_RADIUS = 75.0  # m: boxes listed per frame (the collision raster spans +-50 m)
# m around the ego path that is rasterized: the grid's half-diagonal (56.6 m) and the lidar's range
WINDOW_MARGIN = float(LIDAR["max_range"]) + 2.0
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
# keyframes the lidar of a scene sweeps at least (a nuScenes scene: 20 s at 2 Hz); see _simulate
SEQUENCE_FRAMES = 40
NETWORK_ATTEMPTS = 8  # street networks tried per scene for an ego drive in the real range


def scene_rngs(seed: int, split: str, idx: int) -> tuple[np.random.Generator, np.random.Generator]:
    """The two random streams of a scene: the world (map, traffic) and the perception noise.

    Seeded by (seed, split, scene index) only, so a scene never depends on how many others are
    generated, in which order, or by how many workers; val scenes branch off differently."""
    ss = np.random.SeedSequence([seed, SPLITS[split], idx])
    rng_world, rng_noise = (np.random.default_rng(s) for s in ss.spawn(2))
    return rng_world, rng_noise


def scene_name(seed: int, split: str, idx: int) -> str:
    return f"synth-s{seed}-{split}-{idx:03d}"


def frame_token(seed: int, split: str, idx: int, frame: int) -> str:
    """32 hex characters, like a nuScenes sample token, derived from the seed."""
    return hashlib.sha256(f"occtens-synth|{seed}|{split}|{idx}|{frame}".encode()).hexdigest()[:32]


def npz_bytes(arrays: dict[str, np.ndarray], level: int = 1) -> bytes:
    """An ``np.load``-able npz archive with fixed timestamps (byte-identical for equal arrays)."""
    buf = io.BytesIO()
    comp = zipfile.ZIP_DEFLATED if level > 0 else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", compression=comp, compresslevel=level if level > 0 else None) as zf:
        for key, arr in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_TIME)
            info.compress_type = comp
            info.external_attr = 0o644 << 16
            if level > 0:
                info._compresslevel = level  # type: ignore[attr-defined]  # honoured by ZipFile.open (an alias from 3.13)
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


@dataclass
class SceneResult:
    name: str
    split: str
    infos: dict[str, dict[str, Any]]  # token -> annotations.json frame entry
    agents: dict[str, list[dict[str, Any]]]  # token -> boxes
    class_voxels: np.ndarray  # (num_classes,) int64 voxel counts over the scene's frames
    ego_speed: np.ndarray  # (T,) m/s, for the summary


@dataclass
class SynthSummary:
    out_dir: str
    scenes: dict[str, list[str]]
    frames: int
    class_voxels: dict[str, int]
    seconds: float
    ego_speed_mean: float
    ego_stopped_fraction: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def frames_per_s(self) -> float:
        return self.frames / max(self.seconds, 1e-9)

    def classes_present(self, grid: GridSpec = OCC3D_NUSCENES) -> list[str]:
        return [n for i, n in enumerate(grid.class_names) if i != grid.free_index and self.class_voxels.get(n, 0) > 0]


def _round(x: float, nd: int) -> float:
    v = round(float(x), nd)
    return 0.0 if v == 0 else v  # no "-0.0" in the JSON


def generate_scene(cfg: SynthConfig, split: str, idx: int, out_dir: str | os.PathLike, renderer: FrameRenderer | None = None) -> SceneResult:
    """Draw one world, simulate it, scan it (style "lidar"), and write its frames (and their noised copies)."""
    grid = OCC3D_NUSCENES
    out = Path(out_dir)
    renderer = renderer or FrameRenderer(grid)
    rng_world, rng_noise = scene_rngs(cfg.seed, split, idx)
    name = scene_name(cfg.seed, split, idx)
    traj, statics, facts, net = _simulate(rng_world, cfg.frames, cfg.frame_interval_us / 1e6)
    ego_xy = traj.xy[0]
    world = paint_world(net, rng_world, ego_xy.min(0) - WINDOW_MARGIN, ego_xy.max(0) + WINDOW_MARGIN, statics, facts["zones"])
    hits = static = None
    if cfg.style == "lidar":
        hits = scan_scene(Scanner(world, grid), rng_world, traj.labels, traj.sizes, traj.xy, traj.yaw, cfg.lidar_sweeps)
        static = renderer.static_codes(world, hits.static)
    base_ts = 1_600_000_000_000_000 + ((cfg.seed % 10_000) * 10_000 + SPLITS[split] * 1000 + idx) * 3_600_000_000
    tokens = [frame_token(cfg.seed, split, idx, f) for f in range(cfg.frames)]
    infos: dict[str, dict[str, Any]] = {}
    agents_out: dict[str, list[dict[str, Any]]] = {}
    counts = np.zeros(grid.num_classes, np.int64)
    static_boxes = _StaticBoxes(world)
    for f, tok in enumerate(tokens):
        ex, ey, qw, qz = _written_pose(traj, f)
        yaw_w = 2.0 * math.atan2(qz, qw)  # render from exactly what is written
        moving = _moving_agents(world, traj, f, ex, ey)
        agents_out[tok] = [_box(p) for _, p in moving] + static_boxes.near(ex, ey)
        if hits is None:
            sem, g_ego = renderer.semantics(world, ex, ey, yaw_w, [p for _, p in moving])
        else:
            sem, g_ego = renderer.observed(world, static, hits.agents, ex, ey, yaw_w, moving)
        ml, mc = renderer.masks(sem, g_ego)
        if hits is not None:  # a labelled voxel was hit by some sweep: observed, as in Occ3D's
            ml |= (sem != grid.free_index).view(np.uint8)  # accumulated lidar visibility
        counts += np.bincount(sem.ravel(), minlength=grid.num_classes)
        rel = f"gts/{name}/{tok}/labels.npz"
        atomic_write_bytes(out / rel, npz_bytes({"semantics": sem, "mask_lidar": ml, "mask_camera": mc}, cfg.compress_level))
        if cfg.perception_noise:
            noisy = perceive(sem, grid, rng_noise)
            atomic_write_bytes(
                out / "perception" / rel, npz_bytes({"semantics": noisy, "mask_lidar": ml, "mask_camera": mc}, cfg.compress_level)
            )
        infos[tok] = {
            "timestamp": int(base_ts + f * cfg.frame_interval_us),
            "ego_pose": {"translation": [ex, ey, 0.0], "rotation": [qw, 0.0, 0.0, qz]},
            "gt_path": rel,
            "prev": tokens[f - 1] if f > 0 else "",
            "next": tokens[f + 1] if f + 1 < cfg.frames else "",
            "camera_sensor": {},
        }
    return SceneResult(name, split, infos, agents_out, counts, traj.speed[0, : cfg.frames].copy())


def _simulate(rng: np.random.Generator, frames: int, dt_frame: float) -> tuple[Trajectories, list, dict, Network]:
    """A street network and its traffic for a scene of ``frames`` keyframes, simulated for at least
    ``SEQUENCE_FRAMES`` (the lidar sweeps of the whole sequence label every frame, as Occ3D
    accumulates a whole 20 s nuScenes scene, so a short scene is as dense as the real release's
    frames, not a sparse excerpt). A network on which no ego drive over the written frames falls
    inside the real motion range (``simulate_world``) is replaced, at most ``NETWORK_ATTEMPTS`` times."""
    for _ in range(NETWORK_ATTEMPTS):
        net = make_network(rng)
        traj, statics, facts = simulate_world(net, rng, max(frames, SEQUENCE_FRAMES), dt_frame, held=frames)
        if facts["ego_in_band"]:
            break
    return traj, statics, facts, net


def _written_pose(traj: Trajectories, f: int) -> tuple[float, float, float, float]:
    """The ego pose of frame f as written to annotations.json: x, y and the (w, z) quaternion."""
    yaw = float(traj.yaw[0, f])
    return (
        _round(traj.xy[0, f, 0], 4), _round(traj.xy[0, f, 1], 4), _round(math.cos(yaw / 2), 9), _round(math.sin(yaw / 2), 9),
    )


def _moving_agents(world: WorldRaster, traj: Trajectories, f: int, ex: float, ey: float) -> list[tuple[int, AgentPose]]:
    """(trajectory index, pose) of the moving agents near the ego at frame f, inside the world raster
    (index 0 is the ego itself: never labelled, as in Occ3D)."""
    d = np.hypot(traj.xy[1:, f, 0] - ex, traj.xy[1:, f, 1] - ey)
    out = []
    for i in np.nonzero(d < AGENT_RADIUS)[0] + 1:
        x, y = float(traj.xy[i, f, 0]), float(traj.xy[i, f, 1])
        if not (world.x0 < x < world.x0 + world.shape[0] * RES and world.y0 < y < world.y0 + world.shape[1] * RES):
            continue
        size = tuple(float(v) for v in traj.sizes[i])
        out.append((int(i), AgentPose(int(traj.labels[i]), x, y, float(traj.yaw[i, f]), size, world.ground_at(x, y))))  # type: ignore[arg-type]
    return out


class _StaticBoxes:
    """The parked vehicles' boxes (ground height looked up once), listed per frame near the ego."""

    def __init__(self, world: WorldRaster):
        self.poses = [AgentPose(a.label, a.x, a.y, a.yaw, a.size, world.ground_at(a.x, a.y)) for a in world.statics]
        self.xy = np.array([[a.x, a.y] for a in world.statics]).reshape(-1, 2)

    def near(self, ex: float, ey: float) -> list[dict[str, Any]]:
        d = np.hypot(self.xy[:, 0] - ex, self.xy[:, 1] - ey)
        return [_box(self.poses[k]) for k in np.nonzero(d < AGENT_RADIUS)[0]]


def _box(p: AgentPose) -> dict[str, Any]:
    return {
        "label": int(p.label),
        "center": [_round(p.x, 3), _round(p.y, 3), _round(p.z0 + p.size[2] / 2, 3)],
        "size": [_round(v, 3) for v in p.size],
        "yaw": _round(math.atan2(math.sin(p.yaw), math.cos(p.yaw)), 5),
    }


def _scene_job(args: tuple[dict[str, Any], str, int, str]) -> SceneResult:
    cfg_d, split, idx, out = args
    return generate_scene(SynthConfig(**cfg_d), split, idx, out)


def generate_dataset(out_dir: str | os.PathLike, cfg: SynthConfig | None = None, progress: bool = False) -> SynthSummary:
    """Write a whole synthetic dataset to ``out_dir`` and return what was written.

    ``annotations.json`` and ``agents.json`` are written last (atomically), so an interrupted run
    never leaves a layout whose index names missing label files.
    """
    cfg = (cfg or SynthConfig()).validate()
    grid = OCC3D_NUSCENES
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: output path exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    val_kind = "unseen" if cfg.unseen else "val"
    jobs = [("train", i) for i in range(cfg.train_scenes)] + [(val_kind, i) for i in range(cfg.val_scenes)]
    results: list[SceneResult] = []
    bar = None
    if progress:

        bar = tqdm(total=len(jobs), desc="synth scenes", unit="scene")
    if cfg.workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=min(cfg.workers, len(jobs))) as ex:
            for r in ex.map(_scene_job, [(cfg.to_dict(), s, i, str(out)) for s, i in jobs]):
                results.append(r)
                if bar:
                    bar.update(1)
    else:
        renderer = FrameRenderer(grid)
        for s, i in jobs:
            results.append(generate_scene(cfg, s, i, out, renderer))
            if bar:
                bar.update(1)
    if bar:
        bar.close()
    splits = {
        "train_split": [r.name for r in results if r.split == "train"],
        "val_split": [r.name for r in results if r.split == val_kind],
    }
    ann = {**splits, "scene_infos": {r.name: r.infos for r in results}}
    agents = {"format": "occtens-agents", "version": 1, "frame": "global", "scenes": {r.name: r.agents for r in results}}
    roots = [out] + ([out / "perception"] if cfg.perception_noise else [])
    for root in roots:
        atomic_write_json(root / "agents.json", agents, indent=None)
        atomic_write_json(root / "annotations.json", ann, indent=None)
    counts = np.sum([r.class_voxels for r in results], axis=0)
    speed = np.concatenate([r.ego_speed for r in results])
    return SynthSummary(
        out_dir=str(out),
        scenes={"train": splits["train_split"], "val": splits["val_split"]},
        frames=sum(len(r.infos) for r in results),
        class_voxels={n: int(counts[i]) for i, n in enumerate(grid.class_names)},
        seconds=time.perf_counter() - t0,
        ego_speed_mean=float(speed.mean()),
        ego_stopped_fraction=float((speed < 0.3).mean()),
    )
