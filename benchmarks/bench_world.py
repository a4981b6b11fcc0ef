"""World-model training cost: median seconds per optimizer step (forward + backward + AdamW) at batch 1.

Random weights and tokens (the cost does not depend on them); the next-scale inputs come from a
random tokenizer of the same scales, as in training. Prints one line per setting, e.g.

    python benchmarks/bench_world.py --scales 1,3,7,13,25 --window 6 --layers 2 --dtype bf16
    python benchmarks/bench_world.py --preset paper --window 10 --dtype fp32

Several ``--window`` / ``--layers`` / ``--dtype`` / ``--variants`` values may be given (comma
separated); every combination is timed in one run, so ratios between them come from the same
machine state. ``--variants`` takes the ablations (``tens``, ``ntp``, ``nondecomposed``,
``no-pose``: :meth:`WorldConfig.without_pose`, which drops the ego-motion priors with the pose token);
a model with priors gets random warp-prior tokens and previous poses, as its training batches do.

    python benchmarks/bench_world.py --scales 1,5,10,15,20,25 --dtype fp32 --variants tens,nondecomposed,no-pose
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import statistics
import time

import torch

from occtens.presets import get_preset
from occtens.tokenizer.scene import SceneTokenizer
from occtens.world.config import VARIANTS, WorldConfig, WorldRecipe
from occtens.world.model import TENSFormer
from occtens.train.world_stage import teacher_forced_logits, world_loss


def _ints(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v]


def _scale_override(scales: list[int] | None) -> list[str]:
    return [f"tokenizer.scales={scales}"] if scales else []


def world_config(preset: str, scales: list[int] | None = None, window: int = 6, layers: int | None = None,
                 variant: str = "tens", overrides: list[str] | None = None) -> WorldConfig:
    """The world config a timed step trains: ``preset`` (with ``overrides``, ``key=value``) at
    ``scales`` / ``layers`` per stack, in ``variant`` (an ablation name, ``no-pose`` included)."""
    cfg = get_preset(preset, _scale_override(scales) + list(overrides or [])).world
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


def random_batch(cfg: WorldConfig, window: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """One training batch (batch 1) of random tokens with every input ``cfg``'s model reads."""
    g = torch.Generator().manual_seed(seed)
    T, L, K = window, cfg.occ_tokens_per_frame, cfg.motion_prior_order
    pose = torch.stack([torch.randint(0, v, (1, T), generator=g) for v in cfg.motion_bins], -1)  # (1, T, 3)
    batch = {"occ": torch.randint(0, cfg.codebook_size, (1, T, L), generator=g), "pose": pose,
             "pose_valid": torch.ones(1, T, dtype=torch.bool), "prev_pose": pose.roll(1, dims=1)}
    if cfg.warp_prior:
        batch["prior"] = torch.randint(0, cfg.codebook_size, (1, T, L), generator=g)
    if K > 1:
        batch["pose_lags"] = torch.stack([pose.roll(k, dims=1) for k in range(1, K + 1)], dim=2)  # (1, T, K, 3)
    return batch


def time_step(cfg: WorldConfig, tok: SceneTokenizer, window: int, dtype: str, steps: int,
              warmup: int) -> float:
    """Median seconds of a training step of ``cfg`` on a random window (the frozen ``tok`` gives
    the next-scale inputs, as in training)."""
    model = TENSFormer(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch = random_batch(cfg, window)
    recipe = WorldRecipe(window=window)
    ac = torch.autocast("cpu", dtype=torch.bfloat16) if dtype == "bf16" else contextlib.nullcontext()
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        with ac:
            loss, _ = world_loss(teacher_forced_logits(model, tok, cfg, batch), batch, cfg, recipe)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--scales", default=None, help="tokenizer scales, e.g. 1,5,10,15,20,25 (default: the preset's)")
    ap.add_argument("--window", default="6", help="frames per training window (comma list)")
    ap.add_argument("--layers", default="", help="layers per stack (comma list; default: the preset's)")
    ap.add_argument("--dtype", default="fp32,bf16", help="fp32 and/or bf16 (comma list)")
    ap.add_argument("--variants", default="tens", help="tens, ntp, nondecomposed, no-pose (comma list)")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    scales = _ints(a.scales) if a.scales else None
    layers = _ints(a.layers) or [None]
    tok = SceneTokenizer(get_preset(a.preset, _scale_override(scales)).tokenizer).eval()
    print(f"preset {a.preset}, threads {torch.get_num_threads()}, batch 1, median of {a.steps} steps after {a.warmup}")
    for w, L, v, dt in itertools.product(_ints(a.window), layers, a.variants.split(","), a.dtype.split(",")):
        cfg = world_config(a.preset, scales, w, L, v)
        s = time_step(cfg, tok, w, dt, a.steps, a.warmup)
        N = cfg.tokens_per_frame
        print(f"scales {scales or 'preset'} N={N} window {w} layers {L or 'preset'} {v} {dt}: {s:.3f} s/step "
              f"({w * N / s:.0f} tokens/s)", flush=True)


if __name__ == "__main__":
    main()
