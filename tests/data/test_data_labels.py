"""Label decoding on the real Occ3D fixtures, the Waymo mapping, and every kind of bad file."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from occtens.data.labels import LabelError, load_labels
from occtens.grid import OCC3D_NUSCENES, OCC3D_WAYMO
from occtens.io import atomic_save_npz


@pytest.mark.parametrize("name", ["a", "b"])
def test_real_occ3d_frames(nuscenes_fixtures, name):
    path = nuscenes_fixtures / f"occ3d_frame_{name}_labels.npz"
    lf = load_labels(path, "occ3d", OCC3D_NUSCENES)
    ref = np.load(path)
    for key in ("semantics", "mask_lidar", "mask_camera"):
        arr = getattr(lf, key)
        assert arr.shape == (200, 200, 16) and arr.dtype == np.uint8
        np.testing.assert_array_equal(arr, ref[key])  # independent decode by numpy
    classes = set(np.unique(lf.semantics).tolist())
    assert classes <= set(range(18)) and 17 in classes and 11 in classes  # free + driveable surface
    assert set(np.unique(lf.mask_camera).tolist()) == {0, 1}
    # free is the majority class of a real frame
    assert (lf.semantics == 17).mean() > 0.5
    # skipping masks reads only semantics
    lf2 = load_labels(path, "occ3d", OCC3D_NUSCENES, masks=False)
    assert lf2.mask_camera is None and lf2.mask_lidar is None
    np.testing.assert_array_equal(lf2.semantics, lf.semantics)


def test_fixture_class_sets_differ(nuscenes_fixtures):
    a = load_labels(nuscenes_fixtures / "occ3d_frame_a_labels.npz", "occ3d", OCC3D_NUSCENES, masks=False)
    b = load_labels(nuscenes_fixtures / "occ3d_frame_b_labels.npz", "occ3d", OCC3D_NUSCENES, masks=False)
    # road height differs between the frames (fixture README): frame a has all road at z = 0
    za = np.nonzero(a.semantics == 11)[2]
    zb = np.nonzero(b.semantics == 11)[2]
    assert za.max() == 0 and zb.max() > 0


def _waymo_file(path, label):
    g = OCC3D_WAYMO
    atomic_save_npz(
        path,
        voxel_label=label,
        origin_voxel_state=(np.arange(np.prod(g.shape)).reshape(g.shape) % 2).astype(np.uint8),
        final_voxel_state=np.ones(g.shape, dtype=bool),
        infov=np.ones(g.shape, dtype=bool),
    )


def test_waymo_free_mapping(tmp_path):
    g = OCC3D_WAYMO
    lab = np.full(g.shape, 23, dtype=np.uint8)
    lab[0, 0, :15] = np.arange(15)
    _waymo_file(tmp_path / "000_04.npz", lab)
    lf = load_labels(tmp_path / "000_04.npz", "waymo", g)
    assert lf.semantics[1, 1, 1] == g.free_index == 15
    np.testing.assert_array_equal(lf.semantics[0, 0, :15], np.arange(15))
    assert lf.mask_camera.dtype == np.uint8 and lf.mask_camera.min() == 1
    assert lf.mask_lidar[0, 0, 1] == 1 and lf.mask_lidar[0, 0, 0] == 0
    # raw 15 would collide with the mapped free index: refused
    lab[3, 3, 3] = 15
    _waymo_file(tmp_path / "bad_04.npz", lab)
    with pytest.raises(LabelError, match=r"bad_04\.npz.*class id\(s\) 15"):
        load_labels(tmp_path / "bad_04.npz", "waymo", g)


def _good_arrays():
    g = OCC3D_NUSCENES
    return {
        "semantics": np.full(g.shape, 17, dtype=np.uint8),
        "mask_lidar": np.ones(g.shape, dtype=np.uint8),
        "mask_camera": np.ones(g.shape, dtype=np.uint8),
    }


def write_bad_files(folder):
    """Every kind of bad label file, as {name: (path, expected message regex)}."""
    out = {}
    good = folder / "good.npz"
    atomic_save_npz(good, **_good_arrays())
    raw = good.read_bytes()

    p = folder / "truncated.npz"
    p.write_bytes(raw[: len(raw) // 2])
    out["truncated"] = (p, "not a valid npz")

    p = folder / "garbage.npz"
    p.write_bytes(b"this is not a zip archive at all" * 10)
    out["garbage"] = (p, "not a valid npz")

    # corrupt deflate stream inside a structurally valid zip
    p = folder / "corrupt_member.npz"
    buf = bytearray(raw)
    with zipfile.ZipFile(good) as zf:
        info = zf.infolist()[0]
        start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    for k in range(start + 20, start + 60):
        buf[k] ^= 0x5A
    p.write_bytes(bytes(buf))
    out["corrupt_member"] = (p, "corrupt npz|not a valid npz")

    a = _good_arrays()
    a["semantics"] = np.full((200, 200, 8), 17, dtype=np.uint8)
    p = folder / "wrong_shape.npz"
    atomic_save_npz(p, **a)
    out["wrong_shape"] = (p, r"shape \(200, 200, 8\), expected \(200, 200, 16\)")

    a = _good_arrays()
    a["semantics"] = a["semantics"].astype(np.int64)
    p = folder / "wrong_dtype.npz"
    atomic_save_npz(p, **a)
    out["wrong_dtype"] = (p, "dtype int64, expected uint8")

    a = _good_arrays()
    a["semantics"][5, 5, 5] = 200
    p = folder / "class200.npz"
    atomic_save_npz(p, **a)
    out["class200"] = (p, r"class id\(s\) 200 out of range 0\.\.17")

    a = _good_arrays()
    del a["mask_camera"]
    p = folder / "missing_key.npz"
    atomic_save_npz(p, **a)
    out["missing_key"] = (p, "missing key 'mask_camera'")

    a = _good_arrays()
    a["mask_lidar"] = a["mask_lidar"].astype(np.float32)
    p = folder / "mask_dtype.npz"
    atomic_save_npz(p, **a)
    out["mask_dtype"] = (p, "'mask_lidar' has dtype float32")

    out["missing_file"] = (folder / "does_not_exist.npz", "label file not found")
    return out


def test_bad_label_files_each_named(tmp_path):
    cases = write_bad_files(tmp_path)
    assert (load_labels(tmp_path / "good.npz", "occ3d", OCC3D_NUSCENES).semantics == 17).all()
    for name, (path, pattern) in cases.items():
        with pytest.raises(LabelError) as ei:
            load_labels(path, "occ3d", OCC3D_NUSCENES)
        msg = str(ei.value)
        assert str(path) in msg, f"{name}: message does not name the file: {msg}"
        assert __import__("re").search(pattern, msg), f"{name}: unexpected message {msg}"
        assert isinstance(ei.value, ValueError)


def test_unknown_format(tmp_path):
    with pytest.raises(LabelError, match="unknown label format"):
        load_labels(tmp_path / "x.npz", "kitti", OCC3D_NUSCENES)


def test_uncompressed_and_fortran_order_npz(tmp_path):
    g = OCC3D_NUSCENES
    rng = np.random.default_rng(0)
    sem = rng.integers(0, 18, size=g.shape, dtype=np.uint8)
    mask = np.asfortranarray(rng.integers(0, 2, size=g.shape, dtype=np.uint8))
    p = tmp_path / "plain.npz"
    np.savez(p, semantics=sem, mask_lidar=mask, mask_camera=mask.astype(bool))  # stored, not deflated
    lf = load_labels(p, "occ3d", g)
    np.testing.assert_array_equal(lf.semantics, sem)
    np.testing.assert_array_equal(lf.mask_lidar, mask)
    assert lf.mask_camera.dtype == np.uint8
    np.testing.assert_array_equal(lf.mask_camera, mask)
    # an object array is refused without unpickling anything
    p2 = tmp_path / "objects.npz"
    np.savez(p2, semantics=np.array([{"a": 1}], dtype=object))
    with pytest.raises(LabelError, match="objects.npz.*Python objects"):
        load_labels(p2, "occ3d", g, masks=False)


def test_waymo_camera_mask_is_infov_and_final_voxel_state(tmp_path):
    """Occ3D evaluates Waymo under infov & final_voxel_state: a voxel visible to the ray cast but
    outside every camera's field of view is not in the camera mask."""
    g = OCC3D_WAYMO
    rng = np.random.default_rng(0)
    final = rng.integers(0, 2, g.shape, dtype=np.uint8)
    infov = rng.random(g.shape) < 0.5
    path = tmp_path / "000_04.npz"
    atomic_save_npz(path, voxel_label=np.full(g.shape, 23, np.uint8), origin_voxel_state=final,
                    final_voxel_state=final, infov=infov)
    lf = load_labels(path, "waymo", g)
    np.testing.assert_array_equal(lf.mask_camera, (final.astype(bool) & infov).astype(np.uint8))
    assert lf.mask_camera.dtype == np.uint8 and 0 < lf.mask_camera.sum() < final.sum()
    np.testing.assert_array_equal(lf.mask_lidar, final)  # the lidar mask is origin_voxel_state alone
    # a file without infov cannot be evaluated the Occ3D way: named, not guessed
    atomic_save_npz(path, voxel_label=np.full(g.shape, 23, np.uint8), origin_voxel_state=final,
                    final_voxel_state=final)
    with pytest.raises(LabelError, match=r"000_04\.npz: missing key 'infov'"):
        load_labels(path, "waymo", g)
    assert load_labels(path, "waymo", g, masks=False).mask_camera is None  # labels alone need no masks
