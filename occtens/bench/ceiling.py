"""``occtens bench ceiling``: a baseline's forecast, and the same forecast passed through a scene tokenizer.

What the tokenizer alone costs a predictor that moves exact labels: a world model generates its
frames through the same tokenizer, so ``ego-warp-cv`` through it is the fair reference for what
the model adds on top of warping the last frame, and the gap between the two ``ego-warp-cv`` rows
is the part of a world model's deficit that no world-model training can remove. The wrapped
predictor is :class:`occtens.eval.tokenized.ThroughTokenizer`, the one
``occtens eval forecast --predictor tokenized:ego-warp-cv --tokenizer RUN`` evaluates (with CIs);
this command prints both rows of one baseline in one run.

    occtens bench ceiling --data INDEX.json [--tokenizer weights/cpu] [--baseline ego-warp-cv] [--threads 2]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import torch

from occtens.eval.baselines import BASELINE_NAMES

__all__ = ["add_parser", "tokenizer_ceiling", "cmd_ceiling"]


def add_parser(bsub: argparse._SubParsersAction) -> None:
    """``occtens bench ceiling`` (registered by :func:`occtens.bench.register`)."""
    p = bsub.add_parser("ceiling", help="a baseline's forecast mIoU / IoU per step, exact and through a tokenizer",
                        description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="scene index (occtens index ...); its val split is evaluated")
    p.add_argument("--tokenizer", default="weights/cpu",
                   help="a tokenizer folder, or a world-model run (then its own tokenizer); default weights/cpu")
    p.add_argument("--baseline", default="ego-warp-cv", choices=BASELINE_NAMES)
    p.add_argument("--device", default="cpu", help="where the tokenizer runs: cpu, cuda, cuda:N")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.set_defaults(func=cmd_ceiling)


def tokenizer_ceiling(index: Any, baseline: str, tokenizer: str | Path,
                      device: str = "cpu") -> list[tuple[str, dict[str, Any]]]:
    """``[(name, forecast report), ...]`` of ``baseline`` on ``index``'s val split, exact and through the
    tokenizer at ``tokenizer`` (a folder or a world-model run: :func:`~occtens.eval.tokenized.make_tokenized`,
    which checks that the tokenizer's grid fits the index's)."""
    from occtens.eval.api import evaluate
    from occtens.eval.tokenized import PREFIX, make_tokenized

    through = make_tokenized(PREFIX + baseline, index.grid, tokenizer, device=device)
    return [(pred.name, evaluate(pred, index)["forecast"]) for pred in (through.inner, through)]


def cmd_ceiling(args: argparse.Namespace) -> int:
    from occtens.data.index import SceneIndex

    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    t = time.time()
    for name, rep in tokenizer_ceiling(SceneIndex.load(args.data), args.baseline, args.tokenizer, args.device):
        print(f"{name:28s} mIoU per step " + " / ".join(f"{x:.2f}" for x in rep["miou"])
              + "   IoU per step " + " / ".join(f"{x:.2f}" for x in rep["iou"]), flush=True)
    print(f"{time.time() - t:.0f} s")
    return 0
