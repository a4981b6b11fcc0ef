"""World-model training cost: median seconds per optimizer step (forward + backward + AdamW) at batch 1.

Random weights and tokens (the cost does not depend on them); the next-scale inputs come from a
random tokenizer of the same scales, as in training. Prints one line per setting, e.g.

    python benchmarks/bench_world.py --scales 1,3,7,13,25 --window 6 --layers 2 --dtype bf16
    python benchmarks/bench_world.py --preset paper --window 10 --dtype fp32

Several ``--window`` / ``--layers`` / ``--dtype`` values may be given (comma separated); every
combination is timed in one run, so ratios between them come from the same machine state.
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
from occtens.world.config import WorldRecipe
from occtens.world.model import TENSFormer, flatten_scales
from occtens.train.world_stage import world_loss


def _ints(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v]


def time_step(preset: str, scales: list[int] | None, window: int, layers: int | None, dtype: str, steps: int,
              warmup: int) -> tuple[float, int]:
    p = get_preset(preset, [f"tokenizer.scales={scales}"] if scales else None)
    tok = SceneTokenizer(p.tokenizer).eval()
    cfg = p.world
    if layers is not None:
        cfg = dataclasses.replace(cfg, temporal_layers=layers, spatial_layers=layers, generation_layers=layers)
    cfg = dataclasses.replace(cfg, context_frames=max(cfg.context_frames, window))
    model = TENSFormer(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    idx = [torch.randint(0, cfg.codebook_size, (window, s, s), generator=g) for s in cfg.scales]
    batch = {"occ": flatten_scales(idx)[None], "pose": torch.zeros(1, window, 3, dtype=torch.long),
             "pose_valid": torch.ones(1, window, dtype=torch.bool)}
    recipe = WorldRecipe(window=window)
    ac = torch.autocast("cpu", dtype=torch.bfloat16) if dtype == "bf16" else contextlib.nullcontext()
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        with torch.no_grad():
            nxt = tok.teacher_forcing_inputs(idx).reshape(1, window, -1, cfg.code_dim)
        with ac:
            loss, _ = world_loss(model(batch["occ"], batch["pose"], nxt), batch, cfg, recipe)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return statistics.median(times), cfg.tokens_per_frame


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--scales", default=None, help="tokenizer scales, e.g. 1,5,10,15,20,25 (default: the preset's)")
    ap.add_argument("--window", default="6", help="frames per training window (comma list)")
    ap.add_argument("--layers", default="", help="layers per stack (comma list; default: the preset's)")
    ap.add_argument("--dtype", default="fp32,bf16", help="fp32 and/or bf16 (comma list)")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    scales = _ints(a.scales) if a.scales else None
    layers = _ints(a.layers) or [None]
    print(f"preset {a.preset}, threads {torch.get_num_threads()}, batch 1, median of {a.steps} steps after {a.warmup}")
    for w, L, dt in itertools.product(_ints(a.window), layers, a.dtype.split(",")):
        s, N = time_step(a.preset, scales, w, L, dt, a.steps, a.warmup)
        print(f"scales {scales or 'preset'} N={N} window {w} layers {L or 'preset'} {dt}: {s:.3f} s/step "
              f"({w * N / s:.0f} tokens/s)", flush=True)


if __name__ == "__main__":
    main()
