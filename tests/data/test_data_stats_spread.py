"""``occtens data stats``'s spread and ``--check``: the per-scene min / median / max on
a hand-built index with known occupancy, the real range against the fixtures it was taken from,
``--check``'s exit code on a dataset inside the range and one forced out of it, and ``--seeds``."""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from occtens.cli import main
from occtens.data import stats as S
from occtens.data.index import Frame, Scene, SceneIndex
from occtens.data.poses import pose_matrix
from occtens.grid import OCC3D_NUSCENES

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "nuscenes"
TINY = replace(OCC3D_NUSCENES, name="tiny", shape=(10, 10, 4))  # 400 voxels: k voxels = k / 4 %
FREE, ROAD, MANMADE = 17, 11, 15


def _write(root: Path, rel: str, sem: np.ndarray) -> None:
    (root / rel).parent.mkdir(parents=True, exist_ok=True)
    ones = np.ones(sem.shape, np.uint8)
    np.savez(root / rel, semantics=sem, mask_lidar=ones, mask_camera=ones)


def _frame(root: Path, scene: str, i: int, occupied: int, x: float) -> Frame:
    sem = np.full(TINY.shape, FREE, np.uint8)
    sem.reshape(-1)[:occupied] = ROAD  # the first ``occupied`` voxels in C order
    rel = f"{scene}/{i}.npz"
    _write(root, rel, sem)
    return Frame(f"{scene}{i}", 1_000_000 + i * 500_000, rel, pose_matrix([x, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]), None)


def _three_scenes(root: Path) -> SceneIndex:
    # scene a: 10 and 20 of 400 voxels (2.5, 5 %; mean 3.75), ego 1 m in 0.5 s = 2 m/s
    # scene b: one frame of 40 voxels (10 %), no frame pair: no speed
    # scene c: 4 and 8 voxels (1, 2 %; mean 1.5), ego 3 m in 0.5 s = 6 m/s
    scenes = [
        Scene("a", [_frame(root, "a", 0, 10, 0.0), _frame(root, "a", 1, 20, 1.0)]),
        Scene("b", [_frame(root, "b", 0, 40, 0.0)]),
        Scene("c", [_frame(root, "c", 0, 4, 0.0), _frame(root, "c", 1, 8, 3.0)]),
    ]
    return SceneIndex(TINY, "occ3d", str(root), scenes, {"val": ["a", "b", "c"]})


def test_spread_over_scenes_on_a_hand_built_index(tmp_path):
    rep = S.index_stats(_three_scenes(tmp_path), "three")
    assert rep.frames == 5 and rep.scenes == 3
    # pooled over the 5 frames, not the mean of the scene means (which would be 5.083)
    assert rep.value["occupied_pct"] == pytest.approx((2.5 + 5 + 10 + 1 + 2) / 5)
    assert rep.scene_lo["occupied_pct"] == pytest.approx(1.5)
    assert rep.scene_median["occupied_pct"] == pytest.approx(3.75)
    assert rep.scene_hi["occupied_pct"] == pytest.approx(10.0)
    # motion rows per scene: b has no frame pair, so the spread is over a and c only
    assert (rep.scene_lo["ego_speed_median_mps"], rep.scene_median["ego_speed_median_mps"],
            rep.scene_hi["ego_speed_median_mps"]) == pytest.approx((2.0, 4.0, 6.0))
    assert rep.value["ego_speed_median_mps"] == pytest.approx(4.0)  # median of the two steps
    # no car anywhere: undefined in every scene
    assert all(math.isnan(d["car_height_m"]) for d in (rep.scene_lo, rep.scene_median, rep.scene_hi))
    d = rep.to_dict()["stats"]["occupied_pct"]
    assert (d["scene_min"], d["scene_median"], d["scene_max"]) == pytest.approx((1.5, 3.75, 10.0))


def test_spread_and_band_misses():
    assert S.spread([3.0, math.nan, 1.0, 2.0]) == (1.0, 2.0, 3.0)
    assert all(math.isnan(x) for x in S.spread([math.nan]))
    lo, hi = S.REAL_BAND["occupied_pct"]
    misses = S.band_misses({"occupied_pct": lo - 0.01, "isolated_pct": math.nan, "car_height_m": 1.6})
    assert misses == [("occupied_pct", pytest.approx(lo - 0.01), lo, hi)]  # NaN is not a miss
    assert S.band_misses({"ego_stopped_pct": 50.0}) == []  # no band for it


def test_real_band_is_the_fixtures_band(tmp_path):
    """The constant table is what the fixtures measure today (a change of a statistic's code
    that moves the real values must move the band with it)."""
    if not (FIX / "nuscenes_mini_infos_val.pkl").is_file():
        pytest.skip(f"real fixtures not found at {FIX}")
    from occtens.data.readers.occworld import read_occworld_pkl

    real = S.label_files_stats([FIX / f"occ3d_frame_{k}_labels.npz" for k in "ab"], OCC3D_NUSCENES)
    poses = S.index_stats(read_occworld_pkl(FIX / "nuscenes_mini_infos_val.pkl", tmp_path / "none"), "fixture")
    for row, _ in S.FRAME_STATS:
        assert S.REAL_REFERENCE[row.key] == pytest.approx([r.value[row.key] for r in real], abs=1e-3), row.key
    for key in ("ego_yaw_rate_p90_dps", "ego_speed_median_mps", "pedestrians_moving_pct"):
        assert S.REAL_REFERENCE[key] == pytest.approx([poses.value[key]], abs=1e-3), key
    assert S.REAL_BAND["occupied_pct"] == pytest.approx((3.489, 7.479), abs=1e-3)  # 3.5-7.5 %


def _real_frame_index(tmp_path: Path, name: str, extra_manmade: int = 0) -> Path:
    """An index of the two real frames (one scene each, so no motion rows), optionally with a
    solid block of ``extra_manmade`` x 40 x 16 manmade voxels pasted into frame a."""
    root = tmp_path / name
    scenes = []
    for k in "ab":
        with np.load(FIX / f"occ3d_frame_{k}_labels.npz") as z:
            sem, ml, mc = z["semantics"].copy(), z["mask_lidar"], z["mask_camera"]
        if k == "a" and extra_manmade:
            sem[:extra_manmade, :40, :] = MANMADE
        rel = f"{k}/labels.npz"
        (root / k).mkdir(parents=True)
        np.savez(root / rel, semantics=sem, mask_lidar=ml, mask_camera=mc)
        scenes.append(Scene(k, [Frame(k, 1_000_000, rel, np.eye(4), None)]))
    out = tmp_path / f"{name}.json"
    SceneIndex(OCC3D_NUSCENES, "occ3d", str(root), scenes, {"val": ["a", "b"]}).save(out)
    return out


def test_check_exit_codes(tmp_path, capsys):
    if not (FIX / "occ3d_frame_a_labels.npz").is_file():
        pytest.skip(f"real fixtures not found at {FIX}")
    inside = _real_frame_index(tmp_path, "inside")
    assert main(["data", "stats", str(inside), "--check"]) == 0
    out = capsys.readouterr().out
    assert "check: OK" in out and "spread over 2 scenes" in out
    # a block of 80 x 40 x 16 manmade voxels in frame a (8 % of the grid): the pooled mean leaves 7.48 %
    outside = _real_frame_index(tmp_path, "outside", extra_manmade=80)
    js = tmp_path / "out.json"
    assert main(["data", "stats", str(outside), "--check", "--json", str(js)]) == 1
    cap = capsys.readouterr()
    mean = json.loads(js.read_text())["reports"][0]["stats"]["occupied_pct"]["value"]
    assert mean > S.REAL_BAND["occupied_pct"][1]
    assert "check: outside.json: occupied_pct" in cap.out and "outside the real range" in cap.err
    assert any(m["stat"] == "occupied_pct" for m in json.loads(js.read_text())["out_of_range"])
    # without --check the same dataset is only reported
    assert main(["data", "stats", str(outside)]) == 0


def test_seeds_reports_each_world(tmp_path, capsys, monkeypatch):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))  # where the worlds are generated
    monkeypatch.setattr(S, "WORLD_SIZE", {**S.WORLD_SIZE, "frames": 4})  # fast: 2 x 4 frames a world
    js = tmp_path / "w.json"
    rc = main(["data", "stats", "--seeds", "2", "--seed-start", "5", "--check", "--max-frames", "4", "--json", str(js)])
    out = capsys.readouterr().out
    d = json.loads(js.read_text())
    assert [w["name"] for w in d["worlds"]] == ["seed 5", "seed 6"]
    assert all(w["scenes"] == 2 and w["frames"] == 4 for w in d["worlds"])
    assert "2 worlds: spread of the world means" in out
    assert rc == (1 if d["out_of_range"] else 0)  # the exit code follows the listed misses
    assert not list(tmp.iterdir())  # no world left behind
