"""What the synthetic world contains: agent boxes match the voxels, classes, distinct val worlds,
a non-trivial ego motion."""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from synth_helpers import box_footprint, load_json, load_labels, pose_xyyaw  # noqa: E402

from occtens.data.synthetic import SynthConfig, generate_dataset  # noqa: E402
from occtens.data.synthetic.network import make_network  # noqa: E402
from occtens.data.synthetic.traffic import simulate_world  # noqa: E402
from occtens.grid import OCC3D_NUSCENES as G  # noqa: E402

AGENT_CLASSES = (2, 3, 4, 5, 6, 7, 9, 10)  # bicycle, bus, car, cv, motorcycle, pedestrian, trailer, truck


def _frames(root: Path):
    ann = load_json(root / "annotations.json")
    agents = load_json(root / "agents.json")
    for scene, infos in ann["scene_infos"].items():
        for tok, info in infos.items():
            yield scene, tok, info, agents["scenes"][scene][tok]


def test_agent_boxes_match_the_voxels(tiny_synth):
    """Agents are labelled where the lidar hit them (Occ3D style): a box near the ego is labelled
    over much of its footprint, far boxes less (the lidar is sparser there and others occlude
    them), and no agent voxel lies outside a box of its class."""
    root, _ = tiny_synth
    covered_cols = 0
    total_cols = 0
    near_cov, far_cov = [], []
    for scene, tok, info, boxes in _frames(root):
        sem = load_labels(root, info)["semantics"]
        pose = pose_xyyaw(info)
        feet = [box_footprint(b, pose) for b in boxes]
        union = np.zeros((200, 200), np.int32)
        for f in feet:
            union += f
        for b, f in zip(boxes, feet):
            n = int(f.sum())
            if n < 3 or (union[f] > 1).any():  # tiny or overlapping another box: ambiguous
                continue
            # skip boxes cut by the grid edge
            ii, jj = np.nonzero(f)
            if ii.min() == 0 or jj.min() == 0 or ii.max() == 199 or jj.max() == 199:
                continue
            has = (sem[f] == b["label"]).any(-1)
            d = float(np.hypot(b["center"][0] - pose[0], b["center"][1] - pose[1]))
            (near_cov if d < 20.0 else far_cov).append(has.mean())
        # the converse: agent-class voxels lie inside (or one cell next to) a box of that class
        for cls in AGENT_CLASSES:
            cols = (sem == cls).any(-1)
            if not cols.any():
                continue
            near = np.zeros((200, 200), bool)
            for b, f in zip(boxes, feet):
                if b["label"] == cls:
                    near |= f
            grown = near.copy()
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    grown |= np.roll(np.roll(near, di, 0), dj, 1)
            covered_cols += int((cols & grown).sum())
            total_cols += int(cols.sum())
    near_cov, far_cov = np.asarray(near_cov), np.asarray(far_cov)
    assert len(near_cov) >= 10 and len(far_cov) >= 10, (len(near_cov), len(far_cov))
    # a near box shows the faces turned to the sensor (and, over the scene, others): a good part of
    # its footprint's columns, never just a stray voxel
    assert (near_cov > 0).mean() >= 0.9 and np.median(near_cov) >= 0.3, near_cov
    assert far_cov.mean() < near_cov.mean(), (far_cov.mean(), near_cov.mean())
    assert covered_cols / total_cols > 0.97, covered_cols / total_cols


def test_box_heights_sit_on_the_ground(tiny_synth):
    """Box centre z = ground under it + height / 2: the box's z-span is where its voxels are."""
    root, _ = tiny_synth
    zlo = G.range_min[2] + np.arange(16) * 0.4
    errs = []
    for scene, tok, info, boxes in _frames(root):
        sem = load_labels(root, info)["semantics"]
        pose = pose_xyyaw(info)
        for b in boxes:
            if b["label"] not in (3, 4, 10):
                continue
            f = box_footprint(b, pose)
            if f.sum() < 10:
                continue
            col = (sem[f] == b["label"]).any(0)  # (Z,) levels holding the class
            if not col.any():
                continue
            k_top = int(np.nonzero(col)[0].max())
            top = b["center"][2] + b["size"][2] / 2
            errs.append(abs(min(top, 5.4) - (zlo[k_top] + 0.4)))
    assert len(errs) >= 10
    assert np.median(errs) <= 0.4, np.median(errs)


def test_tiny_set_has_many_classes(tiny_synth):
    _, summary = tiny_synth
    present = summary.classes_present()
    assert len(present) >= 11, present
    for must in ("driveable_surface", "sidewalk", "manmade", "vegetation", "car", "terrain"):
        assert must in present


@pytest.mark.slow
def test_default_set_has_at_least_12_classes(tmp_path):
    s = generate_dataset(tmp_path / "d", SynthConfig(workers=2))
    assert len(s.scenes["train"]) == 40 and len(s.scenes["val"]) == 4 and s.frames == 44 * 40
    present = s.classes_present()
    assert len(present) >= 12, present
    # and every one of them really is in the files: recount a sample scene
    ann = load_json(tmp_path / "d" / "annotations.json")
    seen = np.zeros(18, np.int64)
    for info in ann["scene_infos"][ann["val_split"][0]].values():
        seen += np.bincount(load_labels(tmp_path / "d", info)["semantics"].ravel(), minlength=18)
    assert (seen[:17] > 0).sum() >= 10


def test_val_worlds_are_other_maps(tiny_synth):
    root, _ = tiny_synth
    ann = load_json(root / "annotations.json")
    tr, va = ann["train_split"][0], ann["val_split"][0]
    assert tr != va
    tr_sem = [load_labels(root, i)["semantics"] for i in ann["scene_infos"][tr].values()]
    va_sem = [load_labels(root, i)["semantics"] for i in ann["scene_infos"][va].values()]
    for a in va_sem:
        for b in tr_sem:
            assert (a != b).mean() > 0.01
    # the underlying street networks differ (the seed tree branches by split)
    from occtens.data.synthetic.generate import scene_rngs

    nets = [make_network(scene_rngs(3, split, 0)[0]) for split in ("train", "val")]
    bases = [sorted(round(s.base, 3) for s in n.streets) for n in nets]
    assert bases[0] != bases[1]
    # and train scene i of one split is not val scene i: their ego start poses differ
    p_tr = pose_xyyaw(next(iter(ann["scene_infos"][tr].values())))
    p_va = pose_xyyaw(next(iter(ann["scene_infos"][va].values())))
    assert p_tr != p_va


def test_ego_motion_is_non_trivial():
    """Across worlds the ego cruises at varied speeds, stops and starts, turns, changes lanes."""
    speeds, yaw_rates, events = [], [], Counter()
    stop_and_go = 0
    for seed in range(10):
        rng = np.random.default_rng([99, seed])
        net = make_network(rng)
        traj, _, facts = simulate_world(net, rng, 40, 0.5)
        v = traj.speed[0]
        speeds.append(v)
        yaw_rates.append(np.diff(np.unwrap(traj.yaw[0])) / 0.5)
        events.update(facts["ego_events"])
        if (v < 0.3).any() and v[np.argmax(v < 0.3) :].max() > 2.0:
            stop_and_go += 1
        # the written trajectory moves as fast as its speed says (no teleports)
        step = np.hypot(*np.diff(traj.xy[0], axis=0).T)
        assert np.all(step <= 0.5 * 16.0)
        assert np.allclose(step, 0.5 * (v[1:] + v[:-1]) / 2, atol=0.6)
    v = np.concatenate(speeds)
    yr = np.abs(np.concatenate(yaw_rates))
    assert v.std() > 1.5 and v.max() > 8.0, (v.std(), v.max())
    assert (v < 0.3).mean() > 0.01 and stop_and_go >= 1
    assert yr.max() > 0.3, "some frames turn"
    assert events["left"] + events["right"] >= 5 and events["lane_change"] >= 1, events
    # the fixture's 81 keyframes: |yaw rate| p50 1.1 deg/s (lane keeping is never exact), p90 21
    # deg/s (turns), 51 % of steps under 0.02 rad/s
    assert np.percentile(yr, 90) > np.radians(10.0), np.degrees(np.percentile(yr, 90))
    assert np.radians(0.3) < np.median(yr) < np.radians(3.0), np.degrees(np.median(yr))
    assert 0.35 < (yr < 0.02).mean() < 0.75, "about half the frames drive straight, as in nuScenes"


def test_agents_move_on_their_own(tiny_synth):
    """Between frames, parked boxes stay put in the global frame while traffic and walkers move
    (boxes have no track ids, so match each box to its nearest same-class box of the next frame)."""
    root, _ = tiny_synth
    moved = Counter()
    still = Counter()
    for scene, infos in load_json(root / "annotations.json")["scene_infos"].items():
        agents = load_json(root / "agents.json")["scenes"][scene]
        toks = list(infos)
        for a, b in zip(toks[:-1], toks[1:]):
            nxt = {}
            for bx in agents[b]:
                nxt.setdefault(bx["label"], []).append(bx["center"][:2])
            for bx in agents[a]:
                cands = np.asarray(nxt.get(bx["label"], [[1e9, 1e9]]))
                d = np.hypot(*(cands - np.asarray(bx["center"][:2])).T).min()
                kind = "vehicle" if bx["label"] in (3, 4, 5, 6, 9, 10) else "walker" if bx["label"] in (2, 7) else "other"
                if d < 1e-6:
                    still[kind] += 1
                elif 0.2 < d < 10.0:
                    moved[kind] += 1
    assert still["vehicle"] > 20, still  # parked cars
    assert moved["vehicle"] > 5 and moved["walker"] > 5, moved
