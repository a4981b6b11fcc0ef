"""``occtens bench latency``: the 6-frame forecast's latency, split into encoding, generation, decoding.

Random weights (the cost does not depend on them) at a preset's sizes; a batch of random
occupancy histories (``--history`` frames, default the preset's) is encoded by the scene
tokenizer, the world model generates ``--future`` frames, the tokenizer decodes them. Each stage
is the median over ``--repeats`` runs after ``--warmup`` (CUDA-synchronised on a GPU, see
:func:`occtens.eval.latency.time_stages`). In the same run it times the NTP variant (same sizes,
one token per step) and the generation loop without KV caches, and reports both as ratios to the
measured model: of the whole forecast (``ntp_ratio``, ``nocache_ratio``) and of the generation
alone (``*_generate_ratio``: the encoding and decoding are the same work in all three). NTP is
slow on a CPU: ``--ntp-frames N`` times N generated frames and scales the figure to ``--future``
frames (the output says so). GFLOP are counted by ``torch.utils.flop_counter`` over one forecast
(matmuls, attention, convolutions), not guessed, per stage and per operator, and for the uncached
generation loop too (``nocache_gflop_generate``: the no-cache ratio at equal rates).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import resource
import sys
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from occtens.eval.latency import time_stages
from occtens.precision import bf16_slow_warning, cpu_info, cpu_label
from occtens.presets import PRESET_NAMES, get_preset
from occtens.tokenizer.scene import SceneTokenizer
from occtens.world.config import VARIANTS, WorldConfig
from occtens.world.generate import generate
from occtens.world.model import TENSFormer, flatten_scales, unflatten_scales
from occtens.world.prior import WarpPrior

__all__ = ["add_parser", "ForecastSetup", "forecast_setup", "forecast_latency", "count_gflop", "attention_gflop",
           "cmd_latency"]


def add_parser(bsub: argparse._SubParsersAction) -> None:
    """``occtens bench latency`` (registered by :func:`occtens.bench.register`)."""
    p = bsub.add_parser("latency", help="6-frame forecast latency: encode / generate / decode, vs NTP and no KV cache",
                        description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=PRESET_NAMES, default="paper")
    p.add_argument("--variant", choices=VARIANTS, default="tens")
    p.add_argument("--no-pose", action="store_true", help="the variant without a pose token")
    p.add_argument("--dtype", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--history", type=int, default=None, help="history frames (default: the preset's)")
    p.add_argument("--future", type=int, default=None, help="generated frames (default: the preset's)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--ntp-frames", type=int, default=None, help="time NTP on this many frames and scale (default: all)")
    p.add_argument("--no-compare", action="store_true", help="skip the NTP and no-KV-cache comparisons")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one preset field, e.g. tokenizer.scales=[1,25] (repeatable; recorded in --json)")
    p.set_defaults(func=cmd_latency)


def _cpu_sdpa_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """FLOPs of torch's CPU flash-attention kernel, which flop_counter does not map (QK^T and PV)."""
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def count_gflop(fn: Any, x: Any, by_op: dict[str, float] | None = None) -> tuple[Any, float]:
    """Run ``fn(x)`` under torch's FLOP counter (with the CPU attention kernel mapped); (result, GFLOP).

    ``by_op``, when given, receives the GFLOP of each operator (``"aten.addmm"``, ``"aten.convolution"``, the
    attention kernel's name, ...): where a stage's work is, e.g. how much of a generation is attention, which
    does not shrink with the parameter count.
    """
    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa_flops}
    with FlopCounterMode(display=False, custom_mapping=mapping) as fc:
        y = fn(x)
    if by_op is not None:
        for op, flops in fc.get_flop_counts().get("Global", {}).items():
            by_op[str(op)] = by_op.get(str(op), 0.0) + flops / 1e9
    return y, fc.get_total_flops() / 1e9


def attention_gflop(by_op: dict[str, float]) -> float:
    """The attention operators' share of a :func:`count_gflop` ``by_op`` (any SDPA kernel: CPU flash, CUDA
    flash / efficient / cuDNN)."""
    return sum(v for k, v in by_op.items() if "scaled_dot_product" in k)


def _world(cfg: WorldConfig, variant: str, pose_token: bool, device: torch.device) -> TENSFormer:
    """A randomly initialised world model of ``cfg``'s sizes in ``variant``, for timing (without the pose
    token: :meth:`WorldConfig.without_pose`, so a preset with ego-motion priors loses them too)."""
    cfg = dataclasses.replace(cfg if pose_token else cfg.without_pose(), variant=variant)
    return TENSFormer(cfg).to(device).eval().requires_grad_(False)


def _stages(tok: SceneTokenizer, model: TENSFormer, B: int, H: int, F: int, use_cache: bool = True):
    """(encode, generate, decode) callables chained by time_stages."""
    cfg = model.cfg
    centre_bins = torch.tensor(cfg.motion_bins) // 2  # the history's pose bins; the prior reads them as motion 0

    def encode(labels_BHXYZ: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        idx = tok.encode(labels_BHXYZ.flatten(0, 1))
        occ = flatten_scales(idx).reshape(B, H, -1)
        return occ, centre_bins.to(occ.device).expand(B, H, 3).clone(), labels_BHXYZ[:, -1]

    def gen(x: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> torch.Tensor:
        prior_fn = None
        if cfg.reads_warp_prior:  # re-rendering and encoding the previous frame is part of such a model's generation
            prior_fn = WarpPrior(tok, x[2], lambda b: (b - centre_bins.numpy()) * 0.05)
        return generate(model, tok, x[0], x[1], F, use_cache=use_cache, prior_fn=prior_fn).occ_idx

    def decode(occ_BFL: torch.Tensor) -> torch.Tensor:
        idx = unflatten_scales(occ_BFL.flatten(0, 1), cfg.scales)
        return tok.decode_labels(tok.indices_to_fhat(idx))

    return [("encode", encode), ("generate", gen), ("decode", decode)]


@dataclasses.dataclass
class ForecastSetup:
    """What a timed forecast needs: the tokenizer, the world model, its stages and their input."""

    tok: SceneTokenizer
    model: TENSFormer
    stages: list
    inputs: torch.Tensor  # (B, H, X, Y, Z) uint8 random labels
    dtype: str
    device: torch.device
    batch: int
    history: int
    future: int

    def autocast(self) -> contextlib.AbstractContextManager:
        """bf16 autocast on the setup's device for ``dtype == "bf16"``, else nothing."""
        if self.dtype == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()


def forecast_setup(preset: str = "paper", variant: str = "tens", pose_token: bool = True, dtype: str = "fp32",
                   device: str = "cpu", batch: int = 1, history: int | None = None,
                   future: int | None = None, *, overrides: list[str] | None = None) -> ForecastSetup:
    """Random-weight tokenizer + world model at ``preset``'s sizes (with ``overrides``, ``KEY=VALUE``
    as ``--set`` takes them, e.g. another scale list) and a batch of random label histories."""
    dev = torch.device(device)
    p = get_preset(preset, overrides)
    torch.manual_seed(0)
    tok = SceneTokenizer(p.tokenizer).to(dev).eval().requires_grad_(False)
    model = _world(p.world, variant, pose_token, dev)  # a forecast past its context slides, as at inference
    H = history or p.world.history
    F = future or p.world.future
    grid = p.tokenizer.grid_spec()
    g = torch.Generator().manual_seed(1)
    labels = torch.randint(0, grid.num_classes, (batch, H, *grid.shape), generator=g, dtype=torch.uint8).to(dev)
    return ForecastSetup(tok, model, _stages(tok, model, batch, H, F), labels, dtype, dev, batch, H, F)


def forecast_latency(preset: str = "paper", variant: str = "tens", pose_token: bool = True, dtype: str = "fp32",
                     device: str = "cpu", batch: int = 1, history: int | None = None, future: int | None = None,
                     warmup: int = 2, repeats: int = 5, compare: bool = True,
                     ntp_frames: int | None = None, *, overrides: list[str] | None = None) -> dict[str, Any]:
    """Median seconds per stage of a ``future``-frame forecast (module docstring), as a dict; ``overrides``
    as :func:`forecast_setup` takes them, recorded with the scale list they give."""
    su = forecast_setup(preset, variant, pose_token, dtype, device, batch, history, future, overrides=overrides)
    tok, model, labels, dev, H, F = su.tok, su.model, su.inputs, su.device, su.history, su.future
    p = get_preset(preset, overrides)

    def timed(m: TENSFormer, frames: int, use_cache: bool = True, reps: int = repeats) -> dict[str, float]:
        with su.autocast():
            return time_stages(_stages(tok, m, batch, H, frames, use_cache), labels, warmup, reps, dev)["median_s"]

    med = timed(model, F)
    gflop: dict[str, float] = {}
    by_op: dict[str, dict[str, float]] = {}
    with su.autocast():
        x = labels
        for name, fn in su.stages:
            x, gflop[name] = count_gflop(fn, x, by_op.setdefault(name, {}))
            if name == "encode":
                encoded = x  # the generation's input, counted again below without the KV caches
    out: dict[str, Any] = {
        "preset": preset, "overrides": list(overrides or []), "scales": list(model.cfg.scales),
        "variant": variant + ("" if pose_token else "+no-pose"), "dtype": dtype,
        "threads": torch.get_num_threads(), "device": str(dev), "batch": batch, "history": H, "future": F,
        "encode_s": med["encode"], "generate_s": med["generate"], "decode_s": med["decode"], "total_s": med["total"],
        "tokens": F * model.cfg.tokens_per_frame * batch, "gflop": sum(gflop.values()),
        "gflop_per_stage": gflop, "gflop_by_op": by_op,
        "attention_gflop": {name: attention_gflop(ops) for name, ops in by_op.items()},
        "repeats": repeats, "warmup": warmup, **cpu_info(),
    }
    if compare:
        if variant != "ntp":
            ntp = _world(p.world, "ntp", pose_token, dev)
            nf = min(F, ntp_frames or F)
            m = timed(ntp, nf, reps=max(1, min(repeats, 2)))
            scale = F / nf
            out["ntp_total_s"] = m["encode"] + scale * m["generate"] + scale * m["decode"]
            out["ntp_frames_timed"] = nf
            out["ntp_ratio"] = out["ntp_total_s"] / out["total_s"]
            out["ntp_generate_s"] = scale * m["generate"]  # the generation loops alone, without the shared tokenizer
            out["ntp_generate_ratio"] = out["ntp_generate_s"] / out["generate_s"]
        m = timed(model, F, use_cache=False, reps=max(1, min(repeats, 3)))
        out["nocache_total_s"] = m["total"]
        out["nocache_ratio"] = m["total"] / out["total_s"]
        out["nocache_generate_s"] = m["generate"]
        out["nocache_generate_ratio"] = m["generate"] / out["generate_s"]
        with su.autocast():  # the uncached loop's work: what the no-cache ratio could be at equal rates
            nocache_ops: dict[str, float] = {}
            uncached_gen = _stages(tok, model, batch, H, F, use_cache=False)[1][1]
            _, out["nocache_gflop_generate"] = count_gflop(uncached_gen, encoded, nocache_ops)
        out["nocache_attention_gflop_generate"] = attention_gflop(nocache_ops)
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def cmd_latency(args: argparse.Namespace) -> int:
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    if args.batch < 1 or args.repeats < 1 or args.warmup < 0:
        raise ValueError("--batch and --repeats must be >= 1, --warmup >= 0")
    slow = bf16_slow_warning(args.device, "--dtype bf16") if args.dtype == "bf16" else None
    if slow:
        print(f"warning: {slow}; the figures below measure that fallback", file=sys.stderr, flush=True)
    r = forecast_latency(args.preset, args.variant, not args.no_pose, args.dtype, args.device, args.batch,
                         args.history, args.future, args.warmup, args.repeats, not args.no_compare, args.ntp_frames,
                         overrides=args.overrides)
    if args.json:
        print(json.dumps(r))
        return 0
    sets = "".join(f" --set {o}" for o in r["overrides"])
    print(f"{r['preset']}{sets} {r['variant']} {r['dtype']} on {r['device']} ({r['threads']} threads), batch {r['batch']}: "
          f"{r['future']}-frame forecast from {r['history']} frames, median of {r['repeats']} after {r['warmup']}; "
          f"{cpu_label(r)}")
    print(f"  encode {r['encode_s']:.3f} s  generate {r['generate_s']:.3f} s  decode {r['decode_s']:.3f} s  "
          f"total {r['total_s']:.3f} s  ({r['tokens']} tokens, {r['gflop']:.1f} GFLOP, "
          f"{r['gflop'] / r['total_s']:.1f} GFLOP/s, peak RSS {r['peak_rss_mib']:.0f} MiB)")
    gen, att = r["gflop_per_stage"]["generate"], r["attention_gflop"]["generate"]
    print(f"  generation {gen:.1f} GFLOP, of which attention {att:.1f} ({100 * att / max(gen, 1e-12):.0f} %)")
    if "ntp_total_s" in r:
        scaled = "" if r["ntp_frames_timed"] == r["future"] else f" (timed on {r['ntp_frames_timed']} frames, scaled)"
        print(f"  NTP {r['ntp_total_s']:.3f} s = {r['ntp_ratio']:.1f}x{scaled}; "
              f"its generation {r['ntp_generate_s']:.3f} s = {r['ntp_generate_ratio']:.1f}x")
    if "nocache_total_s" in r:
        print(f"  without KV cache {r['nocache_total_s']:.3f} s = {r['nocache_ratio']:.1f}x; "
              f"its generation {r['nocache_generate_s']:.3f} s = {r['nocache_generate_ratio']:.1f}x "
              f"({r['nocache_gflop_generate']:.4g} GFLOP against {r['gflop_per_stage']['generate']:.4g})")
    sys.stdout.flush()
    return 0
