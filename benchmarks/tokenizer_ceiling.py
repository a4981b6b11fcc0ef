"""A baseline's forecast passed through a scene tokenizer (decode(encode(frame)) per future frame).

What the tokenizer alone costs a predictor that moves exact labels: a world model generates its
frames through the same tokenizer, so ``ego-warp-cv`` through it is the fair reference for what
the model adds on top of warping the last frame, and the gap between the two ``ego-warp-cv`` rows
is the part of a world model's deficit that no world-model training can remove.

    python benchmarks/tokenizer_ceiling.py --data INDEX.json [--tokenizer weights/cpu/tokenizer]
        [--baseline ego-warp-cv] [--threads 2]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout without `pip install -e .`

from occtens.data.index import SceneIndex  # noqa: E402
from occtens.eval.api import evaluate  # noqa: E402
from occtens.eval.baselines import BASELINES  # noqa: E402
from occtens.tokenizer import load_tokenizer  # noqa: E402


class ThroughTokenizer:
    """Wraps a predictor: its ``occ`` (B, F, X, Y, Z) replaced by decode(encode(occ)), all else kept."""

    def __init__(self, inner, tokenizer) -> None:
        self.inner, self.tok = inner, tokenizer
        self.name = f"{inner.name}+tokenizer"
        if hasattr(inner, "poses"):
            self.poses = inner.poses

    @torch.no_grad()
    def predict(self, batch):
        out = dict(self.inner.predict(batch))
        occ = out["occ"]
        flat = occ.reshape(-1, *occ.shape[2:])
        rec = self.tok.decode_labels(self.tok.indices_to_fhat(self.tok.encode(flat)))
        out["occ"] = rec.reshape(occ.shape).to(occ.dtype)
        return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="scene index (occtens index ...)")
    ap.add_argument("--tokenizer", default=str(REPO / "weights" / "cpu" / "tokenizer"))
    ap.add_argument("--baseline", default="ego-warp-cv", choices=sorted(BASELINES))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    index = SceneIndex.load(args.data)
    tok = load_tokenizer(args.tokenizer).eval()
    t = time.time()
    base = BASELINES[args.baseline](index.grid)
    for pred in (base, ThroughTokenizer(base, tok)):
        rep = evaluate(pred, index, ("forecast",))["forecast"]
        print(f"{pred.name:28s} mIoU per step " + " / ".join(f"{x:.2f}" for x in rep["miou"])
              + "   IoU per step " + " / ".join(f"{x:.2f}" for x in rep["iou"]))
    print(f"{time.time() - t:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
