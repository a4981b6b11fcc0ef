"""Readers -> SceneIndex: the real OccWorld/VAD fixture pickle, Occ3D and Waymo layouts written here."""

from __future__ import annotations

import json
import math
import os
import pickle

import numpy as np
import pytest

from occtens.data.index import SceneIndex
from occtens.data.poses import pose_matrix
from occtens.data.readers import read_occ3d, read_occworld_pkl, read_waymo
from occtens.data.readers.occ3d import Occ3DError
from occtens.data.readers.occworld import split_from_filename
from occtens.data.readers.waymo import WaymoError
from occtens.data.safe_pickle import UnsafePickleError, load_pickle, loads_pickle
from occtens.data.windows import OccWindows
from occtens.grid import GridSpec, OCC3D_WAYMO
from occtens.io import atomic_save_npz

from .conftest import TINY, write_occ3d_layout

PKL = "nuscenes_mini_infos_val.pkl"


# ---------------------------------------------------------------- restricted unpickler
def test_fixture_pickle_loads_restricted(nuscenes_fixtures):
    d = load_pickle(nuscenes_fixtures / PKL)
    assert d["metadata"] == {"version": "v1.0-mini"}
    assert len(d["infos"]) == 81
    f = d["infos"][0]
    assert isinstance(f["gt_boxes"], np.ndarray) and f["gt_boxes"].shape[1] == 7
    assert f["gt_ego_fut_trajs"].shape == (6, 2) and f["gt_ego_fut_trajs"].dtype == np.float32


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_pickle_with_other_global_is_refused(tmp_path):
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"infos": [_Evil()]}))
    with pytest.raises(UnsafePickleError) as ei:
        load_pickle(p)
    msg = str(ei.value)
    assert str(p) in msg and ("posix.system" in msg or "os.system" in msg or "nt.system" in msg)
    # a builtin that is not a container is refused too
    evil2 = b"cbuiltins\neval\n(S'1+1'\ntR."
    with pytest.raises(UnsafePickleError, match=r"where\.pkl: refusing to unpickle global builtins\.eval"):
        loads_pickle(evil2, where="where.pkl")
    # the reader surfaces it as a one-line error naming the file
    with pytest.raises(UnsafePickleError, match="evil.pkl"):
        read_occworld_pkl(p, tmp_path, split="val")


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_numpy_and_containers_round_trip(protocol):
    # protocol 2 writes a set as a call of builtins.set, which the unpickler refuses (see test_bad_inputs)
    obj = {
        "a": np.arange(6, dtype=np.float32).reshape(2, 3),
        "s": {1, 2} if protocol >= 4 else [1, 2],
        "t": (np.float64(1.5), np.int32(3), np.array(["car", "bus"])),
        "b": b"\x00\x01",
    }
    back = loads_pickle(pickle.dumps(obj, protocol=protocol))
    np.testing.assert_array_equal(back["a"], obj["a"])
    assert back["s"] == obj["s"] and back["t"][0] == 1.5 and back["t"][2].tolist() == ["car", "bus"]
    assert back["b"] == b"\x00\x01"


def test_corrupt_pickle_names_file(tmp_path):
    p = tmp_path / "broken.pkl"
    p.write_bytes(pickle.dumps({"infos": list(range(100))})[:-20])
    with pytest.raises(UnsafePickleError, match="broken.pkl: not a readable pickle"):
        load_pickle(p)
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        load_pickle(tmp_path / "nope.pkl")


# ---------------------------------------------------------------- OccWorld / VAD pickles
def test_index_fixture_pickle(nuscenes_fixtures, tmp_path):
    infos = load_pickle(nuscenes_fixtures / PKL)["infos"]
    idx = read_occworld_pkl(nuscenes_fixtures / PKL, data_root=tmp_path)
    assert [s.name for s in idx.scenes] == ["scene-0103", "scene-0916"]
    assert [len(s) for s in idx.scenes] == [40, 41]
    assert idx.splits == {"val": ["scene-0103", "scene-0916"]}
    assert idx.label_format == "occ3d" and idx.grid.name == "occ3d-nuscenes"
    flat = [f for s in idx.scenes for f in s.frames]
    assert [f.token for f in flat] == [i["token"] for i in infos]
    for s in idx.scenes:
        ts = [f.timestamp for f in s.frames]
        assert all(b > a for a, b in zip(ts, ts[1:]))
        steps = np.diff(ts)
        assert 0.4e6 < np.median(steps) < 0.6e6  # 2 Hz keyframes
    for f, info in zip(flat, infos):
        assert f.timestamp == info["timestamp"]
        # the pickle's own ego->global matrix agrees with ours from translation + quaternion
        np.testing.assert_allclose(f.ego2global, info["global_from_ego"], atol=1e-9)
        np.testing.assert_allclose(f.ego2global[:3, 3], info["ego2global_translation"], atol=1e-12)
        assert f.label_path == info["occ_path"][2:] + "/labels.npz"
    # round trip through the JSON index
    idx.save(tmp_path / "index.json")
    back = SceneIndex.load(tmp_path / "index.json")
    assert [len(s) for s in back.scenes] == [40, 41]
    np.testing.assert_allclose(back.scenes[1].frames[7].ego2global, flat[47].ego2global)
    assert back.scenes[0].frames[0].agents == flat[0].agents


def test_fixture_agent_boxes_convention(nuscenes_fixtures, tmp_path):
    infos = load_pickle(nuscenes_fixtures / PKL)["infos"]
    idx = read_occworld_pkl(nuscenes_fixtures / PKL, data_root=tmp_path)
    flat = [f for s in idx.scenes for f in s.frames]
    n_total, n_round, yaw_err = 0, 0, []
    for f, info in zip(flat, infos):
        names = list(info["gt_names"])
        mapped = [n for n in names if n not in ("static_object.bicycle_rack", "movable_object.pushable_pullable")]
        assert len(f.agents) == len(mapped)
        for a in f.agents:
            # nuScenes annotations are stored in the global frame to the millimetre: a correct
            # lidar -> global transform of the box centre lands on round millimetres again
            c = np.asarray(a.center) * 1000
            n_total += 1
            n_round += int(np.all(np.abs(c - np.round(c)) < 0.02))
        # heading vs velocity direction for fast vehicles, in the global frame
        E = f.ego2global
        L = pose_matrix(info["lidar2ego_translation"], info["lidar2ego_rotation"])
        R = (E @ L)[:3, :3]
        keep = [k for k, n in enumerate(names) if n in mapped]
        for j, k in enumerate(keep):
            v = np.asarray(info["gt_velocity"][k], dtype=np.float64)
            if np.linalg.norm(v) > 3 and names[k] in ("car", "truck", "bus"):
                vg = R @ np.array([v[0], v[1], 0.0])
                d = math.atan2(vg[1], vg[0]) - f.agents[j].yaw
                yaw_err.append(abs((d + math.pi) % (2 * math.pi) - math.pi))
    assert n_round / n_total > 0.99, f"{n_round}/{n_total} centres on round millimetres"
    assert len(yaw_err) > 50 and np.median(yaw_err) < 0.05
    # a car is longer than wide
    car = next(a for f in flat for a in f.agents if a.label == 4)
    assert car.size[0] > car.size[1]


def test_dict_variant_and_windows(nuscenes_fixtures, tmp_path):
    infos = load_pickle(nuscenes_fixtures / PKL)["infos"]
    groups: dict = {}
    for f in infos:
        g = {k: f[k] for k in ("token", "timestamp", "ego2global_translation", "ego2global_rotation")}
        groups.setdefault(f["occ_path"].split("/")[-2], []).append(g)  # no occ_path in this variant
    p = tmp_path / "nuscenes_infos_train_temporal_v3_scene.pkl"
    p.write_bytes(pickle.dumps({"infos": groups, "metadata": {}}))
    idx = read_occworld_pkl(p, data_root=tmp_path)
    assert idx.splits == {"train": ["scene-0103", "scene-0916"]}
    assert [len(s) for s in idx.scenes] == [40, 41]
    f0 = idx.scenes[0].frames[0]
    assert f0.label_path == f"gts/scene-0103/{infos[0]['token']}/labels.npz" and f0.agents is None
    # labels under data_root/gts/... are found by the windows (labels written here)
    for s in idx.scenes[:1]:
        for f in s.frames[:10]:
            atomic_save_npz(
                tmp_path / f.label_path,
                semantics=np.full((200, 200, 16), 17, np.uint8),
                mask_lidar=np.ones((200, 200, 16), np.uint8),
                mask_camera=np.ones((200, 200, 16), np.uint8),
            )
    w = OccWindows(idx, "train", history=4, future=6)
    item = w[0]
    assert item["labels"].shape == (10, 200, 200, 16)
    # traj vs the VAD field through the ego frame: the car drives forward
    assert np.all(np.diff(item["traj"][:, 0]) > 3)


def test_occ_path_under_gts_data_root(nuscenes_fixtures, tmp_path):
    (tmp_path / "gts").mkdir()
    idx = read_occworld_pkl(nuscenes_fixtures / PKL, data_root=tmp_path)
    assert idx.scenes[0].frames[0].label_path.startswith("gts/scene-0103/")
    assert idx.source["label_paths"] == "from gts/"


def test_split_from_filename():
    assert split_from_filename("nuscenes_mini_infos_val.pkl") == "val"
    assert split_from_filename("nuscenes_infos_train_temporal_v3_scene.pkl") == "train"
    with pytest.raises(ValueError, match="--split"):
        split_from_filename("infos.pkl")


# ---------------------------------------------------------------- Occ3D layout
def test_read_occ3d_layout(tiny_layout):
    root, truth = tiny_layout
    idx = read_occ3d(root, grid=TINY)
    assert idx.splits == {"train": ["scene-a", "scene-c"], "val": ["scene-b"]}
    s = idx.scene("scene-a")
    assert [f.token for f in s.frames] == truth["tokens"]["scene-a"]
    np.testing.assert_allclose(s.ego2global_array(), truth["poses"]["scene-a"], atol=1e-12)
    assert len(s.frames[2].agents) == 2 and s.frames[2].agents[1].label == 5
    assert idx.source["agents"].endswith("agents.json")


def _rewrite_ann(root, fn):
    p = root / "annotations.json"
    ann = json.loads(p.read_text())
    fn(ann)
    p.write_text(json.dumps(ann))
    return p


def test_occ3d_bad_time_order_and_duplicates(tmp_path):
    write_occ3d_layout(tmp_path, {"s1": 4, "s2": 4}, grid=TINY)

    def dup(ann):
        toks = list(ann["scene_infos"]["s1"])
        ann["scene_infos"]["s1"][toks[2]]["timestamp"] = ann["scene_infos"]["s1"][toks[1]]["timestamp"]

    p = _rewrite_ann(tmp_path, dup)
    with pytest.raises(Occ3DError, match=r"annotations\.json: scene s1: duplicated timestamp"):
        read_occ3d(tmp_path, grid=TINY)

    def swap(ann):
        infos = ann["scene_infos"]["s2"]
        items = list(infos.items())
        items[1], items[2] = items[2], items[1]
        ann["scene_infos"]["s2"] = dict(items)

    _rewrite_ann(tmp_path, swap)
    probs: list[str] = []
    read_occ3d(tmp_path, grid=TINY, problems=probs)
    assert len(probs) == 2 and all(str(p) in m for m in probs)
    assert any("out of time order" in m and "s2" in m for m in probs)
    with pytest.raises(FileNotFoundError, match="annotations"):
        read_occ3d(tmp_path / "nope", grid=TINY)


# ---------------------------------------------------------------- Waymo
TINY_WAYMO = GridSpec(
    name="tiny-waymo",
    shape=(6, 4, 2),
    voxel_size=(0.4, 0.4, 0.4),
    range_min=(-1.2, -0.8, -1.0),
    class_names=OCC3D_WAYMO.class_names,
    free_index=15,
    palette=OCC3D_WAYMO.palette,
    raw_free_index=23,
)


def _waymo_layout(root, n_scenes=2, n_frames=5, poses_json=True, masks=None):
    """Occ3D-Waymo-layout scenes at 10 Hz (frames 0.1 s apart). With a ``masks`` dict, ``infov`` is
    random too and masks[(scene, k)] = (final_voxel_state, infov) of each frame."""
    rng = np.random.default_rng(1)
    truth = {}
    infos = []
    for s in range(n_scenes):
        scene = f"{s:03d}"
        frames = {}
        for k in range(n_frames):
            raw = rng.choice(np.array([*range(15), 23], dtype=np.uint8), size=TINY_WAYMO.shape)
            final = rng.integers(0, 2, TINY_WAYMO.shape, dtype=np.uint8)
            infov = rng.random(TINY_WAYMO.shape) < 0.5 if masks is not None else np.ones(TINY_WAYMO.shape, dtype=bool)
            if masks is not None:
                masks[(scene, k)] = (final, infov)
            atomic_save_npz(
                root / scene / f"{k:03d}_04.npz",
                voxel_label=raw,
                origin_voxel_state=rng.integers(0, 2, TINY_WAYMO.shape, dtype=np.uint8),
                final_voxel_state=final,
                infov=infov,
            )
            P = pose_matrix([10.0 * s + k, 2.0 * k, 0.0], [math.cos(0.05 * k), 0, 0, math.sin(0.05 * k)])
            ts = 1_600_000_000_000_000 + 100_000 * k
            frames[f"{k:03d}"] = {"timestamp": ts, "ego2global": P.tolist()}
            infos.append({"sample_idx": 1_000_000 + s * 1000 + k, "pose": P, "timestamp": ts, "image": {}})
            truth[(scene, k)] = (raw, P)
        if poses_json:
            (root / scene / "poses.json").write_text(
                json.dumps({"format": "occtens-waymo-poses", "version": 1, "frames": frames})
            )
    return truth, infos


def test_waymo_with_poses_json(tmp_path):
    root = tmp_path / "validation"
    truth, _ = _waymo_layout(root)
    idx = read_waymo(root, grid=TINY_WAYMO)
    assert idx.splits == {"val": ["000", "001"]} and idx.label_format == "waymo"
    assert [len(s) for s in idx.scenes] == [5, 5]
    w = OccWindows(idx, "val", history=2, future=2)
    item = w[1]  # scene 000 frames 1..4
    raw, P = truth[("000", 1)]
    expect = np.where(raw == 23, 15, raw)
    np.testing.assert_array_equal(item["labels"][0], expect)
    np.testing.assert_allclose(item["ego2global"][0], P)


def test_waymo_with_infos_pickle(tmp_path):
    root = tmp_path / "labels"
    truth, infos = _waymo_layout(root, poses_json=False)
    # no pose source at all: a clear error naming the missing poses file
    with pytest.raises(WaymoError, match=r"poses\.json: no pose source"):
        read_waymo(root, grid=TINY_WAYMO)
    pk = tmp_path / "waymo_infos_val.pkl"
    pk.write_bytes(pickle.dumps({"infos": infos[:-1]}))  # last frame has no pose
    probs: list[str] = []
    idx = read_waymo(root, infos=pk, split="val", grid=TINY_WAYMO, problems=probs)
    assert len(probs) == 1 and "004_04.npz: no pose" in probs[0]
    assert [len(s) for s in idx.scenes] == [5, 4]
    np.testing.assert_allclose(idx.scenes[1].frames[3].ego2global, truth[("001", 3)][1])
    assert idx.scenes[0].frames[2].timestamp == infos[2]["timestamp"]


def test_occ3d_prefixed_gt_path(tmp_path):
    truth = write_occ3d_layout(tmp_path, {"s": 3}, grid=TINY)

    def prefix(ann):
        for info in ann["scene_infos"]["s"].values():
            info["gt_path"] = "./data/occ3d-nus/" + info["gt_path"]

    _rewrite_ann(tmp_path, prefix)
    idx = read_occ3d(tmp_path, grid=TINY)
    assert idx.scenes[0].frames[0].label_path == f"gts/s/{truth['tokens']['s'][0]}/labels.npz"
    assert idx.label_file(idx.scenes[0].frames[2]).is_file()


def test_waymo_index_cli(tmp_path, capsys):
    from occtens.cli import main

    root = tmp_path / "validation"
    _, infos = _waymo_layout(root, n_scenes=1, n_frames=3, poses_json=False)
    pk = tmp_path / "infos.pkl"
    pk.write_bytes(pickle.dumps(infos))
    out = tmp_path / "w.json"
    assert main(["index", "--source", "waymo", "--root", str(root), "--infos", str(pk), "--out", str(out)]) == 0
    idx = SceneIndex.load(out)
    assert idx.label_format == "waymo" and idx.splits == {"val": ["000"]} and idx.num_frames == 3
    assert "1 scenes, 3 frames" in capsys.readouterr().out


# ---------------------------------------------------------------- Waymo keyframe stride and mask
def test_keyframes_keeps_every_nth_frame_and_records_the_stride(tmp_path):
    root = tmp_path / "validation"
    _waymo_layout(root, n_scenes=1, n_frames=12)
    idx = read_waymo(root, grid=TINY_WAYMO)
    assert idx.keyframe_stride == 1
    kf = idx.keyframes(5)
    assert [f.token for f in kf.scenes[0].frames] == ["000/000", "000/005", "000/010"]
    assert np.all(np.diff([f.timestamp for f in kf.scenes[0].frames]) == 500_000)  # 10 Hz -> 2 Hz
    assert kf.keyframe_stride == 5 and idx.num_frames == 12  # the source index is left alone
    assert kf.keyframes(2).keyframe_stride == 10  # strides compose
    assert [f.token for f in kf.keyframes(2).scenes[0].frames] == ["000/000", "000/010"]
    out = kf.save(tmp_path / "kf.json")
    assert SceneIndex.load(out).keyframe_stride == 5
    for bad in (0, -5, 2.5, True):
        with pytest.raises(ValueError, match="keyframe stride must be an integer >= 1"):
            idx.keyframes(bad)


def test_index_without_stride_reads_as_stride_1_and_a_bad_stride_is_refused(tmp_path):
    root = tmp_path / "validation"
    _waymo_layout(root, n_scenes=1, n_frames=3)
    d = read_waymo(root, grid=TINY_WAYMO).to_dict()
    del d["keyframe_stride"]  # an index written before the field existed
    assert SceneIndex.from_dict(d).keyframe_stride == 1
    d["keyframe_stride"] = 0
    with pytest.raises(ValueError, match="keyframe_stride 0 is not an integer >= 1"):
        SceneIndex.from_dict(d, "w.json")


def test_waymo_stride_windows_step_half_a_second(tmp_path):
    """With stride 5 a window's frames, relative motion and trajectory are the 2 Hz keyframes'."""
    root = tmp_path / "validation"
    truth, _ = _waymo_layout(root, n_scenes=1, n_frames=11)
    w = OccWindows(read_waymo(root, grid=TINY_WAYMO).keyframes(5), "val", history=2, future=1)
    item = w[0]
    assert len(w) == 1 and item["tokens"] == ["000/000", "000/005", "000/010"]
    P0, P5, P10 = (truth[("000", k)][1] for k in (0, 5, 10))
    # the motion from keyframe 0 to keyframe 1 is frame 5 in frame 0's ego frame (not frame 1 in frame 0's)
    d = np.linalg.inv(P0) @ P5
    np.testing.assert_allclose(item["rel_motion"][1], [d[0, 3], d[1, 3], math.atan2(d[1, 0], d[0, 0])], atol=1e-5)
    np.testing.assert_allclose(item["traj"][0], (np.linalg.inv(P5) @ P10)[:2, 3], atol=1e-5)
    raw = truth[("000", 10)][0]
    np.testing.assert_array_equal(item["labels"][2], np.where(raw == 23, 15, raw))


def test_waymo_eval_names_the_stride_and_uses_infov_and_final_voxel_state(tmp_path, capsys):
    """`occtens index --keyframe-stride 5` -> `occtens eval forecast --camera-mask`: the report names
    the stride and the 0.5 s step, scores 1 s on future step 2, and counts exactly the voxels of
    infov & final_voxel_state (final_voxel_state alone would count about twice as many)."""
    from occtens.cli import main
    from occtens.io import read_json

    root = tmp_path / "validation"
    masks: dict = {}
    _, infos = _waymo_layout(root, n_scenes=2, n_frames=16, poses_json=False, masks=masks)
    pk = tmp_path / "infos.pkl"
    pk.write_bytes(pickle.dumps(infos))
    index = tmp_path / "w.json"
    assert main(["index", "--source", "waymo", "--root", str(root), "--infos", str(pk), "--keyframe-stride", "5",
                 "--out", str(index)]) == 0
    assert "keyframe stride 5" in capsys.readouterr().out
    idx = SceneIndex.load(index)
    assert idx.num_frames == 8 and idx.keyframe_stride == 5  # frames 0, 5, 10, 15 of each scene
    idx.grid = TINY_WAYMO  # the CLI indexes for the real grid; these files are tiny
    idx.save(index)
    out = tmp_path / "f.json"
    assert main(["eval", "forecast", "--data", str(index), "--predictor", "copy-last", "--history", "1",
                 "--future", "2", "--camera-mask", "--no-progress", "--out", str(out)]) == 0
    rep = read_json(out, "report", ValueError)
    assert rep["keyframe_stride"] == 5 and rep["frame_seconds"] == 0.5 and rep["step_seconds"] == [0.5, 1.0]
    assert rep["headline_steps"] == {"1s": 1}
    assert rep["camera_mask_rule"] == "infov & final_voxel_state"
    # windows start at keyframes 0, 1 (history 1 + future 2 of 4); future steps are keyframes start + 1, + 2
    for step in (0, 1):
        want = sum(int((masks[(sc, 5 * (start + 1 + step))][0] & masks[(sc, 5 * (start + 1 + step))][1]).sum())
                   for sc in ("000", "001") for start in (0, 1))
        final_only = sum(int(masks[(sc, 5 * (start + 1 + step))][0].sum()) for sc in ("000", "001") for start in (0, 1))
        assert rep["voxels_counted"][step] == want < final_only
    md = out.with_suffix(".md").read_text()
    assert "0.5 s per frame, keyframe stride 5, camera mask infov & final_voxel_state" in md


def test_waymo_eval_at_10hz_says_the_stride_is_missing(tmp_path, capsys):
    from occtens.cli import main

    root = tmp_path / "validation"
    _waymo_layout(root, n_scenes=1, n_frames=8)
    index = tmp_path / "w.json"
    read_waymo(root, grid=TINY_WAYMO).save(index)
    out = tmp_path / "f.json"
    assert main(["eval", "forecast", "--data", str(index), "--predictor", "copy-last", "--history", "1",
                 "--future", "6", "--no-progress", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "0.1 s per frame (keyframe stride 1)" in err and "--keyframe-stride 5" in err
