"""``occtens data stats``: each statistic on a hand-made grid with a known answer, the motion rows
on hand-made poses, and the command on the real fixture frames."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from occtens.cli import main
from occtens.data import stats as S
from occtens.data.index import AgentBox, Frame, Scene, SceneIndex
from occtens.data.poses import pose_matrix
from occtens.grid import OCC3D_NUSCENES as G

FREE, CAR, TRUCK, ROAD, WALK, MANMADE, VEG = 17, 4, 10, 11, 13, 15, 16
FIX = Path(__file__).resolve().parents[1] / "fixtures" / "nuscenes"


def _empty() -> np.ndarray:
    return np.full((10, 10, 4), FREE, np.uint8)


class _G:
    """A 10 x 10 x 4 grid with the Occ3D class list (statistics read only these fields)."""

    free_index = 17
    voxel_size = (0.4, 0.4, 0.4)
    class_names = G.class_names
    class_id = G.class_id


def test_occupancy_and_column_counts():
    sem = _empty()
    sem[0:5, :, 0] = ROAD  # 50 ground columns
    sem[0, 0, 1:3] = MANMADE  # on a ground column
    sem[9, 9, 3] = VEG  # a column without ground
    n_occ = 50 + 2 + 1
    assert S.occupied_pct(sem, _G) == pytest.approx(100 * n_occ / 400)
    assert S.empty_columns_pct(sem, _G) == pytest.approx(100 * (100 - 51) / 100)
    assert S.ground_columns_pct(sem, _G) == pytest.approx(50.0)


def test_isolated_and_lonely_voxels():
    sem = _empty()
    sem[5, 5, 2] = CAR  # alone: isolated and lonely
    sem[0, 0, 0] = MANMADE  # at the grid corner: outside counts as free, isolated
    sem[2, 2, 0] = ROAD
    sem[3, 3, 1] = WALK  # diagonal neighbours of different classes: neither isolated, both lonely
    sem[7, 2, 0] = ROAD
    sem[7, 3, 0] = ROAD  # a same-class pair: neither
    assert S.isolated_pct(sem, _G) == pytest.approx(100 * 2 / 6)
    assert S.lonely_class_pct(sem, _G) == pytest.approx(100 * 4 / 6)


def test_top_height_differences():
    sem = _empty()
    sem[0, 0, 0:2] = MANMADE  # top 1
    sem[1, 0, 0:2] = MANMADE  # top 1: same as (0,0)
    sem[2, 0, 0:4] = MANMADE  # top 3: differs from (1,0)
    sem[2, 1, 0] = MANMADE  # top 0: differs from (2,0)
    sem[5, 5, 0] = VEG
    # pairs: (0,0)-(1,0) same, (1,0)-(2,0) diff, (2,0)-(2,1) diff -> 2 of 3
    assert S.top_diff_pct(sem, _G, "manmade") == pytest.approx(100 * 2 / 3)
    assert math.isnan(S.top_diff_pct(sem, _G, "vegetation"))  # no pair


def test_components_match_a_brute_force_flood_fill():
    rng = np.random.default_rng(0)
    mask = rng.random((9, 8, 5)) < 0.18
    coords, comp = S.components(mask)
    # independent flood fill over 26-neighbours
    lab = -np.ones(mask.shape, int)
    n = 0
    for start in map(tuple, np.argwhere(mask)):
        if lab[start] >= 0:
            continue
        stack = [start]
        lab[start] = n
        while stack:
            p = stack.pop()
            for off in np.ndindex(3, 3, 3):
                q = tuple(int(a) + o - 1 for a, o in zip(p, off))
                if all(0 <= q[d] < mask.shape[d] for d in range(3)) and mask[q] and lab[q] < 0:
                    lab[q] = n
                    stack.append(q)
        n += 1
    assert comp.max() + 1 == n
    ref = lab[tuple(coords.T)]
    # same partition: a bijection between the two labellings
    pairs = set(zip(comp.tolist(), ref.tolist()))
    assert len(pairs) == n


def test_vehicle_pieces_and_car_height():
    sem = _empty()
    sem[0:5, 0:2, 0:3] = CAR  # 30 voxels, 3 levels = 1.2 m
    sem[6:9, 6:9, 0:4] = CAR  # 36 voxels, 4 levels = 1.6 m
    sem[9, 0, 3] = CAR  # a fragment
    sem[5, 5, 0:2] = TRUCK  # a small truck piece
    # car components: 3 (one small); truck: 1 (small) -> 2 of 4 small
    assert S.vehicle_small_pct(sem, _G) == pytest.approx(50.0)
    assert S.car_height_m(sem, _G) == pytest.approx(1.4)  # median of 1.2 and 1.6, fragment ignored
    assert math.isnan(S.car_height_m(_empty(), _G))


def test_visibility_and_road_levels():
    sem = _empty()
    sem[:, :, 0] = ROAD  # 100 columns at level 0
    sem[0, 0, 0] = FREE
    sem[0, 0, 2] = ROAD  # one column at level 2: 1 % of the road columns, counted
    ml = np.zeros_like(sem)
    ml[:5] = 1
    mc = np.zeros_like(sem)
    mc[:2] = 1
    assert S.visible_pct(sem, ml, _G) == pytest.approx(50.0)
    assert S.visible_pct(sem, mc, _G) == pytest.approx(20.0)
    assert math.isnan(S.visible_pct(sem, None, _G))
    assert S.road_levels(sem, _G) == 2.0
    sem[sem == ROAD] = FREE
    assert math.isnan(S.road_levels(sem, _G))


def _scene(name: str, yaws_deg: list[float], xs: list[float], peds: list[list[tuple[float, float]]]) -> Scene:
    frames = []
    for i, (yaw, x) in enumerate(zip(yaws_deg, xs)):
        r = math.radians(yaw)
        T = pose_matrix([x, 0.0, 0.0], [math.cos(r / 2), 0.0, 0.0, math.sin(r / 2)])
        boxes = [AgentBox(7, (px, py, 0.9), (0.7, 0.7, 1.8), 0.0) for px, py in peds[i]]
        frames.append(Frame(f"{name}{i}", 1_000_000 + i * 500_000, f"{name}/{i}.npz", T, boxes))
    return Scene(name, frames)


def test_motion_rows_from_poses_and_boxes():
    # yaw steps of 0, 5, 10 deg per 0.5 s -> rates 0, 10, 20 deg/s; positions step 0, 1, 2 m -> 0, 2, 4 m/s
    peds = [[(0.0, 0.0), (10.0, 10.0)], [(0.0, 0.0), (10.5, 10.0)], [(0.0, 0.0), (11.0, 10.0)], [(50.0, 0.0)]]
    sc = _scene("a", [0.0, 0.0, 5.0, 15.0], [0.0, 0.0, 1.0, 3.0], peds)
    idx = SceneIndex(G, "occ3d", "/nowhere", [sc], {"val": ["a"]})
    m = S.motion_stats(idx)
    assert m["ego_yaw_rate_p90_dps"] == pytest.approx(np.percentile([0.0, 10.0, 20.0], 90))
    assert m["ego_speed_median_mps"] == pytest.approx(2.0)
    assert m["ego_stopped_pct"] == pytest.approx(100 / 3)
    # frame pairs 0-1, 1-2: one still and one walking at 1 m/s each; 2-3: no match within 3 m
    assert m["pedestrians_moving_pct"] == pytest.approx(50.0)
    rep = S.index_stats(idx, "poses")
    assert rep.frames == 0 and "motion rows only" in rep.note


def test_reference_band():
    lo, hi = S.reference_band([6.1, 4.9])  # the example: a quarter of the midpoint wins
    assert (lo, hi) == pytest.approx((4.9 - 5.5 / 4, 6.1 + 5.5 / 4))
    assert S.reference_band([1.0, 6.0]) == pytest.approx((-1.5, 8.5))  # half the width wins
    assert S.reference_band([20.0]) == pytest.approx((15.0, 25.0))  # one value: +-a quarter


def _require_fixtures() -> None:
    if not (FIX / "occ3d_frame_a_labels.npz").is_file():
        pytest.skip(f"real fixtures not found at {FIX}")


def test_real_frames_through_the_command(tmp_path, capsys):
    """The two real frames give the figures of docs/datasets.md's table (computed once, by hand-checked code)."""
    _require_fixtures()
    out = tmp_path / "s.json"
    files = [str(FIX / f"occ3d_frame_{k}_labels.npz") for k in "ab"]
    assert main(["data", "stats", "--labels", *files, "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "occupied voxels" in table and "occ3d_frame_a_labels.npz" in table
    reps = json.loads(out.read_text())["reports"]
    a, b = (r["stats"] for r in reps)
    assert a["occupied_pct"]["value"] == pytest.approx(6.11, abs=0.01)
    assert b["occupied_pct"]["value"] == pytest.approx(4.86, abs=0.01)
    assert a["empty_columns_pct"]["value"] == pytest.approx(61.0, abs=0.1)
    assert a["road_levels"]["value"] == 1 and b["road_levels"]["value"] == 6
    assert a["lidar_visible_pct"]["value"] > a["camera_visible_pct"]["value"]
    assert a["ego_yaw_rate_p90_dps"]["value"] is None  # a bare label file has no poses


def test_stats_command_refuses_nothing_to_measure(capsys):
    assert main(["data", "stats"]) != 0
    assert "nothing to measure" in capsys.readouterr().err
