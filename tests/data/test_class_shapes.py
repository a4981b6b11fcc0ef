"""scripts/class_shapes.py on a frame built by hand: every figure counted here from the layout."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from occtens.grid import OCC3D_NUSCENES as G

REPO = Path(__file__).resolve().parents[2]
FREE, MANMADE, VEG, ROAD = G.free_index, G.class_names.index("manmade"), G.class_names.index("vegetation"), 11


def _script():
    spec = importlib.util.spec_from_file_location("class_shapes", REPO / "scripts" / "class_shapes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _frame() -> np.ndarray:
    """A wall one column thick and 3 long, levels 4-7 (12 voxels); one lone vegetation voxel; road
    at level 1 over a 10 x 10 patch (100 voxels)."""
    sem = np.full(G.shape, FREE, np.uint8)
    sem[20:30, 20:30, 1] = ROAD
    sem[50, 60:63, 4:8] = MANMADE
    sem[100, 100, 9] = VEG
    return sem


def test_the_figures_of_a_hand_built_frame():
    s = _script()
    sem = _frame()
    wall = s.class_shape(sem, G, "manmade")
    columns = 200 * 200
    assert wall["share"] == pytest.approx(100 * 12 / 113)
    assert wall["columns"] == pytest.approx(100 * 3 / columns)
    assert wall["per_column"] == pytest.approx(4.0)
    assert wall["level"] == pytest.approx(5.5)  # levels 4, 5, 6, 7 equally often
    # same-class 6-neighbours in a 1 x 3 x 4 wall: none in x, 1-2 in y, 1-2 in z; fewer than 3 only
    # at an end in y and an end in z: 2 x 2 = 4 of the 12 voxels
    assert wall["solid"] == pytest.approx(100 * 8 / 12)
    veg = s.class_shape(sem, G, "vegetation")
    assert (veg["per_column"], veg["level"], veg["solid"]) == (1.0, 9.0, 0.0)
    assert s.class_shape(sem, G, "barrier") is None
    # means over the frames that hold a class; a frame without it does not count
    empty = np.full(G.shape, FREE, np.uint8)
    empty[0, 0, 0] = ROAD
    both = s.shapes([sem, empty], G)
    assert both["manmade"] == pytest.approx(wall) and both["barrier"] is None


def test_the_table_and_the_command_line(tmp_path, capsys):
    s = _script()
    path = tmp_path / "labels.npz"
    sem = _frame()
    np.savez(path, semantics=sem, mask_lidar=np.ones_like(sem), mask_camera=np.ones_like(sem))
    assert s.main(["--labels", str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "| class | figure | 1 label files |"
    assert "| manmade | per_column | 4.00 |" in out and "| barrier | share | - |" in out
    with pytest.raises(SystemExit):
        s.main([])
