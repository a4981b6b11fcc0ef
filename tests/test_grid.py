import numpy as np
import pytest

from occtens.grid import OCC3D_NUSCENES, OCC3D_WAYMO, GridSpec, get_grid


def test_nuscenes_spec_matches_design():
    g = OCC3D_NUSCENES
    assert g.shape == (200, 200, 16)
    assert g.num_classes == 18 and g.free_index == 17 and g.class_names[17] == "free"
    assert g.class_names[4] == "car" and g.class_names[11] == "driveable_surface"
    assert g.range_max == pytest.approx((40.0, 40.0, 5.4))
    assert g.occupied_classes == tuple(range(17))
    # ego at the grid centre: voxel 99 and 100 straddle x = 0
    xc = g.voxel_centers(0)
    assert xc[99] == pytest.approx(-0.2) and xc[100] == pytest.approx(0.2)
    assert g.metric_to_index(np.array([0.1, -0.1, -0.9])).tolist() == [100, 99, 0]


def test_waymo_spec_maps_free():
    g = OCC3D_WAYMO
    assert g.num_classes == 16 and g.free_index == 15 and g.raw_free_index == 23
    assert g.class_names[13] == "ROAD"


def test_round_trip_and_lookup():
    for g in (OCC3D_NUSCENES, OCC3D_WAYMO):
        assert GridSpec.from_dict(g.to_dict()) == g
        assert get_grid(g.name) is g
    with pytest.raises(KeyError, match="unknown grid"):
        get_grid("kitti")


def test_validation():
    d = OCC3D_NUSCENES.to_dict()
    d["palette"] = d["palette"][:-1]
    with pytest.raises(ValueError, match="palette"):
        GridSpec.from_dict(d)
