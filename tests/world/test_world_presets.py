"""Which preset is which model: ``paper`` has none of the ego priors (the paper's TENSFormer),
``cpu`` has all of them, and ``shipped`` names the shipped model's configuration (``cpu`` +
configs/cpu_long.yaml + the world run's 1200 steps), equal to what weights/cpu saved and recorded."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from occtens.config import from_dict, to_dict
from occtens.presets import CPU_EGO_PRIORS, get_preset
from occtens.pretrained import load_pretrained_config
from occtens.tokenizer.config import TokenizerConfig
from occtens.world.config import WorldConfig

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "weights" / "cpu"


def test_the_paper_preset_is_the_papers_model_and_cpu_has_every_ego_prior():
    assert get_preset("paper").world.ego_priors is None and WorldConfig().ego_priors is None
    assert get_preset("cpu").world.ego_priors == CPU_EGO_PRIORS
    assert get_preset("cpu").world.without_pose().ego_priors.warp_prior is False


def test_shipped_preset_is_cpu_with_the_long_tokenizer_and_the_world_runs_steps():
    want = get_preset("cpu", ["world_train.max_steps=1200"], config_file=REPO / "configs" / "cpu_long.yaml")
    got = get_preset("shipped")
    assert got.name == "shipped"
    want.name = "shipped"
    assert got == want


@pytest.mark.skipif(not (SHIPPED / "MANIFEST.json").is_file(), reason="no shipped weights")
def test_shipped_preset_is_what_the_shipped_folder_saved_and_recorded():
    """The saved configs are the preset's; the recorded training configs too, but for the time caps
    (each recorded one is the last ``--resume`` chunk's ``--max-minutes``)."""
    p = get_preset("shipped")
    assert load_pretrained_config(SHIPPED, WorldConfig) == p.world
    assert load_pretrained_config(SHIPPED / "tokenizer", TokenizerConfig) == p.tokenizer
    m = json.loads((SHIPPED / "MANIFEST.json").read_text())
    tok, world = m["tokenizer"]["config"], m["world"]["config"]
    assert tok["tokenizer"] == to_dict(p.tokenizer) and tok["motion"] == to_dict(p.motion)
    assert tok["tokenizer_recipe"] == to_dict(p.tokenizer_recipe)
    assert world["world_recipe"] == to_dict(p.world_recipe)
    # the world run's record holds the preset before the tokenizer's vocabulary was filled in
    assert from_dict(WorldConfig, world["world"]).for_tokenizers(p.tokenizer, p.motion.num_bins) == p.world
    for rec, cfg in ((tok["tokenizer_train"], p.tokenizer_train), (world["world_train"], p.world_train)):
        assert {**rec, "max_minutes": None} == {**to_dict(cfg), "max_minutes": None}


def test_the_paper_options_config_is_shipped_without_any_ego_prior():
    """configs/paper_options_cpu.yaml (the README's "paper's options only" rows): the shipped
    preset with world.ego_priors null and nothing else changed, so only the paper's options differ."""
    import dataclasses

    got = get_preset("shipped", config_file=REPO / "configs" / "paper_options_cpu.yaml")
    want = get_preset("shipped")
    assert got.world.ego_priors is None and want.world.ego_priors is not None
    assert dataclasses.replace(got.world, ego_priors=want.world.ego_priors) == want.world
    assert (got.tokenizer, got.world_recipe, got.world_train) == (want.tokenizer, want.world_recipe, want.world_train)
