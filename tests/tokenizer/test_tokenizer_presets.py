"""Presets build, validate, take overrides, and the paper-sized tokenizer trains one step on CPU."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from occtens.config import ConfigError, from_dict, to_dict
from occtens.presets import PRESET_NAMES, Preset, get_preset, paper
from occtens.tokenizer import SceneTokenizer, TokenizerLoss


def test_paper_sizes():
    p = paper()
    t = p.tokenizer
    assert t.grid_spec().shape == (200, 200, 16)
    assert (t.downsample, t.codebook_size, t.code_dim) == (8, 4096, 128)
    assert t.scales == (1, 5, 10, 15, 20, 25)
    assert 1 + t.tokens_per_frame == 1377  # the paper's tokens per frame, pose token included
    w = p.tokenizer_recipe.loss
    assert (w.ce, w.lovasz, w.geo_scal, w.sem_scal) == (10.0, 1.0, 0.3, 0.5)
    assert (t.beta, t.phi_ratio) == (0.25, 0.5)
    w = p.world
    assert (w.width, w.heads, w.temporal_layers, w.spatial_layers, w.generation_layers, w.history, w.future) == \
        (128, 4, 4, 4, 4, 4, 6)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_round_trip_through_dicts(name):
    p = get_preset(name)
    assert from_dict(Preset, to_dict(p)) == p


def test_overrides_cli_and_yaml(tmp_path):
    p = get_preset("cpu", ["tokenizer.codebook_size=1024", "tokenizer_train.max_steps=70"])
    assert p.tokenizer.codebook_size == 1024 and p.tokenizer_train.max_steps == 70
    y = tmp_path / "o.yaml"
    y.write_text("tokenizer:\n  scales: [1, 5, 25]\n")
    assert get_preset("cpu", config_file=y).tokenizer.scales == (1, 5, 25)
    with pytest.raises(ConfigError, match="scales"):
        get_preset("cpu", ["tokenizer.scales=[1,5,20]"])
    with pytest.raises(ConfigError, match="unknown key"):
        get_preset("cpu", ["tokenizer.no_such_field=1"])
    r = get_preset("cpu", ["tokenizer_recipe.loss.class_weights=[" + ",".join(["2"] * 18) + "]",
                           "tokenizer_recipe.quantizer_warmup=7"]).tokenizer_recipe
    assert r.loss.class_weights == (2.0,) * 18 and r.quantizer_warmup == 7
    with pytest.raises(ConfigError, match="lovasz_select must be"):
        get_preset("cpu", ["tokenizer_recipe.loss.lovasz_select=best"])
    with pytest.raises(ValueError, match="one weight per class"):
        get_preset("cpu", ["tokenizer_recipe.loss.class_weights=[1,2,3]"])
    with pytest.raises(ConfigError, match="class_weights must be non-negative"):
        get_preset("cpu", ["tokenizer_recipe.loss.class_weights=[" + ",".join(["-1"] * 18) + "]"])
    # the recipe is not part of the network's config any more
    for key in ("tokenizer.loss.lovasz_select=hardest", "tokenizer.quantizer_warmup=7", "tokenizer.restart_every=1"):
        with pytest.raises(ConfigError, match="not a section|unknown key"):
            get_preset("cpu", [key])
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("huge")


CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_shipped_cpu_long_config_is_its_command_line_form():
    """configs/cpu_long.yaml gives exactly the preset of the equivalent ``--set`` flags."""
    from_yaml = get_preset("cpu", config_file=CONFIGS / "cpu_long.yaml")
    from_flags = get_preset("cpu", ["tokenizer.scales=[1,5,10,15,20,25]", "tokenizer.out_hidden=512",
                                    "tokenizer_recipe.loss.lovasz_select=hardest", "tokenizer_train.max_steps=15000",
                                    "tokenizer_train.max_minutes=155"])
    assert from_yaml == from_flags
    assert from_yaml != get_preset("cpu")
    assert 1 + from_yaml.tokenizer.tokens_per_frame == 1377  # the paper's scales


def _one_step(preset_name: str) -> None:
    p = get_preset(preset_name)
    torch.manual_seed(0)
    m = SceneTokenizer(p.tokenizer)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    x = torch.randint(0, p.tokenizer.num_classes, (1, *p.tokenizer.grid_spec().shape))
    out = m(x)
    assert out.logits.shape == (1, p.tokenizer.num_classes, *p.tokenizer.grid_spec().shape)
    loss, parts = TokenizerLoss(p.tokenizer_recipe.loss, p.tokenizer.free_index)(out, x)
    assert torch.isfinite(loss)
    loss.backward()
    assert m.encoder.conv_in.weight.grad.abs().sum() > 0
    assert m.quantizer.codebook.weight.grad.abs().sum() > 0
    opt.step()


def test_tiny_preset_forward_backward():
    _one_step("tiny")


@pytest.mark.slow
def test_paper_preset_forward_backward_batch1():
    _one_step("paper")
