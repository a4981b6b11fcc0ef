"""World-model training cost: median seconds per optimizer step (forward + backward + AdamW) at batch 1.

Random weights and tokens (the cost does not depend on them); the next-scale inputs come from a
random tokenizer of the same scales, as in training (:mod:`occtens.bench.train_step`). Prints one
line per setting, e.g.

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
import itertools

import torch

from occtens.bench.train_step import scale_override, time_step, world_config
from occtens.presets import get_preset
from occtens.tokenizer.scene import SceneTokenizer


def _ints(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v]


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
    tok = SceneTokenizer(get_preset(a.preset, scale_override(scales)).tokenizer).eval()
    print(f"preset {a.preset}, threads {torch.get_num_threads()}, batch 1, median of {a.steps} steps after {a.warmup}")
    for w, L, v, dt in itertools.product(_ints(a.window), layers, a.variants.split(","), a.dtype.split(",")):
        cfg = world_config(a.preset, scales, w, L, v)
        s = time_step(cfg, tok, w, dt, a.steps, a.warmup)
        N = cfg.tokens_per_frame
        print(f"scales {scales or 'preset'} N={N} window {w} layers {L or 'preset'} {v} {dt}: {s:.3f} s/step "
              f"({w * N / s:.0f} tokens/s)", flush=True)


if __name__ == "__main__":
    main()
