"""Presets (docs/architecture.md: Presets): plain functions returning typed configs, with an override layer on top.

- :func:`paper`: the paper's sizes (grid 200 x 200 x 16, down x8, V 4096, C 128, scales
  1, 5, 10, 15, 20, 25; TENSFormer width 128, 4 heads, 4 + 4 + 4 layers, H 4, F 6).
- :func:`cpu`: the demo preset, small enough to train the tokenizer from scratch in minutes on two
  CPU cores on the synthetic world (4 x 4 column patches folded into channels, convs only at
  50 x 50 and 25 x 25, 4096 codes of 32 dims, batch 1).
- :func:`shipped`: the configuration of the shipped model (``weights/cpu``): ``cpu`` with the
  long tokenizer of ``configs/cpu_long.yaml`` and the world model's 1200 steps.
- :func:`tiny`: for tests: a 32 x 32 x 4 grid whose forward/backward runs in milliseconds.

Only ``cpu`` and what derives from it have ``world.ego_priors`` (:class:`EgoPriors`, none of it in
the paper); ``paper`` is the paper's model.

Each returns a :class:`Preset` bundling the scene tokenizer (network), its training recipe, the
motion tokenizer, the tokenizer-stage :class:`TrainConfig` and the world model's sizes. Overrides
go through :func:`occtens.config.apply_overrides` on the whole bundle, e.g.
``get_preset("cpu", ["tokenizer.codebook_size=1024", "tokenizer_recipe.loss.lovasz_select=hardest",
"tokenizer_train.max_steps=50"])``.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from occtens.config import apply_overrides, load_yaml_overrides
from occtens.tokenizer.config import MotionTokenizerConfig, TokenizerConfig, TokenizerLossConfig, TokenizerRecipe
from occtens.train.config import TrainConfig
from occtens.world.config import EgoPriors, WorldConfig, WorldRecipe

__all__ = ["Preset", "paper", "cpu", "shipped", "tiny", "PRESET_NAMES", "get_preset", "CPU_EGO_PRIORS"]

# every ego prior (not in the paper; each one's why: EgoPriors), the order-2 pose autoregression and
# the exact-keep decoding included
CPU_EGO_PRIORS = EgoPriors(guidance_residual=True, tie_embeddings=True, warp_prior=True, motion_prior=True,
                           pose_head="gaussian", motion_prior_order=2, keep_exact=True)


@dataclass
class Preset:
    """Everything one named setting fixes. ``name`` records where it came from."""

    name: str
    tokenizer: TokenizerConfig
    tokenizer_recipe: TokenizerRecipe  # how the tokenizer stage trains it (not saved in config.json)
    motion: MotionTokenizerConfig
    tokenizer_train: TrainConfig
    world: WorldConfig = field(default_factory=WorldConfig)
    world_recipe: WorldRecipe = field(default_factory=WorldRecipe)
    world_train: TrainConfig = field(default_factory=TrainConfig)

    def consistent(self) -> "Preset":
        """This preset with the world model's vocabulary taken from its own tokenizers' configs."""
        self.world = self.world.for_tokenizers(self.tokenizer, self.motion.num_bins)
        return self

    def validate(self) -> None:
        self.tokenizer.validate()
        self.tokenizer_recipe.validate()
        self.tokenizer_recipe.check_fits(self.tokenizer)
        self.motion.validate()
        self.tokenizer_train.validate()
        self.world.validate()
        self.world_recipe.validate()
        self.world_train.validate()


def paper() -> Preset:
    """The paper's sizes. The tokenizer-stage schedule is a GPU one (OccWorld-like: lr 1e-3, long run)."""
    return Preset(
        name="paper",
        tokenizer=TokenizerConfig(
            grid="occ3d-nuscenes",
            embed_dim=8,
            channels=(64, 128, 256, 256),
            num_res_blocks=1,
            downsample=8,
            head_dim=16,
            code_dim=128,
            codebook_size=4096,
            scales=(1, 5, 10, 15, 20, 25),
            phi_count=4,
            phi_ratio=0.5,
            beta=0.25,
        ),
        tokenizer_recipe=TokenizerRecipe(
            loss=TokenizerLossConfig(ce=10.0, lovasz=1.0, geo_scal=0.3, sem_scal=0.5, vq=1.0),
        ),
        motion=MotionTokenizerConfig(num_bins=(128, 64, 128)),
        tokenizer_train=TrainConfig(
            batch_size=8, lr=1e-3, min_lr_ratio=0.01, weight_decay=0.01, warmup_steps=1000, max_steps=100_000,
            precision="bf16", ckpt_every=2000, log_every=50, val_every=5000, val_batches=200, num_workers=4,
        ),
        world=WorldConfig(width=128, heads=4, temporal_layers=4, spatial_layers=4, generation_layers=4, history=4,
                          future=6, context_frames=10),
        world_recipe=WorldRecipe(window=10),
        world_train=TrainConfig(
            batch_size=8, lr=4e-4, min_lr_ratio=0.01, weight_decay=0.05, warmup_steps=1000, max_steps=100_000,
            precision="bf16", ckpt_every=2000, log_every=50, val_every=5000, val_batches=200, num_workers=4,
        ),
    ).consistent()


def cpu() -> Preset:
    """The CPU demo: full 200 x 200 x 16 grid, no conv at full resolution, 4096 codes, five scales up to 25.

    On two cores most of a training step is per-voxel work (embedding, class head, loss over 640k
    voxels x 18 classes), not the convs. So the tokenizer folds 4 x 4 columns into channels on the
    way in and out (``patch``: its convs run at 50 x 50 and 25 x 25, 128 wide), trains at batch 1
    (twice the optimizer steps per minute of batch 2), and keeps the paper's 4096 codes, which cost
    the tokenizer almost nothing. The latent keeps all 625 positions; the coarse scales are few and
    small, which keeps the world model's sequence short (1 + 1 + 9 + 49 + 169 + 625 tokens per
    frame). The recipe restarts dead codes every 100 steps (with 4096 codes and 853 picks per step,
    a shorter window would restart codes that are merely rare), shows each frame under one of the
    8 BEV symmetries (the small training sets otherwise let the tokenizer memorise their worlds),
    and slides the decoder's input from the encoder's F to f_hat over the first 400 steps
    (``quantizer_warmup``, see :class:`TokenizerRecipe`).

    The world model is the paper's width (128, 4 heads) with 2 + 2 + 2 layers, trained on windows
    of 6 frames (4 history + 2 future; stack 1's context is 6 frames and slides at inference), in
    float32: on two cores a step costs roughly as much as the attention over the window's tokens,
    whose CPU backward runs no faster in bf16 than in fp32 (step costs in docs/experiments.md).
    Three hours buy so few steps that it has every ego prior (:data:`CPU_EGO_PRIORS`: a copy of the
    previous frame, re-rendered from the new pose, the pose at constant velocity or its fitted
    autoregression, an ordinal pose head; why each: :class:`EgoPriors`, docs/experiments.md).
    """
    return Preset(
        name="cpu",
        tokenizer=TokenizerConfig(
            grid="occ3d-nuscenes",
            embed_dim=4,
            patch=4,
            channels=(128, 128),
            num_res_blocks=1,
            stem_kernel=1,
            downsample=8,
            head_dim=8,
            code_dim=32,
            codebook_size=4096,
            scales=(1, 3, 7, 13, 25),
            phi_count=2,
            phi_ratio=0.5,
            beta=0.25,
        ),
        tokenizer_recipe=TokenizerRecipe(loss=TokenizerLossConfig(lovasz_voxels=65536), restart_every=100,
                                         restart_bank_size=4096, quantizer_warmup=400, augment=True),
        motion=MotionTokenizerConfig(num_bins=(128, 64, 128)),
        tokenizer_train=TrainConfig(
            batch_size=1, lr=3e-3, min_lr_ratio=0.05, weight_decay=0.0, warmup_steps=100, max_steps=1600,
            max_minutes=15.0, precision="fp32", ckpt_every=500, log_every=20, val_every=800, val_batches=16,
            num_workers=1,
        ),
        world=WorldConfig(width=128, heads=4, temporal_layers=2, spatial_layers=2, generation_layers=2, history=4,
                          future=6, context_frames=6, ego_priors=CPU_EGO_PRIORS),
        world_recipe=WorldRecipe(window=6),
        world_train=TrainConfig(
            batch_size=1, lr=1e-3, min_lr_ratio=0.05, weight_decay=0.01, warmup_steps=100, max_steps=3000,
            max_minutes=175.0, precision="fp32", ckpt_every=250, log_every=20, val_every=500, val_batches=16,
            num_workers=0,
        ),
    ).consistent()


def shipped() -> Preset:
    """The shipped model's configuration (``weights/cpu``; its MANIFEST.json records the commands):
    the ``cpu`` preset with ``configs/cpu_long.yaml``'s tokenizer (the paper's six scales, a
    512-wide hidden layer before the decoder's last conv, the hardest-voxel Lovasz subset, 15000
    steps) and a world model trained 1200 steps. The shipped runs reached those steps over several
    ``--resume`` invocations, each under its own ``--max-minutes``; the time caps here are the
    recipes' own, which stop a run but do not change the schedule (stretched over ``max_steps``).
    ``tests/world/test_world_presets.py`` checks it against the shipped files."""
    p = cpu()
    p.name = "shipped"
    p.tokenizer = dataclasses.replace(p.tokenizer, scales=(1, 5, 10, 15, 20, 25), out_hidden=512)
    loss = dataclasses.replace(p.tokenizer_recipe.loss, lovasz_select="hardest")
    p.tokenizer_recipe = dataclasses.replace(p.tokenizer_recipe, loss=loss)
    p.tokenizer_train = dataclasses.replace(p.tokenizer_train, max_steps=15000, max_minutes=155.0)
    p.world_train = dataclasses.replace(p.world_train, max_steps=1200)
    return p.consistent()


def tiny() -> Preset:
    """For tests: a 32 x 32 x 4 grid (Occ3D-nuScenes classes), latent 4 x 4, scales 1, 2, 4."""
    return Preset(
        name="tiny",
        tokenizer=TokenizerConfig(
            grid="occ3d-nuscenes",
            grid_shape=(32, 32, 4),
            embed_dim=2,
            channels=(8, 8, 16, 16),
            num_res_blocks=1,
            downsample=8,
            head_dim=4,
            code_dim=16,
            codebook_size=64,
            scales=(1, 2, 4),
            phi_count=2,
        ),
        tokenizer_recipe=TokenizerRecipe(restart_bank_size=256),
        motion=MotionTokenizerConfig(num_bins=(8, 4, 4)),
        tokenizer_train=TrainConfig(
            batch_size=2, lr=1e-3, warmup_steps=1, max_steps=4, ckpt_every=2, log_every=1, val_every=2,
            val_batches=1, num_workers=0, device="cpu",
        ),
        world=WorldConfig(width=32, heads=2, temporal_layers=1, spatial_layers=1, generation_layers=1, history=2,
                          future=2, context_frames=4),
        world_recipe=WorldRecipe(window=4),
        world_train=TrainConfig(
            batch_size=2, lr=1e-3, warmup_steps=1, max_steps=4, ckpt_every=2, log_every=1, val_every=2,
            val_batches=1, num_workers=0, device="cpu",
        ),
    ).consistent()


SCALE_LISTS: dict[int, tuple[int, ...]] = {
    2: (1, 25),
    4: (1, 7, 15, 25),
    6: (1, 5, 10, 15, 20, 25),  # the paper's
    8: (1, 4, 7, 10, 14, 18, 21, 25),
}


def cpu_scales(n: int) -> Preset:
    """The ``cpu`` preset with ``n`` tokenizer scales up to 25: the scale-count ablation
    (docs/architecture.md: Baselines and ablations)."""
    p = cpu()
    p.tokenizer = dataclasses.replace(p.tokenizer, scales=SCALE_LISTS[n])
    p.name = f"cpu-scales{n}"
    return p.consistent()


_PRESETS: dict[str, Callable[[], Preset]] = {
    "paper": paper, "cpu": cpu, "shipped": shipped, "tiny": tiny,
    **{f"cpu-scales{n}": functools.partial(cpu_scales, n) for n in SCALE_LISTS},
}
PRESET_NAMES = tuple(_PRESETS)


def get_preset(name: str, overrides: list[str] | dict[str, Any] | None = None,
               config_file: str | Path | None = None) -> Preset:
    """Preset ``name`` with a YAML file of overrides (if any) and then ``key=value`` overrides applied."""
    try:
        preset = _PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known: {list(PRESET_NAMES)}") from None
    if config_file is not None:
        preset = apply_overrides(preset, load_yaml_overrides(config_file))
    preset = apply_overrides(preset, overrides).consistent()
    preset.validate()
    return preset
