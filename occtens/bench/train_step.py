"""One world-model training step at a config's sizes, timed (``benchmarks/bench_world.py``).

Random weights and tokens (the cost does not depend on them); the next-scale inputs come from a
random tokenizer of the same scales, as in training. A model with ego-motion priors gets random
warp-prior tokens and previous poses, as its training batches do, so the timed step runs every
input its model reads.
"""

from __future__ import annotations

import contextlib
import dataclasses

import torch

from occtens.eval.latency import time_call
from occtens.presets import get_preset
from occtens.tokenizer.scene import SceneTokenizer
from occtens.train.world_stage import teacher_forced_logits, world_loss
from occtens.world.config import VARIANTS, WorldConfig, WorldRecipe
from occtens.world.model import TENSFormer, WorldBatch

__all__ = ["scale_override", "world_config", "random_batch", "time_step"]


def scale_override(scales: list[int] | None) -> list[str]:
    """The ``--set`` override that gives a preset's tokenizer (and so its world model) ``scales``."""
    return [f"tokenizer.scales={scales}"] if scales else []


def world_config(preset: str, scales: list[int] | None = None, window: int = 6, layers: int | None = None,
                 variant: str = "tens", overrides: list[str] | None = None) -> WorldConfig:
    """The world config a timed step trains: ``preset`` (with ``overrides``, ``key=value``) at
    ``scales`` / ``layers`` per stack, in ``variant`` (an ablation name, ``no-pose`` included)."""
    cfg = get_preset(preset, scale_override(scales) + list(overrides or [])).world
    if layers is not None:
        cfg = dataclasses.replace(cfg, temporal_layers=layers, spatial_layers=layers, generation_layers=layers)
    if variant == "no-pose":
        cfg = cfg.without_pose()
    elif variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r} (known: {', '.join(VARIANTS)}, no-pose)")
    else:
        cfg = dataclasses.replace(cfg, variant=variant)
    cfg = dataclasses.replace(cfg, context_frames=max(cfg.context_frames, window))
    cfg.validate()
    return cfg


def random_batch(cfg: WorldConfig, window: int, seed: int = 0) -> WorldBatch:
    """One training batch (batch 1) of random tokens with every input ``cfg``'s model reads."""
    g = torch.Generator().manual_seed(seed)
    T, L, K = window, cfg.occ_tokens_per_frame, cfg.pose_lags
    pose = torch.stack([torch.randint(0, v, (1, T), generator=g) for v in cfg.motion_bins], -1)  # (1, T, 3)
    occ = torch.randint(0, cfg.codebook_size, (1, T, L), generator=g)
    prior = torch.randint(0, cfg.codebook_size, (1, T, L), generator=g) if cfg.reads_warp_prior else None
    lags = torch.stack([pose.roll(k, dims=1) for k in range(1, K + 1)], dim=2) if K > 1 else None  # (1, T, K, 3)
    return WorldBatch(occ=occ, pose=pose, pose_valid=torch.ones(1, T, dtype=torch.bool), prior=prior,
                      prev_pose=pose.roll(1, dims=1), pose_lags=lags)


def time_step(cfg: WorldConfig, tok: SceneTokenizer, window: int, dtype: str, steps: int,
              warmup: int) -> float:
    """Median seconds of a training step (forward, loss, backward, AdamW) of ``cfg`` on a random window
    (the frozen ``tok`` gives the next-scale inputs, as in training): :func:`occtens.eval.latency.time_call`
    with autograd on, ``steps`` timed after ``warmup``."""
    model = TENSFormer(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch = random_batch(cfg, window)
    recipe = WorldRecipe(window=window)

    def step() -> None:
        ac = torch.autocast("cpu", dtype=torch.bfloat16) if dtype == "bf16" else contextlib.nullcontext()
        with ac:
            loss, _ = world_loss(teacher_forced_logits(model, tok, cfg, batch), batch, cfg, recipe)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    return time_call(step, steps, warmup=warmup, grad=True)
