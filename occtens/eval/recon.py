"""Tokenizer reconstruction evaluation (docs/evaluation.md): mIoU / IoU of decode(encode(x)) and codebook usage.

:func:`evaluate_recon` streams a split's frames through encode -> indices_to_fhat -> decode_labels
and accumulates integer confusion counts (:class:`occtens.eval.metrics.SemanticIoU`, one step)
and per-scale code counts (:class:`CodebookUsage`); under torchrun each rank takes every
world-th frame and the sums are all-reduced, so the numbers do not depend on the world size.
``occtens eval recon`` is the thin CLI over it.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from occtens.data.index import SceneIndex, check_pose_sanity, input_folders
from occtens.data.windows import OccFrames, collate_frames
from occtens.distributed import ShardSampler, init_distributed, rank_world, shutdown_distributed
from occtens.eval.metrics import CodebookUsage, SemanticIoU
from occtens.io import atomic_write_json, check_output
from occtens.config import from_dict
from occtens.tokenizer.scene import SceneTokenizer, TokenizerConfig, load_tokenizer
from occtens.train.checkpoint import checkpoint_model, is_checkpoint

__all__ = ["register", "evaluate_recon", "cmd_recon", "load_recon_model"]


@torch.no_grad()
def evaluate_recon(model, frames, batch_size: int = 1, num_workers: int = 0, device: str | torch.device = "cpu",
                   camera_mask: bool = False, max_frames: int | None = None, progress: bool = False) -> dict[str, Any]:
    """Reconstruction metrics of ``model`` (a SceneTokenizer) over ``frames`` (an OccFrames dataset).

    Returns ``miou``, ``miou_present``, ``iou`` (percent, floats), ``per_class_iou`` {name: percent},
    ``class_present`` {name: bool}, ``classes_present`` / ``classes_absent`` (the names, in class
    order), ``gt_voxels`` / ``pred_voxels`` {name: voxels of the class in the ground truth / in
    the reconstruction}, ``absent_class_fp`` {name: voxels predicted as a class the ground truth
    does not hold}, ``codebook_usage`` (per-scale usage fraction, perplexity, codes used),
    ``num_frames``, ``seconds``. A class absent from the frames scores 100 in ``per_class_iou``
    and ``miou`` (the metric's convention); ``miou_present`` leaves them out.
    ``camera_mask`` counts only voxels with ``mask_camera`` = 1 (the dataset must load masks).
    ``max_frames`` evaluates the first N frames (a quick look; the full split is the number).
    """
    n = len(frames)
    if max_frames is not None:
        n = min(n, int(max_frames))
    if n == 0:
        raise ValueError("evaluate_recon: no frames to evaluate (empty split?)")
    rank, world = rank_world()
    mine = list(ShardSampler(n, world, rank))
    grid = model.cfg.grid_spec()
    iou = SemanticIoU(grid.num_classes, grid.free_index, steps=1, class_names=grid.class_names)
    usage = CodebookUsage(model.cfg.codebook_size, len(model.cfg.scales))
    loader = DataLoader(Subset(frames, mine), batch_size=batch_size, shuffle=False, num_workers=num_workers,
                        collate_fn=collate_frames)
    model = model.to(device).eval()
    t0 = time.perf_counter()
    it = loader
    if progress and rank == 0:
        it = tqdm(loader, desc="recon", unit="batch")
    for batch in it:
        labels = batch["labels"].to(device)
        idx = model.encode(labels)
        pred = model.decode_labels(model.indices_to_fhat(idx))
        mask = None
        if camera_mask:
            if "mask_camera" not in batch:
                raise ValueError("evaluate_recon: camera_mask needs frames loaded with load_masks=True")
            mask = batch["mask_camera"]
        iou.update(pred.cpu(), labels.cpu(), step=0, mask=mask)
        usage.update([i.cpu() for i in idx])
    iou.all_reduce()
    usage.all_reduce()
    return _recon_report(iou, usage, grid, n, camera_mask, time.perf_counter() - t0)


def _recon_report(iou: SemanticIoU, usage: CodebookUsage, grid: Any, num_frames: int, camera_mask: bool,
                  seconds: float) -> dict[str, Any]:
    """The report of :func:`evaluate_recon` from its all-reduced counts."""
    res = iou.compute()
    tp, fp, _ = iou.tp_fp_fn()
    return {
        "miou": res["miou"][0],
        "miou_present": res["miou_present"][0],
        "iou": res["iou"][0],
        "per_class_iou": {k: v[0] for k, v in res["per_class_iou"].items()},
        "class_present": {k: v[0] for k, v in res["class_present"].items()},
        "classes_present": [k for k, v in res["class_present"].items() if v[0]],
        "classes_absent": [k for k, v in res["class_present"].items() if not v[0]],
        "gt_voxels": {k: v[0] for k, v in res["gt_voxels"].items()},
        "absent_class_fp": {k: v[0] for k, v in res["absent_class_fp"].items()},
        "pred_voxels": {name: int(tp[0, c] + fp[0, c]) for c, name in enumerate(grid.class_names)
                        if c != grid.free_index},
        "codebook_usage": usage.compute(),
        "num_frames": num_frames,
        "voxels": res["voxels"][0],
        "camera_mask": bool(camera_mask),
        "seconds": seconds,
    }


def load_recon_model(path: str | Path) -> SceneTokenizer:
    """The tokenizer to evaluate: a saved tokenizer folder (or its run folder), or a training
    checkpoint of a tokenizer run (``RUN/checkpoints/step_N``), so a long run can be measured on
    the real frames while it trains."""
    if not is_checkpoint(path):
        return load_tokenizer(path)
    cfg_d, weights, _ = checkpoint_model(path, "tokenizer")
    model = SceneTokenizer(from_dict(TokenizerConfig, cfg_d))
    model.load_state_dict(weights)
    return model.eval()


def register(evalsub: argparse._SubParsersAction) -> None:
    """Add ``eval recon`` to the ``eval`` subcommand group."""
    p = evalsub.add_parser("recon", help="tokenizer reconstruction mIoU / IoU and codebook usage")
    p.add_argument("--checkpoint", required=True, help="tokenizer folder (config.json + model.safetensors), its run folder, or one of the run's training "
                   "checkpoints (RUN/checkpoints/step_N)")
    p.add_argument("--data", required=True, help="scene index JSON (the output of `occtens index`)")
    p.add_argument("--split", default="val", help="split of the index (default: val)")
    p.add_argument("--out", required=True, help="FILE.json for the metrics")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--device", default="cpu",
                   help="cpu, cuda, cuda:N (default: cpu); under torchrun, cuda = cuda:LOCAL_RANK with NCCL")
    p.add_argument("--camera-mask", action="store_true", help="count only voxels with mask_camera = 1")
    p.add_argument("--max-frames", type=int, default=None, help="evaluate only the first N frames")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_recon)


def cmd_recon(args: argparse.Namespace) -> int:

    out = Path(args.out)
    if out.suffix.lower() != ".json":
        raise ValueError(f"--out {out}: expected a .json file name")
    check_output(out, (args.data, args.checkpoint), folders=input_folders(args.data))
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    model = load_recon_model(args.checkpoint)
    index = check_pose_sanity(SceneIndex.load(args.data), str(args.data))  # as every eval command
    model.cfg.grid_spec().check_fits(index.grid, str(args.data), "the tokenizer")
    frames = OccFrames(index, args.split, load_masks=args.camera_mask)
    if len(frames) == 0:
        raise ValueError(f"{args.data}: split {args.split!r} has no frames")
    env = init_distributed(args.device)
    try:
        rep = evaluate_recon(model, frames, batch_size=args.batch_size, num_workers=args.num_workers,
                             device=env.device, camera_mask=args.camera_mask, max_frames=args.max_frames,
                             progress=not args.no_progress)
        rep.update({"checkpoint": str(args.checkpoint), "data": str(args.data), "split": args.split})
        if env.is_main:
            atomic_write_json(out, rep)
            cu = rep["codebook_usage"]
            print(f"recon [{args.split}, {rep['num_frames']} frames]: miou={rep['miou']:.2f} "
                  f"(present classes only: {rep['miou_present']:.2f}) iou={rep['iou']:.2f} "
                  f"codebook usage={cu['usage_all']:.3f} ({cu['codes_used_all']}/{cu['codebook_size']}); wrote {out}")
            absent = rep["classes_absent"]
            print(f"classes present ({len(rep['classes_present'])}/{len(rep['class_present'])})"
                  + (f"; absent, left out of the present-class mIoU: {', '.join(absent)}" if absent else ""))
    finally:
        shutdown_distributed()
    return 0
