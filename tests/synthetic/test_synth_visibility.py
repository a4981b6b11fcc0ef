"""The visibility model: occlusion behind buildings, the sky, camera frustums.

Hand-built scenes with an independent 3-D line-of-sight check, plus the same check on a frame
of a generated world (where the sensor height is known exactly).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from occtens.data.synthetic.frames import CAMERA_HEIGHT, CAMERAS, LIDAR, FrameRenderer
from occtens.data.synthetic.network import make_network
from occtens.data.synthetic.traffic import simulate_world
from occtens.data.synthetic.world import paint_world
from occtens.grid import OCC3D_NUSCENES as G

FREE, ROAD, MANMADE, VEG = 17, 11, 15, 16
XC, YC = G.voxel_centers(0), G.voxel_centers(1)
ZLO = G.range_min[2] + np.arange(16) * 0.4


@pytest.fixture(scope="module")
def renderer() -> FrameRenderer:
    return FrameRenderer(G)


def _flat(k_ground: int = 1) -> np.ndarray:
    sem = np.full((200, 200, 16), FREE, np.uint8)
    sem[:, :, k_ground] = ROAD
    return sem


def _ix(x: float) -> int:
    return int(np.floor((x - G.range_min[0]) / 0.4))


def _los_blocked(sem: np.ndarray, zs: float, targets: np.ndarray, n: int = 600) -> np.ndarray:
    """Independent 3-D march: is the segment lidar -> top-centre of each target voxel blocked by an
    occupied voxel (other than those of the target's own column)? targets: (N, 3) indices."""
    src = np.array([LIDAR["x"], LIDAR["y"], zs])
    dst = np.stack([XC[targets[:, 0]], YC[targets[:, 1]], ZLO[targets[:, 2]] + 0.39], -1)
    t = np.linspace(0.0, 1.0, n)[None, :, None]
    p = src[None, None, :] + t * (dst - src)[:, None, :]
    idx = np.floor((p - np.asarray(G.range_min)) / 0.4).astype(int)
    inside = np.all((idx >= 0) & (idx < np.array([200, 200, 16])), -1)
    idx = np.clip(idx, 0, [199, 199, 15])
    occ = sem[idx[..., 0], idx[..., 1], idx[..., 2]] != FREE
    own = (np.abs(idx[..., 0] - targets[:, None, 0]) <= 1) & (np.abs(idx[..., 1] - targets[:, None, 1]) <= 1)
    return np.any(occ & inside & ~own, axis=1)


def test_wall_occludes_what_is_behind_it(renderer):
    sem = _flat()
    i0, i1 = _ix(10.0), _ix(10.8)
    j0, j1 = _ix(-6.0), _ix(6.0)
    sem[i0 : i1 + 1, j0:j1, 1:] = MANMADE  # a 0.8 m thick wall from the ground to the grid top
    ground_ego = -0.2  # the road surface (top of voxel 1)
    ml, mc = renderer.masks(sem, ground_ego)
    jm = slice(_ix(-1.5), _ix(1.5))
    behind = ml[_ix(14.0) : _ix(35.0), jm, :]
    assert behind.sum() == 0, "nothing behind the wall is observed (the wall is taller than every ray)"
    front = ml[_ix(4.0) : _ix(9.0), jm, 1]
    assert front.all(), "the road in front of the wall is observed"
    face = ml[i0, _ix(0.0), :]
    zs = ground_ego + LIDAR["height"]
    r = XC[i0] - LIDAR["x"]
    for k in range(1, 16):  # the facing side of the wall inside the lidar's vertical fov
        top_slope = (ZLO[k] + 0.4 - zs) / r
        bot_slope = (ZLO[k] - zs) / r
        expect = top_slope >= math.tan(math.radians(LIDAR["fov_down"])) and bot_slope <= math.tan(math.radians(LIDAR["fov_up"]))
        assert bool(face[k]) == expect, (k, face[k], expect)
    assert ml[i1 + 1 :, jm].sum() == 0 and mc[i1 + 1 :, jm].sum() == 0
    # the same wall, lower than the sensor: the far road is visible again beyond its shadow
    sem2 = _flat()
    sem2[i0 : i1 + 1, j0:j1, 1:4] = MANMADE  # top at z = 0.6 m < sensor height 1.64 m
    ml2, _ = renderer.masks(sem2, ground_ego)
    shadow_end = LIDAR["x"] + (XC[i1] + 0.2 - LIDAR["x"]) * (zs - (-0.2)) / (zs - 0.6)
    assert ml2[_ix(shadow_end + 1.5) : _ix(35.0), jm, 1].all()
    assert ml2[_ix(11.5) : _ix(shadow_end - 1.0), jm, 1].sum() == 0


def test_sky_is_unobserved_and_ceilings_hide_what_is_above(renderer):
    sem = _flat()
    ml, _ = renderer.masks(sem, -0.2)
    # rays that go up into an empty sky return nothing: high free voxels are not observed
    assert ml[:, :, 7:].sum() == 0  # voxel 7 starts at 1.8 m, above the sensor (1.64 m)
    # free air just above the road near the car is observed (downward rays hit the road)
    assert ml[_ix(6.0) : _ix(12.0), _ix(-1.0) : _ix(1.0), 2].all()
    # a canopy over the road: the road under it stays visible, the air above it does not
    sem[_ix(15.0) : _ix(20.0), _ix(-3.0) : _ix(3.0), 8:12] = VEG
    ml, _ = renderer.masks(sem, -0.2)
    assert ml[_ix(16.0) : _ix(19.0), _ix(-1.0) : _ix(1.0), 1].all()
    assert ml[_ix(16.0) : _ix(19.0), _ix(-1.0) : _ix(1.0), 12:].sum() == 0
    # and air above the sensor in front of the crown is now observed: those rays hit the crown
    # (without the tree the same voxels were unobserved, see the first assertion)
    assert ml[_ix(12.0) : _ix(14.5), _ix(-1.0) : _ix(1.0), 7].all()


def _camera_coverage(zc: float) -> np.ndarray:
    """Independent frustum test with angles: (X, Y, Z) bool, voxel centre inside some camera."""
    cx, cy = np.meshgrid(XC, YC, indexing="ij")
    zm = ZLO + 0.2
    cover = np.zeros((200, 200, 16), bool)
    for _, px, py, yaw, hfov, vfov in CAMERAS:
        dx, dy = cx - px, cy - py
        az = np.degrees(np.arctan2(dy, dx)) - yaw
        az = (az + 180.0) % 360.0 - 180.0
        fwd = np.hypot(dx, dy) * np.cos(np.radians(az))
        inh = (np.abs(az) <= hfov / 2 - 1e-6) & (fwd > 0.3)
        elev = np.degrees(np.arctan2(zm[None, None, :] - zc, np.maximum(fwd, 1e-6)[..., None]))
        cover |= inh[..., None] & (np.abs(elev) <= vfov / 2 - 1e-6)
    return cover


def test_camera_mask_is_lidar_mask_inside_the_frustums(renderer):
    sem = _flat()
    sem[_ix(-20.0) : _ix(-19.2), :, 1:] = MANMADE
    sem[:, _ix(12.0) : _ix(12.8), 1:] = MANMADE
    ground_ego = -0.2
    ml, mc = renderer.masks(sem, ground_ego)
    assert np.all(mc <= ml), "mask_camera is a subset of mask_lidar"
    cover = _camera_coverage(ground_ego + CAMERA_HEIGHT)
    assert mc[~cover].sum() == 0, "nothing outside every camera frustum is in mask_camera"
    # strictly inside the frustums (away from the boundaries) the camera keeps what the lidar saw
    inner = cover & _camera_coverage_margin(ground_ego + CAMERA_HEIGHT)
    assert np.array_equal(mc[inner & (ml > 0)], ml[inner & (ml > 0)])
    # the blind ground right beside the car (below every camera's vertical fov) is not covered
    assert mc[_ix(-0.5) : _ix(0.5), _ix(1.5) : _ix(2.5), 1].sum() == 0
    assert mc.sum() > 0.5 * ml.sum()


def _camera_coverage_margin(zc: float) -> np.ndarray:
    """Voxels whose centre is inside some frustum with a 2 degree margin on every side."""
    cx, cy = np.meshgrid(XC, YC, indexing="ij")
    zm = ZLO + 0.2
    cover = np.zeros((200, 200, 16), bool)
    for _, px, py, yaw, hfov, vfov in CAMERAS:
        dx, dy = cx - px, cy - py
        az = (np.degrees(np.arctan2(dy, dx)) - yaw + 180.0) % 360.0 - 180.0
        fwd = np.hypot(dx, dy) * np.cos(np.radians(az))
        inh = (np.abs(az) <= hfov / 2 - 2) & (fwd > 1.0)
        elev = np.degrees(np.arctan2(zm[None, None, :] - zc, np.maximum(fwd, 1e-6)[..., None]))
        cover |= inh[..., None] & (np.abs(elev) <= vfov / 2 - 2)
    return cover


def test_generated_frame_masks_agree_with_3d_line_of_sight(renderer):
    """Pooled over four generated worlds: the 2.5-D model's disagreement with the exact line of
    sight depends on the scene (a tree crown hanging at sensor height next to the ego costs a
    few per cent in one world), so one world alone says little about the model."""
    seen_blocked, seen_clear = [], []
    for seed in (7, 8, 9, 10):
        rng = np.random.default_rng(seed)
        net = make_network(rng)
        traj, statics, facts = simulate_world(net, rng, 3, 0.5)
        ego = traj.xy[0, 1]
        world = paint_world(net, rng, ego - 60.0, ego + 60.0, statics, facts["zones"])
        sem, g_ego = renderer.semantics(world, float(ego[0]), float(ego[1]), float(traj.yaw[0, 1]), [])
        ml, mc = renderer.masks(sem, g_ego)
        zs = g_ego + LIDAR["height"]
        occ = sem != FREE
        kg = np.argmax(occ, -1)
        has = occ.any(-1)
        r = np.hypot(XC[:, None] - LIDAR["x"], YC[None, :])
        pick = np.argwhere(has & (r > 6.0) & (r < 45.0))
        pick = pick[np.random.default_rng(0).choice(len(pick), size=min(3000, len(pick)), replace=False)]
        targets = np.concatenate([pick, kg[pick[:, 0], pick[:, 1]][:, None]], 1)
        blocked = _los_blocked(sem, zs, targets)
        seen = ml[targets[:, 0], targets[:, 1], targets[:, 2]] > 0
        assert blocked.sum() > 100 and (~blocked).sum() > 100, "each frame must show both cases"
        seen_blocked.append(seen[blocked])
        seen_clear.append(seen[~blocked])
        assert np.all(mc <= ml)
    assert np.concatenate(seen_blocked).mean() < 0.05, np.concatenate(seen_blocked).mean()  # hidden: masked
    assert np.concatenate(seen_clear).mean() > 0.9, np.concatenate(seen_clear).mean()  # clear line of sight: observed
