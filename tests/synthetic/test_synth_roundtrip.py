"""synth -> occtens index --source occ3d -> OccWindows: poses and static structure agree.

The checks use only what is on disk and the contracts: the ego displacement the windows report
must equal the one computed here from annotations.json, and static buildings in frame t, moved by
that relative pose, must land on buildings in frame t+1 (and must not under a wrong motion).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from synth_helpers import load_json, pose_xyyaw  # noqa: E402

from occtens.cli import main  # noqa: E402
from occtens.data.index import SceneIndex  # noqa: E402
from occtens.data.windows import OccWindows  # noqa: E402
from occtens.grid import OCC3D_NUSCENES as G  # noqa: E402

MANMADE = 15


def _index(root: Path, tmp_path: Path) -> SceneIndex:
    out = tmp_path / "index.json"
    assert main(["index", "--source", "occ3d", "--root", str(root), "--out", str(out)]) == 0
    return SceneIndex.load(out)


def _rel_from_annotations(a: dict, b: dict) -> tuple[float, float, float]:
    """Frame b's pose in frame a's ego frame, from the raw (translation, w x y z) fields."""
    xa, ya, yawa = pose_xyyaw(a)
    xb, yb, yawb = pose_xyyaw(b)
    c, s = math.cos(yawa), math.sin(yawa)
    dx, dy = xb - xa, yb - ya
    dth = math.atan2(math.sin(yawb - yawa), math.cos(yawb - yawa))
    return c * dx + s * dy, -s * dx + c * dy, dth


def _warp_agreement(lab_a: np.ndarray, lab_b: np.ndarray, motion: tuple[float, float, float], cls: int) -> tuple[float, int]:
    """Fraction of frame-a voxels of ``cls`` that land on ``cls`` in frame b (within one voxel in x/y)."""
    dx, dy, dth = motion
    ii, jj, kk = np.nonzero(lab_a == cls)
    x = G.range_min[0] + (ii + 0.5) * 0.4
    y = G.range_min[1] + (jj + 0.5) * 0.4
    c, s = math.cos(dth), math.sin(dth)
    px, py = x - dx, y - dy
    xb, yb = c * px + s * py, -s * px + c * py  # R(dth)^T (p - d)
    ib = np.floor((xb - G.range_min[0]) / 0.4).astype(int)
    jb = np.floor((yb - G.range_min[1]) / 0.4).astype(int)
    ok = (ib >= 1) & (ib < 199) & (jb >= 1) & (jb < 199)
    ib, jb, kb = ib[ok], jb[ok], kk[ok]
    hit = np.zeros(len(ib), bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            hit |= lab_b[ib + di, jb + dj, kb] == cls
    return float(hit.mean()) if len(hit) else 1.0, int(len(hit))


def test_roundtrip_poses_and_static_structure(tiny_synth, tmp_path):
    root, _ = tiny_synth
    ann = load_json(root / "annotations.json")
    idx = _index(root, tmp_path)
    assert idx.label_format == "occ3d"
    assert sorted(idx.splits["train"]) == ann["train_split"] and sorted(idx.splits["val"]) == ann["val_split"]
    assert all(f.agents is not None for s in idx.scenes for f in s.frames)
    ds = OccWindows(idx, "train", history=2, future=3, load_masks=True)
    assert len(ds) == 1  # 5 frames, one window of 5
    item = ds[0]
    scene = item["scene"]
    infos = ann["scene_infos"][scene]
    assert item["tokens"] == list(infos)
    labels = item["labels"]
    labels = labels.numpy() if hasattr(labels, "numpy") else np.asarray(labels)
    rel = np.asarray(item["rel_motion"])
    moved = 0.0
    for t in range(1, 5):
        a, b = infos[item["tokens"][t - 1]], infos[item["tokens"][t]]
        ref = _rel_from_annotations(a, b)
        assert np.allclose(rel[t], ref, atol=2e-4), (t, rel[t], ref)
        moved += math.hypot(ref[0], ref[1])
        agree, n = _warp_agreement(labels[t - 1], labels[t], ref, MANMADE)
        assert n > 200, "the scene should show buildings"
        assert agree > 0.97, (t, agree)
        # the same check under "no motion" must fail whenever the ego moved a few voxels
        if math.hypot(ref[0], ref[1]) > 1.6 or abs(ref[2]) > 0.05:
            wrong, _ = _warp_agreement(labels[t - 1], labels[t], (0.0, 0.0, 0.0), MANMADE)
            assert wrong < agree - 0.03, (t, wrong, agree)
    # the future trajectory in the last history frame's ego frame, from the raw poses
    x1, y1, yaw1 = pose_xyyaw(infos[item["tokens"][1]])
    for k in range(3):
        xk, yk, _ = pose_xyyaw(infos[item["tokens"][2 + k]])
        c, s = math.cos(yaw1), math.sin(yaw1)
        exp = (c * (xk - x1) + s * (yk - y1), -s * (xk - x1) + c * (yk - y1))
        assert np.allclose(np.asarray(item["traj"][k]), exp, atol=2e-4)
    assert item["mask_camera"].shape == labels.shape


def test_static_cells_follow_ego_motion_over_a_longer_scene(tmp_path):
    """A scene where the ego drives: a far-apart frame pair too (t -> t+3), not only neighbours."""
    from occtens.data.synthetic import SynthConfig, generate_dataset

    root = tmp_path / "d"
    generate_dataset(root, SynthConfig(train_scenes=1, val_scenes=0, frames=8, seed=21))
    ann = load_json(root / "annotations.json")
    infos = ann["scene_infos"][ann["train_split"][0]]
    toks = list(infos)
    from synth_helpers import load_labels

    for t0, t1 in ((0, 3), (4, 7)):
        a, b = infos[toks[t0]], infos[toks[t1]]
        ref = _rel_from_annotations(a, b)
        la, lb = load_labels(root, a)["semantics"], load_labels(root, b)["semantics"]
        for cls in (MANMADE, 13):  # buildings and sidewalks
            agree, n = _warp_agreement(la, lb, ref, cls)
            if n > 100:
                assert agree > 0.95, (t0, t1, cls, agree)


def test_static_cells_follow_the_ego_through_a_turn(tmp_path):
    """Rotation too: find (cheaply, without rendering) a small scene whose ego turns, render it,
    and warp buildings across the frames with the largest heading change."""
    from occtens.data.synthetic import SynthConfig, generate_dataset
    from occtens.data.synthetic.generate import scene_rngs
    from occtens.data.synthetic.network import make_network
    from occtens.data.synthetic.traffic import simulate_world
    from synth_helpers import load_labels

    frames = 10
    for seed in range(60):
        rng = scene_rngs(seed, "train", 0)[0]
        traj = simulate_world(make_network(rng), rng, frames, 0.5)[0]
        if np.abs(np.diff(np.unwrap(traj.yaw[0]))).max() > 0.12:
            break
    else:  # pragma: no cover - the generator always turns somewhere in 60 worlds
        raise AssertionError("no turning ego in 60 worlds")
    root = tmp_path / "turn"
    generate_dataset(root, SynthConfig(train_scenes=1, val_scenes=0, frames=frames, seed=seed))
    infos = load_json(root / "annotations.json")["scene_infos"][f"synth-s{seed}-train-000"]
    toks = list(infos)
    rels = [_rel_from_annotations(infos[a], infos[b]) for a, b in zip(toks[:-1], toks[1:])]
    t = int(np.argmax([abs(r[2]) for r in rels]))
    assert abs(rels[t][2]) > 0.12
    la, lb = (load_labels(root, infos[toks[i]])["semantics"] for i in (t, t + 1))
    agree, n = _warp_agreement(la, lb, rels[t], MANMADE)
    wrong, _ = _warp_agreement(la, lb, (rels[t][0], rels[t][1], 0.0), MANMADE)  # the turn ignored
    assert n > 200 and agree > 0.97, (agree, n)
    assert wrong < agree - 0.05, (wrong, agree)


def test_val_worlds_do_not_depend_on_the_number_of_train_worlds(tmp_path):
    """The val split is a fixed benchmark: growing the train set (the default did, 10 -> 40) must
    not change a single val voxel, or results on the "default val split" stop being comparable."""
    from occtens.data.synthetic import SynthConfig, generate_dataset
    from synth_helpers import load_labels

    roots = []
    for n_train in (0, 2):
        root = tmp_path / f"t{n_train}"
        generate_dataset(root, SynthConfig(train_scenes=n_train, val_scenes=1, frames=3, seed=5))
        roots.append(root)
    anns = [load_json(r / "annotations.json") for r in roots]
    assert anns[0]["val_split"] == anns[1]["val_split"]
    name = anns[0]["val_split"][0]
    infos = [a["scene_infos"][name] for a in anns]
    assert list(infos[0]) == list(infos[1])  # same sample tokens
    for tok in infos[0]:
        a, b = (load_labels(r, inf[tok])["semantics"] for r, inf in zip(roots, infos))
        assert np.array_equal(a, b)
    assert anns[0]["train_split"] == [] and len(anns[1]["train_split"]) == 2
