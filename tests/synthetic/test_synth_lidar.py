"""The simulated lidar (Occ3D-style labelling) on hand-built worlds, checked against geometry
written here: scan rings on flat ground, nothing behind a wall, agents hit on the side that
faces the sensor and kept in their box frame."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from synth_helpers import load_json, load_labels  # noqa: E402

from occtens.data.synthetic import SynthConfig, generate_dataset  # noqa: E402
from occtens.data.synthetic.frames import AGENT_CELL, LIDAR, AgentPose, FrameRenderer  # noqa: E402
from occtens.data.synthetic.lidar import Scanner, scan_scene  # noqa: E402
from occtens.data.synthetic.world import NONE, RES, WorldRaster, vehicle_top_profile  # noqa: E402
from occtens.grid import OCC3D_NUSCENES as G  # noqa: E402

ROAD, MANMADE, CAR, FREE = 11, 15, 4, 17
GH = -0.2  # ground surface: inside level 2 (-0.2 m is 0.8 m above the grid floor at -1.0 m)
GROUND_TOP = 0.2  # top face of level 2


def _world(wall: bool) -> WorldRaster:
    """A flat road 160 x 160 m around the origin, optionally a 4 m high wall at x in [10, 10.6]."""
    n = 800
    x0 = y0 = -80.0
    ocls = np.full((n, n), NONE, np.uint8)
    obot = np.zeros((n, n), np.float32)
    otop = np.zeros((n, n), np.float32)
    if wall:
        X = x0 + (np.arange(n) + 0.5) * RES
        Y = y0 + (np.arange(n) + 0.5) * RES
        m = ((X >= 10.0) & (X < 10.6))[:, None] & (np.abs(Y) < 6.0)[None, :]
        ocls[m], obot[m], otop[m] = MANMADE, -0.4, 4.0
    return WorldRaster(
        x0=x0, y0=y0, gcls=np.full((n, n), ROAD, np.uint8), gh=np.full((n, n), GH, np.float32),
        ocls=ocls, obot=obot, otop=otop, cbot=np.full((n, n), 99.0, np.float32), ctop=np.full((n, n), -99.0, np.float32),
        statics=[],
    )


def _sweep(world: WorldRaster, agents=()):
    sc = Scanner(world, G)
    acc = np.zeros((world.shape[0] * world.shape[1], 16), bool)
    hits: dict = {}
    sx = world.x0 + (int((0.0 - world.x0) / RES) + 0.5) * RES  # the scanner snaps to the cell centre
    sc.sweep(0.0, 0.0, GH + LIDAR["height"], list(agents), acc, hits)
    cells, level = np.nonzero(acc)
    ix, iy = np.divmod(cells, world.shape[1])
    x = world.x0 + (ix + 0.5) * RES - sx
    y = world.y0 + (iy + 0.5) * RES - sx
    return x, y, level, hits


def test_flat_ground_is_hit_on_scan_rings():
    x, y, level, _ = _sweep(_world(wall=False))
    assert len(x) > 3000
    assert np.all(level == 2), "every return is on the ground voxel"
    r = np.hypot(x, y)
    zs = GH + LIDAR["height"]
    elev = np.radians(np.linspace(LIDAR["fov_down"], LIDAR["fov_up"], LIDAR["beams"]))
    rings = (GROUND_TOP - zs) / np.tan(elev[elev < 0])  # where each descending beam meets the top face
    rings = rings[rings < LIDAR["max_range"]]
    gap = np.abs(r[:, None] - rings[None, :]).min(1)
    assert np.quantile(gap, 0.99) < LIDAR["dr"] + 2 * RES, np.quantile(gap, 0.99)
    # between two far rings nothing is hit (the scan-ring pattern of real frames)
    far = np.sort(rings)[-2:]
    between = (r > far[0] + 1.0) & (r < far[1] - 1.0)
    assert far[1] - far[0] > 3.0 and between.sum() == 0
    assert r.min() > (zs - GROUND_TOP) / math.tan(math.radians(-LIDAR["fov_down"])) - 0.5  # the blind circle


def test_nothing_behind_a_wall_is_hit():
    x, y, level, _ = _sweep(_world(wall=True))
    behind = (x > 10.8) & (np.abs(y) < 4.0)
    assert behind.sum() == 0
    face = (x >= 10.0) & (x < 10.4) & (np.abs(y) < 4.0)
    # the facing side of the wall up to its top voxel (3.8 m: level 11; the highest beam reaches
    # 1.64 + 10 tan(10.67 deg) = 3.5 m there, inside level 11)
    assert set(level[face]) == set(range(2, 12)), sorted(set(level[face]))
    front = (x > 3.5) & (x < 9.5) & (np.abs(y) < 3.0)
    assert front.sum() > 20 and np.all(level[front] == 2)


def test_agent_returns_are_in_its_box_frame_on_the_side_facing_the_sensor():
    car = AgentPose(CAR, 8.0, 0.0, 0.0, (4.5, 1.9, 1.6), GH)
    x, y, _, hits = _sweep(_world(wall=False), [(7, car)])
    cells = hits[7][0].astype(np.float64)
    loc = (cells + 0.5) * AGENT_CELL  # centres in the box frame
    L, W, H = car.size
    assert len(loc) > 30
    assert np.all(np.abs(loc[:, 0]) <= L / 2 + AGENT_CELL) and np.all(np.abs(loc[:, 1]) <= W / 2 + AGENT_CELL)
    assert np.all((loc[:, 2] >= 0) & (loc[:, 2] <= H + AGENT_CELL))
    # the sensor is behind the car (at x = 0): its rear face is hit (by beams that pass over the
    # road up to there: 0.4-1.0 m above the ground), its front face is not; returns lie within one
    # range step (0.35 m) of the face
    low = loc[:, 2] < 0.8
    assert (low & (loc[:, 0] < -L / 2 + 0.6)).sum() > 3
    assert (low & (loc[:, 0] > L / 2 - 0.6)).sum() == 0
    # and the road in the car's shadow is not hit
    assert ((x > 11.5) & (x < 14.0) & (np.abs(y) < 0.4)).sum() == 0


def _floor_reference(sc: Scanner, floor: np.ndarray, sx: float, sy: float, agents) -> tuple[np.ndarray, np.ndarray]:
    """Agent by agent over every (range, azimuth) sample, no angular window: a sample inside an
    agent's footprint takes the agent's top level when it is higher than the floor so far."""
    floor, owner = floor.copy(), np.full(floor.shape, -1, np.int32)
    for slot, (_, a) in enumerate(agents):
        d, rad = math.hypot(a.x - sx, a.y - sy), 0.5 * math.hypot(a.size[0], a.size[1])
        if d <= rad + 0.5:  # the sensor inside the agent's circle: the ego itself, never hit
            continue
        c, s = np.cos(a.yaw), np.sin(a.yaw)
        px, py = sc.ox - np.float32(a.x - sx), sc.oy - np.float32(a.y - sy)
        lx, ly = c * px + s * py, -s * px + c * py
        inside = (np.abs(lx) <= a.size[0] / 2) & (np.abs(ly) <= a.size[1] / 2)
        top = np.float32(a.z0) + vehicle_top_profile(a.label, lx, a.size[0], a.size[2])
        lev = np.clip(np.floor((top - G.range_min[2]) / G.voxel_size[2] + 0.5), 1, 63).astype(np.int32)
        win = inside & (lev > floor)
        floor[win], owner[win] = lev[win], slot
    return floor, owner


def test_agents_raise_the_floor_as_one_agent_after_another_would():
    """The vectorised floor raise (all agents of a sweep at once) against the agent-by-agent
    reference: overlapping cars of one height (the earlier slot owns the overlap), a truck over a
    car (the higher top wins whichever comes first), an agent across the azimuth wrap (angle 0),
    one too far and one around the sensor (neither is hit)."""
    world = _world(wall=True)
    sc = Scanner(world, G)
    truck = 10  # a truck's cab is lower than its box: the profile's second branch
    agents = [
        (1, AgentPose(CAR, 12.0, 0.6, 0.0, (4.5, 1.9, 1.6), GH)),  # across angle 0 (the wrap)
        (2, AgentPose(CAR, 12.5, 1.4, 0.3, (4.5, 1.9, 1.6), GH)),  # overlaps 1, same height
        (3, AgentPose(CAR, -8.0, 9.0, 1.0, (4.2, 1.8, 1.5), GH)),
        (4, AgentPose(truck, -9.0, 10.0, 0.8, (8.0, 2.5, 3.4), GH)),  # overlaps 3, higher
        (5, AgentPose(CAR, -3.0, -15.0, -0.4, (4.5, 1.9, 1.6), GH + 0.6)),  # on a raised ground
        (6, AgentPose(CAR, 0.3, 0.2, 0.0, (4.5, 1.9, 1.6), GH)),  # around the sensor
        (7, AgentPose(CAR, 70.0, 0.0, 0.0, (4.5, 1.9, 1.6), GH)),  # beyond the range
    ]
    nx, ny = world.shape
    i0, j0 = int((0.0 - world.x0) / RES), int((0.0 - world.y0) / RES)
    sx, sy = world.x0 + (i0 + 0.5) * RES, world.y0 + (j0 + 0.5) * RES
    base = (sc.word[np.clip(sc.off + i0 * ny + j0, 0, nx * ny - 1)] & 0xFF).astype(np.int32)
    for order in (agents, agents[::-1]):
        floor = base.copy()
        owner = sc._agents_into_floor(floor, sx, sy, order)
        ref_floor, ref_owner = _floor_reference(sc, base, sx, sy, order)
        np.testing.assert_array_equal(floor, ref_floor)
        np.testing.assert_array_equal(owner, ref_owner)
        slots = {order[k][0]: k for k in range(len(order))}
        owned = {i: int((owner == k).sum()) for i, k in slots.items()}
        assert all(owned[i] > 20 for i in (1, 2, 4, 5)) and owned[6] == owned[7] == 0, owned
    # the two equal cars' overlap goes to whichever comes first; the truck wins over car 3 both ways
    a_fwd = sc._agents_into_floor(base.copy(), sx, sy, agents)
    a_rev = sc._agents_into_floor(base.copy(), sx, sy, agents[::-1])
    overlap = (a_fwd == 0) & (a_rev == len(agents) - 2)  # slot of car 1 forwards, of car 2 reversed
    assert overlap.sum() > 0
    truck_fwd, truck_rev = a_fwd == 3, a_rev == len(agents) - 4
    np.testing.assert_array_equal(truck_fwd, truck_rev)
    # every agent's returns of a sweep land in its own box frame (the sweep splits them by agent)
    acc, hits = np.zeros((nx * ny, 16), bool), {}
    sc.sweep(0.0, 0.0, GH + LIDAR["height"], agents, acc, hits)
    assert {1, 3, 4, 5} <= set(hits) <= {1, 2, 3, 4, 5}  # (car 2 stands mostly behind car 1)
    for i, pose in agents[:5]:
        if i not in hits:
            continue
        loc = (np.concatenate(hits[i]).astype(np.float64) + 0.5) * AGENT_CELL
        L, W, H = pose.size
        assert np.all(np.abs(loc[:, 0]) <= L / 2 + AGENT_CELL) and np.all(np.abs(loc[:, 1]) <= W / 2 + AGENT_CELL), i
        assert np.all((loc[:, 2] >= 0) & (loc[:, 2] <= H + AGENT_CELL)), i


def test_a_scene_scan_labels_the_hits_and_moves_agents_with_their_boxes():
    """scan_scene over a short drive, then the keyframe labels: the road only where returns fell
    (a sparse fraction of the columns), the car's returns follow it from frame to frame."""
    world = _world(wall=True)
    T = 5
    ego_xy = np.stack([np.linspace(-6.0, -2.0, T), np.zeros(T)], -1)
    car_xy = np.stack([np.linspace(4.0, 8.0, T), np.full(T, -4.0)], -1)
    xy = np.stack([ego_xy, car_xy])
    yaw = np.zeros((2, T))
    labels = np.array([CAR, CAR])
    sizes = np.array([[4.08, 1.85, 1.6], [4.5, 1.9, 1.6]])
    hits = scan_scene(Scanner(world, G), np.random.default_rng(0), labels, sizes, xy, yaw, 2)
    R = FrameRenderer(G)
    static = R.static_codes(world, hits.static)
    occupied = []
    for f in (0, T - 1):
        pose = AgentPose(CAR, float(car_xy[f, 0]), float(car_xy[f, 1]), 0.0, tuple(sizes[1]), GH)
        sem, g = R.observed(world, static, hits.agents, float(ego_xy[f, 0]), 0.0, 0.0, [(1, pose)])
        assert g == pytest.approx(GH)
        assert set(np.unique(sem)) <= {ROAD, MANMADE, CAR, FREE}
        road_cols = (sem == ROAD).any(-1).mean()
        assert 0.05 < road_cols < 0.9, road_cols
        assert np.all(np.nonzero(sem == ROAD)[2] == 2)
        ii, jj, _ = np.nonzero(sem == CAR)
        occupied.append((G.range_min[0] + (ii + 0.5) * 0.4 + ego_xy[f, 0], G.range_min[1] + (jj + 0.5) * 0.4))
    for (cx, cy), f in zip(occupied, (0, T - 1)):  # the car's voxels are at its box, in world terms
        assert len(cx) > 20
        assert np.all(np.abs(cx - car_xy[f, 0]) < 2.25 + 0.5) and np.all(np.abs(cy - car_xy[f, 1]) < 0.95 + 0.5)


def test_lidar_style_labels_a_sparse_observed_part_of_the_clean_world(tmp_path):
    """The same seed in both styles: the lidar-style static labels are the clean world's labels at
    the voxels that were hit (the world is the same), far fewer of them, and all lidar-visible."""
    roots = {}
    for style in ("lidar", "clean"):
        roots[style] = tmp_path / style
        generate_dataset(roots[style], SynthConfig(train_scenes=1, val_scenes=0, frames=4, seed=8, style=style))
    infos = {k: load_json(r / "annotations.json")["scene_infos"] for k, r in roots.items()}
    assert infos["lidar"] == infos["clean"]  # same world, same poses
    static = np.array(G.static_classes)
    for info in next(iter(infos["lidar"].values())).values():
        lab = load_labels(roots["lidar"], info)
        clean = load_labels(roots["clean"], info)["semantics"]
        sem = lab["semantics"]
        occ = sem != FREE
        assert occ.mean() < 0.6 * (clean != FREE).mean()
        assert np.all(lab["mask_lidar"][occ] == 1)
        # an ego voxel merges the returns of the four raster cells it covers while the clean label
        # is the one of its centre cell: compare with the clean labels of the voxel and its x/y
        # neighbours (at the same level)
        ii, jj, kk = np.nonzero(occ & np.isin(sem, static))
        ok = (ii > 0) & (ii < 199) & (jj > 0) & (jj < 199)
        ii, jj, kk = ii[ok], jj[ok], kk[ok]
        same = np.zeros(len(ii), bool)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                same |= clean[ii + di, jj + dj, kk] == sem[ii, jj, kk]
        assert len(ii) > 5000 and same.mean() > 0.99, same.mean()
