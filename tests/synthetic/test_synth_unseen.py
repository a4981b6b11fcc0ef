"""``occtens synth --unseen``: val worlds from a seed branch that no training set of any seed draws from."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from occtens.cli import main as cli_main
from occtens.data.synthetic import SynthConfig, generate_dataset
from occtens.data.synthetic.generate import SPLITS, TRAIN_BRANCHES, scene_name, scene_rngs

REPO = Path(__file__).resolve().parents[2]


def _first_draws(seed: int, kind: str, idx: int) -> tuple[int, ...]:
    """The first values of a scene's two random streams: equal streams would mean one world."""
    rng_world, rng_noise = scene_rngs(seed, kind, idx)
    return tuple(rng_world.integers(0, 2**63, size=4).tolist()) + tuple(rng_noise.integers(0, 2**63, size=2).tolist())


def test_unseen_branch_is_disjoint_from_every_training_branch():
    assert SPLITS["unseen"] not in {SPLITS[k] for k in TRAIN_BRANCHES}
    assert len(set(SPLITS.values())) == len(SPLITS)
    # the streams themselves: the 12 standard unseen worlds (and a few more seeds) against the
    # train scenes of many seeds and scene indices, and the ordinary val scenes
    unseen = {_first_draws(s, "unseen", i) for s in range(3) for i in range(12)}
    seen = {_first_draws(s, k, i) for s in range(40) for k in ("train", "val") for i in range(60)}
    assert len(unseen) == 36 and not unseen & seen
    assert scene_name(0, "unseen", 3) == "synth-s0-unseen-003"


def test_unseen_config_writes_val_only():
    with pytest.raises(ValueError, match="val scenes only"):
        SynthConfig(unseen=True, train_scenes=2, val_scenes=1).validate()
    with pytest.raises(ValueError, match="unseen must be a bool"):
        SynthConfig(unseen=1, train_scenes=0, val_scenes=1).validate()


def test_unseen_dataset_is_other_worlds_than_the_ordinary_val(tmp_path):
    kw = dict(val_scenes=1, frames=3, seed=5, lidar_sweeps=1)
    s_unseen = generate_dataset(tmp_path / "u", SynthConfig(train_scenes=0, unseen=True, **kw))
    s_val = generate_dataset(tmp_path / "v", SynthConfig(train_scenes=1, **kw))
    assert s_unseen.scenes == {"train": [], "val": ["synth-s5-unseen-000"]}
    assert s_val.scenes["val"] == ["synth-s5-val-000"]
    ann_u = json.loads((tmp_path / "u" / "annotations.json").read_text())
    ann_v = json.loads((tmp_path / "v" / "annotations.json").read_text())
    assert ann_u["train_split"] == [] and ann_u["val_split"] == ["synth-s5-unseen-000"]
    fu = next(iter(ann_u["scene_infos"]["synth-s5-unseen-000"].values()))
    poses = [next(iter(ann_v["scene_infos"][n].values()))["ego_pose"] for n in ann_v["scene_infos"]]
    assert all(fu["ego_pose"] != p for p in poses)  # another world: another start pose
    tokens_u = set(ann_u["scene_infos"]["synth-s5-unseen-000"])
    assert not tokens_u & {t for n in ann_v["scene_infos"] for t in ann_v["scene_infos"][n]}


def test_cli_unseen_defaults_to_no_train_scenes_and_refuses_train_scenes(tmp_path, capsys):
    out = tmp_path / "unseen"
    assert cli_main(["synth", "--unseen", "--val-scenes", "1", "--frames", "2", "--lidar-sweeps", "1", "--quiet",
                     "--seed", "2", "--out", str(out)]) == 0
    ann = json.loads((out / "annotations.json").read_text())
    assert ann["train_split"] == [] and ann["val_split"] == ["synth-s2-unseen-000"]
    capsys.readouterr()
    assert cli_main(["synth", "--unseen", "--train-scenes", "3", "--out", str(tmp_path / "x")]) == 1
    assert "val scenes only" in capsys.readouterr().err


def test_standard_unseen_worlds_config_is_its_command():
    cfg = yaml.safe_load((REPO / "configs" / "unseen_worlds.yaml").read_text())
    synth = SynthConfig(**cfg["synth"]).validate()
    assert cfg["name"] == "unseen-worlds" and synth.unseen and synth.train_scenes == 0
    assert synth.val_scenes >= 12 and synth.frames == SynthConfig().frames  # as long as the default val scenes
    assert synth == SynthConfig(unseen=True, train_scenes=0, val_scenes=12)  # = the documented command's config
    assert cfg["command"] == "occtens synth --unseen --val-scenes 12"
