"""Old path vs new path, in one run, for each speed change of the forecast (prints both and the ratio).

At a preset's sizes with random weights, old and new run alternately, median wall and CPU time of ``--repeats``
after one warm-up (:func:`occtens.eval.latency.compare_calls`):

- ``decode``: ``decode_labels`` of ``--frames`` frames: the NCHW decoder and full-logits argmax it
  replaced (reference below) against the channels-last decoder with blocked SiLU / head / argmax;
- ``encode``: ``encode`` of 4 history frames (float32 under any autocast, so timed once): the
  NCHW encoder it replaced at ``patch = 1`` (the embedded input copied to NCHW before the first
  conv; reference below) against the channels-last encoder; also prints how many codes agree;
- ``generate``: the 6-frame generation loop under bf16 autocast with float32 KV caches (the old
  choice: bf16 keys and values stored as float32, the cached prefix cast back at every step)
  against bf16 caches; fp32 is timed too (no change there: the caches were already its dtype).

    python benchmarks/bench_speed_paths.py --preset paper --threads 1 [--only encode,decode,generate]
"""

from __future__ import annotations

import argparse
import sys
from unittest import mock

import torch
import torch.nn.functional as F

from occtens.bench import forecast_setup
from occtens.eval.latency import compare_calls
from occtens.tokenizer.scene import SceneTokenizer, _from_voxel_order
from occtens.world import generate as gen_mod


@torch.no_grad()
def old_decode_labels(tok: SceneTokenizer, f_hat_BCSS: torch.Tensor) -> torch.Tensor:
    """The replaced path: NCHW decoder, SiLU + permute copy, (N, classes) logits at once, argmax."""
    h = tok.decoder(f_hat_BCSS)
    feats = F.silu(h).permute(0, 2, 3, 1).reshape(-1, tok.cfg.head_dim)
    pred = F.linear(feats, tok.head.weight, tok.head.bias).argmax(dim=1).to(torch.uint8)
    return _from_voxel_order(pred, f_hat_BCSS.shape[0], tok.grid.shape, tok.cfg.patch)


@torch.no_grad()
def old_encode(tok: SceneTokenizer, labels_BXYZ: torch.Tensor) -> list[torch.Tensor]:
    """The replaced path (``patch = 1``): the embedded labels copied to a contiguous NCHW tensor, so
    every conv of the encoder ran NCHW with oneDNN's reorders around it."""
    B, X, Y, Z = labels_BXYZ.shape
    x = tok.class_embed(labels_BXYZ.long()).reshape(B, X, Y, -1).permute(0, 3, 1, 2).contiguous()
    with torch.autocast(device_type=x.device.type, enabled=False):
        return tok.quantizer.encode(tok.encoder(x))


def _row(name: str, t: dict[str, tuple[float, float]]) -> None:
    print(f"{name:26s} " + "  ".join(f"{k} old {o:7.3f} s new {n:7.3f} s = {o / n:4.2f}x" for k, (o, n) in t.items()))
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=6, help="frames decoded at once (the forecast's)")
    ap.add_argument("--only", default="encode,decode,generate")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    only = set(args.only.split(","))
    print(f"{args.preset}, {torch.get_num_threads()} thread(s), median of {args.repeats}")
    for dtype in ("fp32", "bf16"):
        su = forecast_setup(args.preset, dtype=dtype)
        tok = su.tok
        if "encode" in only and dtype == "fp32":
            if tok.cfg.patch != 1:
                print("encode: the preset folds patches (its encoder was channels-last before): nothing to compare")
            else:
                labels = su.inputs[0]  # (H, X, Y, Z): the history frames (random labels)
                a, b = old_encode(tok, labels), tok.encode(labels)
                same = sum(int((x == y).sum()) for x, y in zip(a, b)) / sum(x.numel() for x in a)
                _row(f"encode {labels.shape[0]} frames", compare_calls(lambda: old_encode(tok, labels),
                                                                  lambda: tok.encode(labels), args.repeats))
                print(f"  codes equal: {100 * same:.4f} %")
        with su.autocast():
            if "decode" in only:
                g = torch.Generator().manual_seed(0)
                idx = [torch.randint(0, tok.codebook_size, (args.frames, s, s), generator=g) for s in tok.scales]
                f_hat = tok.indices_to_fhat(idx)
                a, b = old_decode_labels(tok, f_hat), tok.decode_labels(f_hat)
                agree = (a == b).float().mean().item()
                _row(f"decode {args.frames} frames {dtype}",
                     compare_calls(lambda: old_decode_labels(tok, f_hat), lambda: tok.decode_labels(f_hat), args.repeats))
                print(f"  labels equal on {100 * agree:.4f} % of voxels")
            if "generate" in only and dtype == "bf16":
                occ = su.stages[0][1](su.inputs)

                def old_generate():
                    with mock.patch.object(gen_mod, "_cache_dtype", lambda model, device: torch.float32):
                        return su.stages[1][1](occ)

                _row("generate, bf16 autocast", compare_calls(old_generate, lambda: su.stages[1][1](occ), args.repeats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
