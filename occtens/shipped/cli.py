"""``occtens export-weights``: a trained world run exported as shipped weights (:mod:`occtens.shipped.export`).

Building the parser imports neither the export nor the evaluation it measures with: they load
when the command runs.
"""

from __future__ import annotations

import argparse
from typing import Any, Sequence

from occtens.io import read_json
from occtens.pretrained import ShippedWeightsError
from occtens.runs import WorldRun

__all__ = ["register", "cmd_export_weights"]


def _parse_window_specs(specs: Sequence[str]) -> list[int | None]:
    out: list[int | None] = []
    for s in specs:
        if s == "all":
            out.append(None)
            continue
        try:
            n = int(s)
        except ValueError:
            raise ValueError(f"--eval-windows {s!r}: expected 'all' or a number of windows") from None
        if n < 1:
            raise ValueError(f"--eval-windows {n}: a subset needs at least one window")
        out.append(n)
    return out


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``export-weights`` to the ``occtens`` parser."""
    from occtens.cli import int_at_least

    p = sub.add_parser(
        "export-weights",
        help="export a trained world run as shipped weights (weights/NAME) with MANIFEST.json",
        description="Copy what load_predictor needs of a world run into OUT, measure its figures on the val "
                    "split of INDEX with the shipped files, and write OUT/MANIFEST.json (checksums, "
                    "commands, configs, steps, times, figures, tolerance).",
    )
    p.add_argument("--world", required=True, metavar="WORLD_RUN", help="a trained world-model run folder")
    p.add_argument("--out", required=True, help="the folder to write, e.g. weights/cpu (new or empty, or --force)")
    p.add_argument("--data", default=None, metavar="INDEX",
                   help="scene index to measure on (default: the data the world run was trained on)")
    p.add_argument("--split", default="val", help="split of INDEX to measure on (default: val)")
    p.add_argument("--tokenizer-run", default=None, metavar="TOK_RUN",
                   help="the tokenizer run (default: the one the world run records)")
    p.add_argument("--synth-args", default=None, metavar="ARGS",
                   help="the `occtens synth` options (without --out) that wrote INDEX's data, e.g. \"--seed 0\"; "
                        "checked by writing its first val scene again. Omit for data that is not synthetic")
    p.add_argument("--eval-windows", nargs="+", default=["all", "16"], metavar="N|all",
                   help="one figure set per value: all windows / frames of the split, or N of each spread evenly "
                        "(the slow test re-measures the smallest set). Default: all 16")
    p.add_argument("--world-command", action="append", default=None,
                   help="the command that trained the world model, when run.json's argv (its last invocation) is "
                        "not the whole story; repeat it for each invocation of a run resumed under other settings")
    p.add_argument("--tokenizer-command", action="append", default=None, help="the same for the tokenizer")
    p.add_argument("--world-wall-minutes", type=float, default=None, help="measured wall time of the world training")
    p.add_argument("--tokenizer-wall-minutes", type=float, default=None, help="the same for the tokenizer")
    p.add_argument("--device", default="cpu", help="where the figures are measured (default: cpu)")
    p.add_argument("--threads", type=int_at_least(1), default=None, help="torch CPU threads")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out folder whole")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_export_weights)


def _export_argv(args: argparse.Namespace, data: str) -> list[str]:
    """The export command as given (with the index it used), for the manifest's ``created_by``."""
    argv = ["export-weights", "--world", str(args.world), "--out", str(args.out), "--data", str(data),
            "--split", args.split, "--eval-windows", *args.eval_windows, "--device", args.device]
    for flag, value in (("--tokenizer-run", args.tokenizer_run), ("--synth-args", args.synth_args),
                        ("--world-wall-minutes", args.world_wall_minutes),
                        ("--tokenizer-wall-minutes", args.tokenizer_wall_minutes), ("--threads", args.threads)):
        if value is not None:
            argv += [flag, str(value)]
    for flag, commands in (("--world-command", args.world_command), ("--tokenizer-command", args.tokenizer_command)):
        for c in commands or ():
            argv += [flag, c]
    return argv


def cmd_export_weights(args: argparse.Namespace) -> int:
    import torch

    from occtens.eval.tables import fmt
    from occtens.shipped.export import ExportOptions, export_weights

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    data = args.data
    if data is None:
        record = WorldRun(args.world).run_record
        data = read_json(record, "run record", ShippedWeightsError).get("data")
        if not data:
            raise ShippedWeightsError(f"{record}: records no data; pass --data")
    opts = ExportOptions(split=args.split, eval_windows=_parse_window_specs(args.eval_windows), device=args.device,
                         progress=not args.no_progress, force=args.force, tokenizer_run=args.tokenizer_run,
                         synth_args=args.synth_args, world_command=args.world_command,
                         tokenizer_command=args.tokenizer_command, world_wall_minutes=args.world_wall_minutes,
                         tokenizer_wall_minutes=args.tokenizer_wall_minutes, argv=_export_argv(args, data))
    m = export_weights(args.world, args.out, data, opts)
    for fig in m["figures"]:
        r, f, pl = fig["recon"], fig["forecast"], fig["planning"]

        def at(d: dict[str, Any], key: str, digits: int = 2) -> str:
            return " / ".join(fmt(d[f"{key}_{h}"], digits) for h in ("1s", "2s", "3s"))

        print(f"[{fig['num_windows']} windows, {fig['num_frames']} frames] recon mIoU {fmt(r['miou'])} IoU "
              f"{fmt(r['iou'])}; forecast mIoU {at(f, 'miou')}, IoU {at(f, 'iou')}; planning L2 "
              f"{at(pl, 'l2_at', 3)} m ({fig['seconds']:.0f} s)")
    print(f"wrote {WorldRun(args.out).manifest} ({m['total_bytes'] / 1e6:.1f} MB of weights)")
    return 0
