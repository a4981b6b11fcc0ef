"""Command-line subcommands of the data area: ``occtens index`` and ``occtens check-data``.

    occtens index --source occ3d --root ROOT [--annotations annotations.json] [--agents FILE] --out INDEX.json
    occtens index --source occworld-pkl --pkl INFOS.pkl --data-root DIR [--split val] [--no-agents] --out INDEX.json
    occtens index --source waymo --root LABELS [--infos WAYMO_INFOS.pkl] [--split val] [--keyframe-stride 5] --out INDEX.json
    occtens index --source predicted --root PRED_DIR --reference GT_INDEX.json --out PRED_INDEX.json
    occtens check-data PATH   (an index JSON, or an Occ3D root with annotations.json)
    occtens data stats [INDEX ...] [--labels FILE.npz ...] [--seeds N [--seed-start S]] [--check] [--max-frames N] [--json OUT]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from occtens.cli import float_above, int_at_least
from occtens.grid import GRIDS

__all__ = ["register", "cmd_index", "cmd_check_data", "cmd_data_stats"]


def _summary(idx) -> str:
    splits = ", ".join(f"{k} {len(v)}" for k, v in idx.splits.items()) or "none"
    return f"{len(idx.scenes)} scenes, {idx.num_frames} frames (splits: {splits})"


def _index_inputs(args: argparse.Namespace) -> tuple[Path | None, ...]:
    """The files ``index`` reads, which its ``--out`` must not replace."""
    root = Path(args.root) if args.root else None
    ann = None if root is None else root / args.annotations
    agents = Path(args.agents) if args.agents else (None if root is None else root / "agents.json")
    return (ann, agents, *(Path(p) if p else None for p in (args.pkl, args.infos, getattr(args, "reference", None))))


def _check_index_out(args: argparse.Namespace) -> None:
    """An index may be written inside the dataset folder it reads (``--root`` / ``--data-root``),
    as a new file or over an earlier occtens index, but never over another file of the dataset."""
    from occtens.data.index import INDEX_FORMAT
    from occtens.io import OutputError

    out, root = Path(args.out), args.root or getattr(args, "data_root", None)
    if root is None or not out.is_file() or Path(root).resolve() not in out.resolve().parents:
        return
    try:
        with open(out, "rb") as f:
            head = f.read(256)
    except OSError:
        head = b""
    if f'"{INDEX_FORMAT}"'.encode() not in head:
        raise OutputError(f"--out {out}: is a file of the dataset folder {root}, not an earlier occtens index; "
                          "write the index elsewhere")


def cmd_index(args: argparse.Namespace) -> int:
    from occtens.cli import CLIError
    from occtens.io import check_output

    check_output(args.out, _index_inputs(args))
    _check_index_out(args)
    src = args.source
    if src == "occ3d":
        if not args.root:
            raise CLIError("--source occ3d needs --root ROOT (the folder with annotations.json and gts/)")
        from occtens.data.readers import read_occ3d

        idx = read_occ3d(args.root, annotations=args.annotations, agents=args.agents)
    elif src == "occworld-pkl":
        if not args.pkl or not args.data_root:
            raise CLIError("--source occworld-pkl needs --pkl INFOS.pkl and --data-root DIR (what occ_path is relative to)")
        from occtens.data.readers import read_occworld_pkl

        idx = read_occworld_pkl(args.pkl, args.data_root, split=args.split, with_agents=not args.no_agents)
    elif src == "waymo":
        if not args.root:
            raise CLIError("--source waymo needs --root LABELS (the folder of <scene>/<frame>_04.npz)")
        from occtens.data.readers import read_waymo

        idx = read_waymo(args.root, infos=args.infos, split=args.split, suffix=args.suffix)
    elif src == "predicted":
        if not args.root or not args.reference:
            raise CLIError("--source predicted needs --root PRED_DIR (<scene>/<token>/labels.npz or <token>.npz files) "
                           "and --reference GT_INDEX.json (the index whose frames they predict)")
        if args.keyframe_stride > 1:
            raise CLIError("--source predicted keeps the frames of --reference: index the reference with "
                           "--keyframe-stride instead")
        from occtens.data.index import SceneIndex
        from occtens.data.readers.predicted import read_predicted

        idx = read_predicted(args.root, SceneIndex.load(args.reference), str(args.reference))
        src_info = idx.source
        print(f"{args.root}: {src_info['frames_found']} of {src_info['frames_reference']} frames of "
              f"{args.reference} have a predicted file (layout {', '.join(src_info['layouts'])}); masks: "
              + ("present" if src_info["masks"] else "absent (no mask_camera / mask_lidar in the files; "
                 "`eval --input-data` reads only semantics, masks come from --data)"))
    else:  # pragma: no cover - argparse choices
        raise CLIError(f"unknown source {src!r}")
    if args.keyframe_stride > 1:
        idx = idx.keyframes(args.keyframe_stride)
    out = idx.save(args.out)
    stride = f", keyframe stride {idx.keyframe_stride}" if idx.keyframe_stride > 1 else ""
    print(f"wrote {out}: {_summary(idx)}{stride}")
    return 0


def cmd_check_data(args: argparse.Namespace) -> int:
    from occtens.data.check import check_path
    from occtens.io import check_output

    if args.json:
        from occtens.data.index import input_folders

        check_output(args.json, (args.path, Path(args.path) / args.annotations), what="--json",
                     folders=input_folders(args.path))
    idx, problems = check_path(
        args.path,
        annotations=args.annotations,
        min_frames=args.min_frames,
        gap_factor=args.gap_factor,
        masks=not args.no_masks,
        workers=args.workers,
        progress=not args.quiet,
    )
    if args.json:
        from occtens.io import atomic_write_json

        atomic_write_json(args.json, {"path": str(args.path), "problems": problems})
    what = _summary(idx) if idx is not None else str(args.path)
    if problems:
        from occtens.io import printable

        for p in problems:
            print(printable(p))  # scene names and tokens come from data: no control character reaches the terminal
        print(f"check-data: {len(problems)} problem(s) in {printable(args.path)} ({what})", file=sys.stderr)
        return 1
    print(f"check-data: OK: {what}; every label file decodes")
    return 0


def cmd_data_stats(args: argparse.Namespace) -> int:
    from occtens.cli import CLIError
    from occtens.data.index import SceneIndex
    from occtens.data.stats import (
        REAL_BAND, band_misses, format_spread, format_table, format_worlds, index_stats, label_files_stats, world_stats,
    )
    from occtens.grid import get_grid
    from occtens.io import atomic_write_json

    if not args.index and not args.labels and not args.seeds:
        raise CLIError("data stats needs an INDEX, --labels FILE.npz or --seeds N (nothing to measure)")
    reports = [index_stats(SceneIndex.load(p), Path(p).name, args.max_frames) for p in args.index]
    reports += label_files_stats(args.labels or [], get_grid(args.grid))
    if reports:
        print(format_table(reports, ranges=args.ranges))
    for rep in reports:
        if rep.scenes > 1:
            print(f"\n{format_spread(rep)}")
    worlds = []
    for seed in range(args.seed_start, args.seed_start + (args.seeds or 0)):
        t0 = time.perf_counter()
        worlds.append(world_stats(seed, args.max_frames))
        print(f"seed {seed}: world generated and measured in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    if worlds:
        print(f"\n{format_worlds(worlds)}")
    # only means are held to the real range: a single scene may leave it
    misses = [(r.name, *m) for r in reports + worlds for m in band_misses(r.value)]
    if args.json:
        atomic_write_json(args.json, {
            "reports": [r.to_dict() for r in reports], "worlds": [r.to_dict() for r in worlds],
            "real_band": {k: list(v) for k, v in REAL_BAND.items()},
            "out_of_range": [{"report": n, "stat": k, "value": v, "band": [lo, hi]} for n, k, v, lo, hi in misses],
        })
    if not args.check:
        return 0
    print()
    for name, key, v, lo, hi in misses:
        print(f"check: {name}: {key} {v:.2f} outside the real range {lo:.2f} .. {hi:.2f}")
    n = len(reports) + len(worlds)
    if misses:
        bad = len({m[0] for m in misses})
        print(f"check: {len(misses)} mean(s) outside the real range, in {bad} of {n} report(s)", file=sys.stderr)
        return 1
    print(f"check: OK: every measured mean of {n} report(s) inside the real range")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this area's subcommands to the ``occtens`` parser."""
    p = sub.add_parser("index", help="convert a dataset layout to the project's JSON scene index")
    p.add_argument("--source", required=True, choices=("occ3d", "occworld-pkl", "waymo", "predicted"))
    p.add_argument("--root", help="occ3d: folder with annotations.json + gts/; waymo: folder of <scene>/ label folders; "
                                  "predicted: folder of another model's <scene>/<token>/labels.npz or <token>.npz")
    p.add_argument("--reference", metavar="GT_INDEX.json",
                   help="predicted: the ground-truth index whose frames the files predict (its scenes, tokens, "
                        "poses; frames without a file are left out and counted)")
    p.add_argument("--annotations", default="annotations.json", help="occ3d: annotations file (relative to --root)")
    p.add_argument("--agents", help="occ3d: agent boxes file (default ROOT/agents.json when present)")
    p.add_argument("--pkl", help="occworld-pkl: the info pickle (read through the restricted unpickler)")
    p.add_argument("--data-root", help="occworld-pkl: folder that the pickle's occ_path entries are relative to")
    p.add_argument("--split", help="split name for the scenes (default: from the file / folder name)")
    p.add_argument("--no-agents", action="store_true", help="occworld-pkl: skip gt_boxes")
    p.add_argument("--infos", help="waymo: pose source, an mmdet3d/Occ3D-Waymo info pickle (else ROOT/<scene>/poses.json)")
    p.add_argument("--suffix", default="_04.npz", help="waymo: label file suffix")
    p.add_argument("--keyframe-stride", type=int_at_least(1), default=1, metavar="N",
                   help="keep every N-th frame of each scene, recorded in the index (Occ3D-Waymo labels every "
                        "10 Hz frame: 5 gives the 2 Hz keyframes of the 4 -> 6 frame protocol; default 1)")
    p.add_argument("--out", required=True, help="index JSON to write (atomically)")
    p.set_defaults(func=cmd_index)

    c = sub.add_parser("check-data", help="list every problem of a dataset (exit 1 if any)")
    c.add_argument("path", help="an index JSON, or an Occ3D root folder with annotations.json")
    c.add_argument("--annotations", default="annotations.json")
    c.add_argument("--min-frames", type=int_at_least(1), default=10, help="shorter scenes are reported (default 10 = 4 + 6)")
    c.add_argument("--gap-factor", type=float_above(1.0), default=1.5,
                   help="a step longer than this x the median is a gap (> 1)")
    c.add_argument("--no-masks", action="store_true", help="do not decode the visibility masks")
    c.add_argument("--workers", type=int_at_least(1), default=2, help="decoding threads")
    c.add_argument("--json", help="also write the problem list to this JSON file")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_check_data)

    d = sub.add_parser("data", help="dataset tools: `data stats`")
    ds = d.add_subparsers(dest="data_cmd", required=True).add_parser(
        "stats", help="realism statistics of indexed datasets and bare label files, side by side"
    )
    ds.add_argument("index", nargs="*", help="scene index JSON files (one column each)")
    ds.add_argument("--labels", nargs="+", help="bare Occ3D label files (one column each, no motion rows)")
    ds.add_argument("--grid", default="occ3d-nuscenes", choices=sorted(GRIDS), help="grid of the --labels files")
    ds.add_argument("--max-frames", type=int, help="measure this many label frames per index, spread evenly")
    ds.add_argument("--ranges", action="store_true", help="also print the per-frame min-max")
    ds.add_argument("--json", help="also write the figures to this JSON file")
    ds.add_argument("--seeds", type=int_at_least(1), metavar="N",
                    help="also generate N small synthetic worlds (1 train + 1 val scene of 12 frames each, in a "
                         "temporary folder, removed after) and report the spread of their means")
    ds.add_argument("--seed-start", type=int_at_least(0), default=0, metavar="S", help="first seed of --seeds (default 0)")
    ds.add_argument("--check", action="store_true",
                    help="list every mean (of an index, a label file, each --seeds world) outside the real range "
                         "(occtens.data.stats.REAL_BAND) and exit 1 if any; per-scene values are shown, not checked")
    ds.set_defaults(func=cmd_data_stats)

