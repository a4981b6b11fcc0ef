"""``occtens render`` end to end: a real frame, a forecast file, a scene folder, a scene index,
and bad input reported as one clear line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from occtens.cli import main
from occtens.data.index import Frame, Scene, SceneIndex
from occtens.grid import OCC3D_NUSCENES as G
from occtens.data.forecast_file import save_forecast
from occtens.viz.inputs import frames_from_folder, parse_frames


def _sem(nuscenes_fixtures, which="a"):
    with np.load(nuscenes_fixtures / f"occ3d_frame_{which}_labels.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture
def occ3d_root(tmp_path, nuscenes_fixtures):
    """A 3-frame Occ3D layout whose folder-name order differs from its time order."""
    d = _sem(nuscenes_fixtures)
    root = tmp_path / "occ3d"
    infos = {}
    tokens = ["tok_c", "tok_a", "tok_b"]  # time order
    for t, tok in enumerate(tokens):
        f = root / "gts" / "scene-1" / tok / "labels.npz"
        f.parent.mkdir(parents=True)
        np.savez_compressed(f, semantics=np.roll(d["semantics"], -3 * t, axis=0), mask_lidar=d["mask_lidar"],
                            mask_camera=d["mask_camera"])
        infos[tok] = {"timestamp": 1_000_000 + 500_000 * t,
                      "ego_pose": {"translation": [1.2 * t, 0, 0], "rotation": [1, 0, 0, 0]},
                      "gt_path": f"gts/scene-1/{tok}/labels.npz", "prev": "", "next": "", "camera_sensor": {}}
    (root / "annotations.json").write_text(json.dumps({"train_split": ["scene-1"], "val_split": [],
                                                       "scene_infos": {"scene-1": infos}}))
    return root, tokens, d["semantics"]


def test_render_frame_png(tmp_path, nuscenes_fixtures, capsys):
    out = tmp_path / "a.png"
    assert main(["render", str(nuscenes_fixtures / "occ3d_frame_a_labels.npz"), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    im = np.asarray(Image.open(out).convert("RGB"))
    assert im.shape[0] >= 600 and im.shape[1] >= 800 + 600  # iso 800x600 beside a 600x600 BEV
    out_bev = tmp_path / "b.png"
    assert main(["render", str(nuscenes_fixtures / "occ3d_frame_b_labels.npz"), "--out", str(out_bev),
                 "--view", "bev", "--mask", "camera"]) == 0
    assert Image.open(out_bev).size[0] >= 600


def test_render_forecast_png_and_gif(tmp_path, nuscenes_fixtures):
    sem = _sem(nuscenes_fixtures)["semantics"]
    hist = np.stack([np.roll(sem, 2 * (2 - i), axis=0) for i in range(2)])
    gt = np.stack([np.roll(sem, -2 * (i + 1), axis=0) for i in range(3)])
    pred = np.stack([sem] * 3)
    traj = np.array([[0.8, 0.0], [1.6, 0.0], [2.4, 0.1]])
    fc = save_forecast(tmp_path / "fc.npz", pred, gt, hist, grid=G, traj_pred=traj, traj_gt=traj, meta={"model": "copy"})
    assert main(["render", str(fc), "--out", str(tmp_path / "fc.png")]) == 0
    w, h = Image.open(tmp_path / "fc.png").size
    assert w > 5 * 200 and h > 2 * 200  # 2 history + 3 future columns, GT and Pred rows
    assert main(["render", str(fc), "--out", str(tmp_path / "x.png"), "--scene", "s"]) == 1
    assert main(["render", str(fc), "--out", str(tmp_path / "x.png"), "--frames", "1"]) == 1
    assert main(["render", str(fc), "--out", str(tmp_path / "fc.gif"), "--fps", "4"]) == 0
    with Image.open(tmp_path / "fc.gif") as im:
        assert im.n_frames == 2 + 3


def test_render_scene_folder_in_time_order(occ3d_root, tmp_path):
    root, tokens, sem = occ3d_root
    folder = root / "gts" / "scene-1"
    items, grid = frames_from_folder(folder, None)
    for t, it in enumerate(items):  # time order from annotations.json, not folder names
        np.testing.assert_array_equal(it.semantics, np.roll(sem, -3 * t, axis=0))
    assert main(["render", str(folder), "--out", str(tmp_path / "s.gif"), "--view", "bev"]) == 0
    with Image.open(tmp_path / "s.gif") as im:
        assert im.n_frames == 3
    assert main(["render", str(folder), "--out", str(tmp_path / "s1.gif"), "--view", "bev", "--frames", "1:"]) == 0
    with Image.open(tmp_path / "s1.gif") as im:
        assert im.n_frames == 2


def test_render_scene_index(occ3d_root, tmp_path, capsys):
    root, tokens, _ = occ3d_root
    scenes = [
        Scene(name, [Frame(f"{name}-{tok}", 1_000_000 + 500_000 * t, f"gts/scene-1/{tok}/labels.npz", np.eye(4))
                     for t, tok in enumerate(tokens)])
        for name in ("scene-1", "scene-2")
    ]
    idx = SceneIndex(grid=G, label_format="occ3d", root=str(root), scenes=scenes,
                     splits={"train": ["scene-1"], "val": ["scene-2"]})
    ipath = idx.save(tmp_path / "index.json")
    assert main(["render", str(ipath), "--scene", "scene-2", "--frames", "1", "--out", str(tmp_path / "one.png"),
                 "--view", "iso", "--size", "320x240"]) == 0
    assert Image.open(tmp_path / "one.png").size[0] >= 320
    assert main(["render", str(ipath), "--scene", "scene-1", "--frames", "0:2", "--out", str(tmp_path / "two.gif"),
                 "--view", "bev"]) == 0
    with Image.open(tmp_path / "two.gif") as im:
        assert im.n_frames == 2
    capsys.readouterr()
    # several scenes and no --scene: say so, listing names
    assert main(["render", str(ipath), "--out", str(tmp_path / "x.gif")]) == 1
    assert "--scene" in capsys.readouterr().err
    assert main(["render", str(ipath), "--scene", "nope", "--out", str(tmp_path / "x.gif")]) == 1
    assert "no scene 'nope'" in capsys.readouterr().err
    # a .png cannot hold a whole scene
    assert main(["render", str(ipath), "--scene", "scene-1", "--out", str(tmp_path / "x.png")]) == 1
    assert "3 frames selected" in capsys.readouterr().err


def test_bad_input_is_one_clear_line(tmp_path, nuscenes_fixtures, capsys):
    frame = str(nuscenes_fixtures / "occ3d_frame_a_labels.npz")
    assert main(["render", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "o.png")]) == 1
    err = capsys.readouterr().err
    assert "missing.npz" in err and err.count("\n") == 1 and "Traceback" not in err
    assert main(["render", frame, "--out", str(tmp_path / "o.bmp")]) == 1
    assert "suffix" in capsys.readouterr().err
    other = tmp_path / "other.npz"
    np.savez(other, foo=np.zeros(3))
    assert main(["render", str(other), "--out", str(tmp_path / "o.png")]) == 1
    assert "other.npz" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    np.savez(bad, semantics=np.zeros((10, 10, 4), np.uint8))
    assert main(["render", str(bad), "--out", str(tmp_path / "o.png")]) == 1
    assert "bad.npz" in capsys.readouterr().err
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"garbage")
    assert main(["render", str(junk), "--out", str(tmp_path / "o.png")]) == 1
    assert "junk.npz" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()  # (an output inside the input folder is refused before it is read)
    assert main(["render", str(tmp_path / "empty"), "--out", str(tmp_path / "o.gif")]) == 1
    assert "not an Occ3D scene folder" in capsys.readouterr().err
    with pytest.raises(ValueError, match="selects no frame"):
        parse_frames("5:9", 3, "x")
    with pytest.raises(ValueError, match="expected A:B"):
        parse_frames("a:b", 3, "x")
    assert list(parse_frames("-1", 4, "x")) == [3] and list(parse_frames(":2", 4, "x")) == [0, 1]


def test_mp4_without_extra_fails_clearly(tmp_path, nuscenes_fixtures, capsys, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "imageio_ffmpeg":
            raise ImportError("no module")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    sem = _sem(nuscenes_fixtures)["semantics"]
    fc = save_forecast(tmp_path / "fc.npz", np.stack([sem]), grid=G)
    assert main(["render", str(fc), "--out", str(tmp_path / "v.mp4")]) == 1
    assert "occtens[video]" in capsys.readouterr().err
