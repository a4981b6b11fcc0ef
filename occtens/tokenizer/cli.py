"""``occtens tokenize``: cache a split's multi-scale token maps (and motion tokens) for the world model."""

from __future__ import annotations

import argparse
import sys


DEFAULT_MOTION_BINS = (128, 64, 128)


def register(sub: argparse._SubParsersAction) -> None:
    """Add this area's subcommands to the ``occtens`` parser."""
    p = sub.add_parser("tokenize", help="tokenize a split with a trained scene tokenizer (token cache for the world model)")
    p.add_argument("--checkpoint", required=True, help="tokenizer run folder (config.json + model.safetensors)")
    p.add_argument("--data", required=True, help="scene index JSON (the output of `occtens index`)")
    p.add_argument("--split", default="train", help="split of the index (default: train)")
    p.add_argument("--out", required=True, help="output folder (manifest.json, scenes/*.npz, motion_tokenizer.json)")
    p.add_argument("--motion", default=None,
                   help="motion tokenizer JSON to use (default: RUN/motion_tokenizer.json if present, else fit "
                        "one on this split's motions; tokenize val with the train cache's file)")
    p.add_argument("--motion-bins", default=None, metavar="VX,VY,VTHETA",
                   help="fit a motion tokenizer with these bins on this split's motions instead of using "
                        "RUN/motion_tokenizer.json (default when one is fitted: "
                        f"{','.join(map(str, DEFAULT_MOTION_BINS))})")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N (default: cpu)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_tokenize)


def _motion_tokenizer(args: argparse.Namespace, index):
    from occtens.runs import TokenizerRun
    from occtens.tokenizer.config import MotionTokenizerConfig
    from occtens.tokenizer.motion import MotionTokenizer, split_motions

    if args.motion is not None:
        return MotionTokenizer.load(args.motion), str(args.motion)
    cand = TokenizerRun(args.checkpoint).motion_tokenizer
    if args.motion_bins is None and cand.is_file():
        return MotionTokenizer.load(cand), str(cand)
    bins = DEFAULT_MOTION_BINS if args.motion_bins is None else _parse_bins(args.motion_bins)
    cfg = MotionTokenizerConfig(num_bins=bins)  # type: ignore[arg-type]
    cfg.validate()
    motions = split_motions(index, args.split)
    if not motions:
        raise ValueError(f"{args.data}: split {args.split!r} has no consecutive frames to fit a motion tokenizer to")
    if args.split != "train":
        print(f"occtens tokenize: warning: fitting motion ranges on split {args.split!r}, not train", file=sys.stderr)
    import numpy as np

    return MotionTokenizer(cfg).fit(np.concatenate(motions, 0)), f"fitted on {args.split}"


def _parse_bins(text: str) -> tuple[int, int, int]:
    try:
        bins = tuple(int(v) for v in text.split(","))
    except ValueError:
        bins = ()
    if len(bins) != 3:
        raise ValueError(f"--motion-bins {text!r}: expected three integers like 128,64,128")
    return bins  # type: ignore[return-value]


def cmd_tokenize(args: argparse.Namespace) -> int:
    from occtens.data.index import SceneIndex, input_folders
    from occtens.io import check_output
    from occtens.tokenizer.cache import TokenizeOptions, tokenize_split
    from occtens.tokenizer.motion import split_motions
    from occtens.tokenizer.scene import load_tokenizer

    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    check_output(args.out, (args.data, args.checkpoint), folder=True, folders=input_folders(args.data))
    model = load_tokenizer(args.checkpoint)
    index = SceneIndex.load(args.data)
    model.cfg.grid_spec().check_fits(index.grid, str(args.data), "the tokenizer")
    if index.split_scenes(args.split) == []:
        raise ValueError(f"{args.data}: split {args.split!r} has no scenes")
    motion_tok, motion_src = _motion_tokenizer(args, index)
    opts = TokenizeOptions(batch_size=args.batch_size, num_workers=args.num_workers, device=args.device,
                           progress=not args.no_progress,
                           source={"checkpoint": str(args.checkpoint), "data": str(args.data), "motion": motion_src})
    man = tokenize_split(model, index, args.split, args.out, motion_tok, opts)
    rt = motion_tok.round_trip_error(split_motions(index, args.split))
    floor = " ".join(f"{k}={v:.3f}" for k, v in rt["planning_l2_floor"].items())
    print(f"tokenized {man['num_frames']} frames of {len(man['scenes'])} scenes ({args.split}) into {args.out}; "
          f"motion tokens ({motion_src}): xy L2 mean {rt['xy_l2_mean']:.4f} m, clamped {rt['clamped']}, "
          f"planning L2 floor {floor}")
    return 0
