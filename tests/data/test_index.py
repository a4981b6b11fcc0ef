import json

import numpy as np
import pytest

from occtens.data.index import AgentBox, Frame, IndexError_, Scene, SceneIndex
from occtens.grid import OCC3D_NUSCENES


def _index(ts=(0, 500_000, 1_000_000)):
    frames = [
        Frame(token=f"t{i}", timestamp=t, label_path=f"gts/s/t{i}/labels.npz", ego2global=np.eye(4),
              agents=[AgentBox(4, (1.0, 2.0, 0.5), (4.0, 1.8, 1.5), 0.1)] if i == 0 else None)
        for i, t in enumerate(ts)
    ]
    return SceneIndex(OCC3D_NUSCENES, "occ3d", "/data", [Scene("s", frames)], {"val": ["s"]})


def test_save_load_round_trip(tmp_path):
    idx = _index()
    p = idx.save(tmp_path / "index.json")
    back = SceneIndex.load(p)
    assert back.to_dict() == idx.to_dict()
    assert back.scenes[0].frames[0].agents[0].size == (4.0, 1.8, 1.5)
    assert [s.name for s in back.split_scenes("val")] == ["s"]
    assert str(back.label_file(back.scenes[0].frames[1])) == "/data/gts/s/t1/labels.npz"


def test_time_order_problems_named(tmp_path):
    with pytest.raises(IndexError_, match="duplicated timestamp"):
        _index((0, 0, 5)).save(tmp_path / "a.json")
    with pytest.raises(IndexError_, match="broken time order"):
        _index((0, 9, 5)).save(tmp_path / "b.json")
    assert not (tmp_path / "b.json").exists()


def test_load_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(IndexError_, match="bad.json"):
        SceneIndex.load(p)
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(IndexError_, match="not an occtens scene index"):
        SceneIndex.load(p)
    with pytest.raises(IndexError_, match="not found"):
        SceneIndex.load(tmp_path / "missing.json")
