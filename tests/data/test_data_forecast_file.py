"""Forecast file (contract 6): round trips and errors that name the file and the key."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from occtens.grid import OCC3D_NUSCENES, OCC3D_WAYMO, GridSpec
from occtens.data.forecast_file import ForecastError, is_forecast_file, load_forecast, save_forecast

TINY = GridSpec(
    name="tiny-fc",
    shape=(6, 5, 3),
    voxel_size=(0.4, 0.4, 0.4),
    range_min=(-1.2, -1.0, -0.6),
    class_names=("a", "b", "free"),
    free_index=2,
    palette=((1, 2, 3), (4, 5, 6), (255, 255, 255)),
)


def _labels(T, grid=TINY, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, grid.num_classes, size=(T, *grid.shape), dtype=np.uint8)


def test_round_trip_all_fields(tmp_path):
    pred, gt, hist = _labels(3, seed=1), _labels(3, seed=2), _labels(2, seed=3)
    tp = np.array([[1.0, 0.1], [2.0, 0.2], [3.0, 0.4]])
    tg = np.array([[1.1, 0.0], [2.1, 0.0], [3.3, 0.0]], np.float32)
    p = save_forecast(tmp_path / "f.npz", pred, gt, hist, grid=TINY, traj_pred=tp, traj_gt=tg,
                      meta={"model": "copy-last", "dt": 0.5})
    assert is_forecast_file(p)
    fc = load_forecast(p)
    np.testing.assert_array_equal(fc.pred, pred)
    np.testing.assert_array_equal(fc.gt, gt)
    np.testing.assert_array_equal(fc.history, hist)
    np.testing.assert_allclose(fc.traj_pred, tp.astype(np.float32))
    np.testing.assert_array_equal(fc.traj_gt, tg)
    assert fc.pred.dtype == np.uint8 and fc.traj_pred.dtype == np.float32
    assert fc.grid == TINY
    assert fc.meta == {"model": "copy-last", "dt": 0.5}
    assert fc.num_future == 3
    # the grid travels as a JSON string and the file loads without pickle
    with np.load(p, allow_pickle=False) as z:
        assert json.loads(str(z["grid"]))["name"] == "tiny-fc"
        assert set(z.files) == {"pred", "gt", "history", "traj_pred", "traj_gt", "grid", "meta"}


def test_round_trip_minimal_and_tensors(tmp_path):
    pred = torch.from_numpy(_labels(2, OCC3D_WAYMO).astype(np.int64))
    p = save_forecast(tmp_path / "m.npz", pred, grid="occ3d-waymo")
    fc = load_forecast(p)
    assert fc.gt is None and fc.history is None and fc.traj_pred is None and fc.traj_gt is None
    assert fc.grid == OCC3D_WAYMO and fc.meta == {}
    np.testing.assert_array_equal(fc.pred, pred.numpy().astype(np.uint8))


def test_save_errors_name_the_file_and_problem(tmp_path):
    f = tmp_path / "bad.npz"
    with pytest.raises(ForecastError, match=r"bad\.npz.*'pred'.*one sample per file"):
        save_forecast(f, _labels(2)[None], grid=TINY)
    with pytest.raises(ForecastError, match=r"'gt' shape"):
        save_forecast(f, _labels(2), gt=_labels(3), grid=TINY)
    with pytest.raises(ForecastError, match=r"'history' must have shape"):
        save_forecast(f, _labels(2), history=np.zeros((2, 6, 5, 4), np.uint8), grid=TINY)
    with pytest.raises(ForecastError, match=r"'traj_pred' must have shape \(2, 2\)"):
        save_forecast(f, _labels(2), traj_pred=np.zeros((3, 2)), grid=TINY)
    bad = _labels(2)
    bad[0, 0, 0, 0] = 9
    with pytest.raises(ForecastError, match="class id 9"):
        save_forecast(f, bad, grid=TINY)
    with pytest.raises(ForecastError, match="integer class ids"):
        save_forecast(f, _labels(2).astype(np.float32), grid=TINY)
    with pytest.raises(ForecastError, match="JSON"):
        save_forecast(f, _labels(2), grid=TINY, meta={"x": object()})
    assert not f.exists()


def test_load_errors_name_the_file_and_key(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        load_forecast(tmp_path / "nope.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(ForecastError, match=r"junk\.npz.*not a readable npz"):
        load_forecast(junk)
    grid_json = np.array(json.dumps(TINY.to_dict()))
    nopred = tmp_path / "nopred.npz"
    np.savez(nopred, gt=_labels(2), grid=grid_json)
    with pytest.raises(ForecastError, match=r"nopred\.npz: missing key 'pred'"):
        load_forecast(nopred)
    nogrid = tmp_path / "nogrid.npz"
    np.savez(nogrid, pred=_labels(2))
    with pytest.raises(ForecastError, match="missing key 'grid'"):
        load_forecast(nogrid)
    wrongdtype = tmp_path / "dtype.npz"
    np.savez(wrongdtype, pred=_labels(2).astype(np.int64), grid=grid_json)
    with pytest.raises(ForecastError, match=r"dtype\.npz: 'pred' must be uint8"):
        load_forecast(wrongdtype)
    wrongshape = tmp_path / "shape.npz"
    np.savez(wrongshape, pred=_labels(2), grid=np.array(json.dumps(OCC3D_NUSCENES.to_dict())))
    with pytest.raises(ForecastError, match=r"shape\.npz: 'pred' must have shape \(T, 200, 200, 16\)"):
        load_forecast(wrongshape)
    badgrid = tmp_path / "badgrid.npz"
    np.savez(badgrid, pred=_labels(2), grid=np.array("{not json"))
    with pytest.raises(ForecastError, match="'grid' is not a GridSpec"):
        load_forecast(badgrid)
    assert not is_forecast_file(junk)
