"""TrainConfig validation and the global / per-rank batch rule."""

from __future__ import annotations

import pytest

from occtens.config import ConfigError, apply_overrides, from_dict, to_dict
from occtens.train.config import TrainConfig


def test_round_trip_and_overrides():
    cfg = TrainConfig()
    cfg.validate()
    assert from_dict(TrainConfig, to_dict(cfg)) == cfg
    c2 = apply_overrides(cfg, ["precision=bf16", "betas=[0.8, 0.99]", "max_minutes=2.5", "grad_clip=null"])
    assert c2.precision == "bf16" and c2.betas == (0.8, 0.99) and c2.max_minutes == 2.5 and c2.grad_clip is None


@pytest.mark.parametrize(
    "override, field",
    [
        ("batch_size=0", "batch_size"),
        ("grad_accum=0", "grad_accum"),
        ("grad_accum=3", "grad_accum 3 does not divide batch_size 8"),
        ("lr=0", "lr"),
        ("warmup_steps=-1", "warmup_steps"),
        ("betas=[0.9, 1.0]", "betas"),
        ("precision=fp8", "precision"),
        ("max_minutes=0", "max_minutes"),
        ("ckpt_every=0", "ckpt_every"),
        ("num_workers=-1", "num_workers"),
        ("device=tpu", "device"),
    ],
)
def test_bad_fields_are_named(override, field):
    base = TrainConfig(max_steps=10, warmup_steps=2)
    with pytest.raises(ConfigError, match=field):
        apply_overrides(base, [override])


def test_micro_batch_divides_the_global_batch():
    cfg = TrainConfig(batch_size=8)
    assert cfg.micro_batch(1) == 8 and cfg.micro_batch(2) == 4 and cfg.micro_batch(8) == 1
    with pytest.raises(ValueError, match="not divisible by world size 3 x grad_accum 1 = 3"):
        cfg.micro_batch(3)
    acc = TrainConfig(batch_size=12, grad_accum=3)
    acc.validate()
    assert acc.micro_batch(1) == 4 and acc.micro_batch(2) == 2 and acc.micro_batch(4) == 1
    with pytest.raises(ValueError, match="world size 8 x grad_accum 3 = 24; choose a batch_size that is a multiple of 24"):
        acc.micro_batch(8)
