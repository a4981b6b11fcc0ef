"""``occtens eval forecast|planning|control|longterm|table|recon``: thin layers over occtens.eval.

Under ``torchrun`` each rank evaluates its share of the windows (gloo with ``--device cpu``,
NCCL with ``--device cuda``: each rank on cuda:LOCAL_RANK) and rank 0 writes FILE.json and FILE.md
atomically. Every report says whether the predictor was given the ground-truth future poses
(``"poses"``: "predicted", "ground-truth", or "commanded" for pose control), and where its history
frames came from (``"input"``: "ground truth", or "predicted occupancy (PRED_INDEX)" with
``--input-data``, the papers' "-F" rows, and ``"input_frames_matched"``).
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path
from typing import Any, Callable

from occtens.distributed import DistEnv, init_distributed, rank_world, shutdown_distributed
from occtens.world.predictor import POSE_KINDS

from occtens.cli import float_between, int_at_least

__all__ = ["register", "cmd_forecast", "cmd_planning", "cmd_control", "cmd_longterm", "cmd_table", "cmd_compare",
           "json_safe"]


def _step_seconds(text: str) -> float:
    """argparse ``type=`` of ``--step-seconds``: the range EvalConfig accepts (torch is loaded only
    when the option is given)."""
    from occtens.eval.loop import MAX_STEP_SECONDS, MIN_STEP_SECONDS

    return float_between(MIN_STEP_SECONDS, MAX_STEP_SECONDS, " s")(text)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="scene index JSON (the output of `occtens index`)")
    p.add_argument("--split", default="val", help="split of the index to evaluate (default: val)")
    p.add_argument("--input-data", default=None, metavar="PRED_INDEX.json",
                   help="read the history frames from this index of predicted occupancy (another model's, e.g. "
                        "from cameras: the papers' \"-F\" rows), matched to --data by scene and frame token; "
                        "targets, masks, poses and boxes always come from --data (default: the ground truth)")
    p.add_argument("--predictor", required=True,
                   help="a baseline name (copy-last, ego-warp-gt, ego-warp-cv, cv-planner, gt-traj) or a run folder")
    p.add_argument("--protocol", default="occworld", choices=("occworld", "dome"),
                   help="occworld: every stride-1 window (default); dome: one window per scene from its first frame")
    p.add_argument("--history", type=int, default=4)
    p.add_argument("--future", type=int, default=6)
    p.add_argument("--windows", type=int_at_least(1), default=None, metavar="N",
                   help="evaluate N of the split's windows, spread evenly over them (the first included; "
                        "deterministic, so reports of one N pair), instead of all; the report lists them")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--step-seconds", type=_step_seconds, default=None,
                   help="keyframe interval in seconds, 0.001..60 (default: the median interval of the index's "
                        "timestamps)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's choice; 1 is fastest on a busy machine)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--device", default="cpu",
                   help="where a world model runs: cpu, cuda, cuda:N (default: cpu); under torchrun, cuda = "
                        "cuda:LOCAL_RANK with NCCL. Baselines always run on the CPU")
    p.add_argument("--poses", default=None, choices=POSE_KINDS,
                   help="predicted: the predictor predicts its own future poses; ground-truth: a world model is "
                        "given the GT future poses (the report says so). Default: the predictor's own kind "
                        "(ground-truth for ego-warp-gt and gt-traj, predicted otherwise)")
    p.add_argument("--keep-exact", action=argparse.BooleanOptionalAction, default=None,
                   help="a world model with a warp prior keeps the last history frame, exactly re-rendered from "
                        "each generated pose, wherever its decoded frame equals the decoded prior (not in the "
                        "paper; docs/evaluation.md). Default: the model's own (world.ego_priors.keep_exact: on "
                        "for weights/cpu); --no-keep-exact scores its decoded frames as they are")
    samp = p.add_argument_group("world-model sampling (default: greedy)")
    samp.add_argument("--temperature", type=float, default=None, help="sampling temperature > 0 (default 1 "
                                                                      "once any sampling option is given)")
    samp.add_argument("--top-k", type=int, default=None, help="sample from the k most likely tokens")
    samp.add_argument("--top-p", type=float, default=None, help="nucleus sampling: the smallest set of mass >= p")
    samp.add_argument("--seed", type=int, default=None, help="sampling seed (default 0 once sampling)")
    p.add_argument("--tokenizer", default=None, metavar="DIR",
                   help="for --predictor tokenized:BASELINE (e.g. tokenized:ego-warp-cv = decode(encode(ego-warp-cv))): "
                        "a tokenizer folder, or a world-model run (then the model's own tokenizer)")
    p.add_argument("--out", required=True, help="FILE.json (a Markdown table is written beside it as FILE.md)")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``eval`` group: forecast, planning, and the tokenizer's recon."""
    ev = sub.add_parser("eval", help="evaluate forecasting / planning / reconstruction")
    evalsub = ev.add_subparsers(dest="eval_command", metavar="EVAL")
    ev.set_defaults(func=lambda args: (ev.print_help(), 2)[1])

    pf = evalsub.add_parser("forecast", help="4D occupancy forecasting mIoU / IoU (OccWorld protocol)")
    _common(pf)
    pf.add_argument("--camera-mask", action="store_true", help="count only voxels with mask_camera = 1")
    pf.add_argument("--save-examples", type=int_at_least(0), default=0, metavar="N",
                    help="also write the first N windows as forecast files (FILE_examples/, for occtens render)")
    _ci_options(pf)
    pf.set_defaults(func=cmd_forecast)

    pp = evalsub.add_parser("planning", help="planning L2 and collision rate")
    _common(pp)
    _ci_options(pp)
    pp.set_defaults(func=cmd_planning, camera_mask=False)

    pcmp = evalsub.add_parser("compare", help="paired difference A - B of two forecast (or planning) reports, "
                                              "with its scene-bootstrap 95 %% CI")
    pcmp.add_argument("a", metavar="A.json", help="report A (eval forecast or eval planning)")
    pcmp.add_argument("b", metavar="B.json", help="report B: same kind, protocol and scene set as A")
    pcmp.add_argument("--classes", default=None, metavar="C1,C2,...",
                      help="forecast reports: the mIoU over these classes only (e.g. the dynamic ones, "
                           "car,bus,truck,pedestrian,bicycle,motorcycle)")
    _ci_options(pcmp)
    pcmp.add_argument("--out", default=None, help="also write the comparison as FILE.json (a table as FILE.md)")
    pcmp.set_defaults(func=cmd_compare)

    pc = evalsub.add_parser("control", help="pose controllability under GT / turn / lane-change commands")
    _common(pc)
    pc.set_defaults(func=cmd_control, camera_mask=False)

    pl = evalsub.add_parser("longterm", help="long rollouts (--future frames, e.g. 20 = 10 s) with collapse measures")
    _common(pl)
    pl.add_argument("--chunk", type=int, default=6, help="frames generated per predictor call (default 6)")
    pl.set_defaults(func=cmd_longterm, camera_mask=False)

    _add_table(evalsub)
    _add_recon(evalsub)


def _add_table(evalsub: argparse._SubParsersAction) -> None:
    """``eval table``: Markdown tables from reports already written."""
    pt = evalsub.add_parser("table", help="one paper-style comparison table from several forecast / planning JSONs, "
                                          "or the README's headline results (--headline)")
    pt.add_argument("reports", nargs="*", help="FILE.json written by eval forecast or eval planning (same kind); "
                                               "with --ablation ROW=FILE.json")
    pt.add_argument("--ablation", action="store_true",
                    help="the ablation layout: one folder of scripts/ablation.py (every row at one budget, per val "
                         "set, with CIs), or every report ROW=FILE, ROW one of tens, ntp, nondecomposed, "
                         "no-pose, scales2, scales4, scales6, scales8, FILE a forecast report or a "
                         "`bench latency --json` output (a row may have one of each)")
    pt.add_argument("--headline", default=None, metavar="DIR",
                    help="the headline results from DIR/{default,unseen}/forecast_NAME.json, planning_NAME.json and "
                         "compare_model_vs_ego-warp-cv.json (no REPORTS; a missing file leaves its row out, "
                         "and the command says so)")
    pt.add_argument("--update", default=None, metavar="FILE.md",
                    help="with --headline: rewrite the lines between <!-- results:headline --> and "
                         "<!-- /results:headline --> in FILE.md (e.g. README.md), atomically; with --ablation "
                         "FOLDER: those between <!-- results:ablation --> and <!-- /results:ablation --> "
                         "(e.g. docs/reproduce.md)")
    pt.add_argument("--check", action="store_true",
                    help="with --update: write nothing; exit 1 naming the first line of FILE.md's block that "
                         "differs from what the JSONs give")
    pt.add_argument("--with-iou", action="store_true",
                    help="with --headline: IoU columns beside the mIoU ones (the README's block has mIoU only)")
    pt.add_argument("--out", default=None, help="Markdown file to write (required without --update)")
    pt.set_defaults(func=cmd_table)


def _ci_options(p: argparse.ArgumentParser) -> None:
    """The scene-bootstrap options (occtens.eval.bootstrap)."""
    from occtens.eval.bootstrap import DEFAULT_RESAMPLES

    p.add_argument("--resamples", type=int_at_least(0), default=DEFAULT_RESAMPLES, metavar="N",
                   help=f"scene-bootstrap resamples of the 95 %% CIs (default {DEFAULT_RESAMPLES}; 0: no CI)")
    p.add_argument("--ci-seed", type=int_at_least(0), default=0, metavar="SEED",
                   help="seed of the resamples (default 0): reports of one scene set and seed share them, "
                        "which is what makes `eval compare` paired")


def _sampling(args: argparse.Namespace) -> dict[str, Any] | None:
    """The sampling dict of ``load_predictor`` from the CLI options: None (greedy) when none is given."""
    given = (args.temperature, args.top_k, args.top_p, args.seed)
    if all(v is None for v in given):
        return None
    return {"temperature": 1.0 if args.temperature is None else args.temperature, "top_k": args.top_k,
            "top_p": args.top_p, "seed": 0 if args.seed is None else args.seed}


def _in_process_group(cmd: Callable[[argparse.Namespace, DistEnv], int]) -> Callable[[argparse.Namespace], int]:
    """Run an eval command inside the torchrun process group (a plain process without torchrun),
    on the device ``--device`` names, and tear the group down afterwards."""

    @functools.wraps(cmd)
    def run(args: argparse.Namespace) -> int:
        env = init_distributed(args.device)
        try:
            return cmd(args, env)
        finally:
            shutdown_distributed()

    return run


def _setup(args: argparse.Namespace, env: DistEnv):
    from occtens.data.index import SceneIndex, check_pose_sanity, input_folders
    from occtens.eval.loop import EvalConfig, index_step_seconds
    from occtens.eval.predictors import load_predictor
    from occtens.io import check_output

    out = Path(args.out)
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    if out.suffix.lower() != ".json":
        raise ValueError(f"--out {out}: expected a .json file name (the table goes beside it as .md)")
    # the data the index points to is the user's: no report is written inside it
    data_folders = input_folders(args.data) + input_folders(getattr(args, "input_data", None))
    for target in (out, out.with_suffix(".md")):
        check_output(target, (args.data, args.predictor, getattr(args, "input_data", None)), folders=data_folders)
    if getattr(args, "save_examples", 0) > 0:
        check_output(out.with_name(out.stem + "_examples"), (args.data, args.predictor), what="--save-examples folder",
                     folder=True, folders=data_folders)
    # the pose check check-data runs: finite but absurd poses or ego jumps make every figure meaningless
    index = check_pose_sanity(SceneIndex.load(args.data), str(args.data))
    cfg = EvalConfig(
        protocol=args.protocol,
        history=args.history,
        future=args.future,
        camera_mask=bool(getattr(args, "camera_mask", False)),
        batch_size=args.batch_size,
        num_workers=args.num_workers,
        step_seconds=index_step_seconds(index, args.step_seconds),
        keyframe_stride=index.keyframe_stride,
        label_format=index.label_format,
    ).validate()
    if not cfg.headline_ok() and rank_world()[0] == 0:
        print(f"note: {args.data} steps {cfg.step_seconds:g} s per frame (keyframe stride {index.keyframe_stride}): "
              f"no future step of {cfg.future} falls on 1 / 2 / 3 s. Occ3D-Waymo labels every 10 Hz frame; "
              "the 2 Hz protocol is an index written with `occtens index --keyframe-stride 5`", file=sys.stderr)
    predictor = load_predictor(args.predictor, index.grid, device=str(env.device), sampling=_sampling(args),
                               poses=args.poses, tokenizer=args.tokenizer, keep_exact=args.keep_exact)
    return index, cfg, predictor, out


def _input_index(args: argparse.Namespace):
    """The ``--input-data`` index (validated on load), or None: the history is the ground truth."""
    if getattr(args, "input_data", None) is None:
        return None
    from occtens.data.index import SceneIndex

    return SceneIndex.load(args.input_data)


def json_safe(x: Any) -> Any:
    """NaN / inf -> None (null), recursively: strict JSON readers reject NaN."""
    import math

    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


def write_report(out: Path, report: dict[str, Any], markdown: str) -> None:
    """``out`` (JSON, NaN as null) and its Markdown table beside it as ``.md``, atomically, on rank 0:
    what every ``occtens eval`` command and the measuring scripts write for a report."""
    from occtens.io import atomic_write_json, atomic_write_text

    if rank_world()[0] != 0:
        return
    atomic_write_json(out, json_safe(report))
    atomic_write_text(out.with_suffix(".md"), markdown)
    print(f"wrote {out} and {out.with_suffix('.md')}")


def _selected(args: argparse.Namespace, cfg: Any, ds: Any) -> tuple[Any, Any]:
    """(the windows to evaluate, their record for the report): all of ``ds``, or ``--windows N`` of them spread
    evenly (:func:`occtens.eval.api.select_windows`, the subset ``scripts/ablation.py`` measures the unseen
    worlds on, so a report of this command pairs with one of the script's). Refuses an empty split."""
    from occtens.eval.api import select_windows

    if len(ds) == 0:
        raise ValueError(f"{args.data}: split {args.split!r} has no window of {cfg.history}+{cfg.future} frames")
    return select_windows(ds, args.windows)


def _run_eval(args: argparse.Namespace, base: Any, picked: Any, evaluate: Any, markdown: Any,
              summary: tuple[str, ...] = ()) -> int:
    """What every eval command shares: run ``evaluate()`` over the windows :func:`_selected` picked of the
    split's window set ``base`` (``picked``: their record), write the JSON + Markdown on rank 0."""
    rep = evaluate()
    rep.update({"data": str(args.data), "split": args.split, "windows": picked})
    from occtens.eval.loop import input_report

    rep.update(input_report(getattr(args, "input_data", None), base))
    write_report(Path(args.out), rep, markdown(rep))
    if summary:
        _print_summary(rep, summary)
    return 0


@_in_process_group
def cmd_forecast(args: argparse.Namespace, env: DistEnv) -> int:
    from occtens.eval.forecast import ExampleSaver, evaluate_forecast
    from occtens.eval.loop import make_windows
    from occtens.eval.tables import forecast_markdown

    index, cfg, predictor, out = _setup(args, env)

    def evaluate() -> dict[str, Any]:
        saver = None
        if args.save_examples > 0 and env.is_main:
            saver = ExampleSaver(out.with_name(out.stem + "_examples"), args.save_examples, index.grid,
                                 predictor.name, cfg.step_seconds)
        rep = evaluate_forecast(predictor, ds, index.grid, cfg, progress=not args.no_progress, on_batch=saver,
                                resamples=args.resamples, ci_seed=args.ci_seed)
        if saver is not None:
            rep["examples"] = saver.saved
        return rep

    base = make_windows(index, args.split, cfg, input_index=_input_index(args), input_where=str(args.input_data))
    ds, picked = _selected(args, cfg, base)
    return _run_eval(args, base, picked, evaluate, forecast_markdown, ("miou", "iou"))


@_in_process_group
def cmd_planning(args: argparse.Namespace, env: DistEnv) -> int:
    from occtens.eval.loop import PoseWindows, collate_pose_windows, make_windows
    from occtens.eval.planning import evaluate_planning
    from occtens.eval.tables import planning_markdown

    index, cfg, predictor, out = _setup(args, env)
    collate = None
    inp, where = _input_index(args), str(args.input_data)
    if getattr(predictor, "needs_occupancy", True):
        base = make_windows(index, args.split, cfg, load_masks=False, input_index=inp, input_where=where)
    else:  # pose-only planners: no label file is read
        base, collate = PoseWindows(index, args.split, cfg, input_index=inp, input_where=where), collate_pose_windows
    ds, picked = _selected(args, cfg, base)
    return _run_eval(args, base, picked,
                     lambda: evaluate_planning(predictor, ds, cfg, collate_fn=collate, progress=not args.no_progress,
                                               resamples=args.resamples, ci_seed=args.ci_seed),
                     planning_markdown, ("l2_at", "collision_box"))


@_in_process_group
def cmd_control(args: argparse.Namespace, env: DistEnv) -> int:
    from occtens.eval.controllability import evaluate_controllability
    from occtens.eval.loop import make_windows
    from occtens.eval.tables import control_markdown

    if args.poses == "ground-truth":
        raise ValueError("--poses ground-truth: pose control gives the predictor only the commanded motion")
    index, cfg, predictor, out = _setup(args, env)
    base = make_windows(index, args.split, cfg, load_masks=False, input_index=_input_index(args),
                        input_where=str(args.input_data))
    ds, picked = _selected(args, cfg, base)
    return _run_eval(args, base, picked,
                     lambda: evaluate_controllability(predictor, ds, index.grid, cfg, progress=not args.no_progress),
                     control_markdown)


@_in_process_group
def cmd_longterm(args: argparse.Namespace, env: DistEnv) -> int:
    from occtens.eval.longterm import evaluate_longterm
    from occtens.eval.loop import make_windows
    from occtens.eval.tables import longterm_markdown

    index, cfg, predictor, out = _setup(args, env)
    base = make_windows(index, args.split, cfg, load_masks=False, input_index=_input_index(args),
                        input_where=str(args.input_data))
    ds, picked = _selected(args, cfg, base)
    return _run_eval(args, base, picked,
                     lambda: evaluate_longterm(predictor, ds, index.grid, cfg, chunk=args.chunk,
                                               progress=not args.no_progress),
                     longterm_markdown, ("miou", "iou"))


def cmd_compare(args: argparse.Namespace) -> int:
    """``occtens eval compare A.json B.json``: the paired A - B per figure and headline step with its
    scene-bootstrap CI on the same resamples (occtens.eval.bootstrap.compare_reports)."""
    from occtens.eval.bootstrap import compare_reports
    from occtens.eval.tables import compare_markdown
    from occtens.io import atomic_write_json, atomic_write_text, check_output, read_json

    out = Path(args.out) if args.out else None
    if out is not None:
        if out.suffix.lower() != ".json":
            raise ValueError(f"--out {out}: expected a .json file name (the table goes beside it as .md)")
        for target in (out, out.with_suffix(".md")):
            check_output(target, (args.a, args.b))
    reps = [read_json(path, "JSON report", ValueError, missing=FileNotFoundError, missing_msg="report not found")
            for path in (args.a, args.b)]
    if args.resamples < 1:
        raise ValueError("--resamples must be >= 1 for a comparison")
    classes = None if args.classes is None else [c.strip() for c in args.classes.split(",") if c.strip()]
    cmp = compare_reports(reps[0], reps[1], args.resamples, args.ci_seed, names=(str(args.a), str(args.b)),
                          classes=classes)
    md = compare_markdown(cmp)
    print(md, end="")
    if out is not None:
        atomic_write_json(out, json_safe(cmp))
        atomic_write_text(out.with_suffix(".md"), md)
        print(f"wrote {out} and {out.with_suffix('.md')}")
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    from occtens.eval.tables import forecast_markdown, planning_markdown
    from occtens.io import atomic_write_text, check_output, read_json

    if args.check and args.update is None:
        raise ValueError("--check compares the block of --update FILE.md: give --update")
    if args.headline is not None:
        return _headline_table(args)
    folder = args.ablation and len(args.reports) == 1 and Path(args.reports[0]).is_dir()
    if args.with_iou or ((args.update is not None or args.check) and not folder):
        raise ValueError("--update and --check apply to --headline DIR and --ablation FOLDER only, and "
                         "--with-iou apply to --headline DIR only")
    if not args.reports or (args.out is None and args.update is None):
        raise ValueError("eval table: expected REPORTS and --out FILE.md (or --headline DIR --update FILE.md)")
    if args.ablation:
        return _ablation_table(args)
    check_output(args.out, tuple(args.reports))

    reps = [read_json(path, "JSON report", ValueError, missing=FileNotFoundError, missing_msg="report not found")
            for path in args.reports]
    kinds = {"planning" if "l2_at" in r else "forecast" if "miou" in r else None for r in reps}
    if None in kinds or len(kinds) != 1:
        raise ValueError(f"{', '.join(args.reports)}: expected reports of one kind (all forecast or all planning)")
    if len({(r.get("protocol"), r.get("history"), r.get("future"), r.get("num_windows"), r.get("keyframe_stride", 1),
              r.get("frame_seconds")) for r in reps}) != 1:
        raise ValueError("reports differ in protocol / history / future / number of windows / keyframe stride / "
                         "frame step: not one table")
    md = planning_markdown(reps) if kinds == {"planning"} else forecast_markdown(reps)
    atomic_write_text(args.out, md)
    print(f"wrote {args.out}")
    return 0


def _ablation_table(args: argparse.Namespace) -> int:
    from occtens.eval.tables import ablation_markdown, ablation_rows
    from occtens.io import atomic_write_text, check_output, read_json

    if len(args.reports) == 1 and Path(args.reports[0]).is_dir():  # the one-budget folder of scripts/ablation.py
        from occtens.eval.ablation import ABLATION_BLOCK, ablation_markdown_folder, ablation_reports

        source = Path(args.reports[0])
        if args.out is not None:  # never over one of its reports, nor over the --update file
            check_output(args.out, (*source.rglob("*.json"), *([args.update] if args.update else [])))
        reps = ablation_reports(source)
        for rel in reps["missing"]:
            print(f"{source / rel}: not found, left out of the table")
        if args.out is not None:
            atomic_write_text(args.out, ablation_markdown_folder(reps))
            print(f"wrote {args.out}")
        if args.update is None:
            return 0
        # inside a document the table sits in a section of its own (docs/reproduce.md's is a level-3 one)
        return _update_block(args, ABLATION_BLOCK, ablation_markdown_folder(reps, level=4),
                             f"occtens eval table --ablation {source}")
    pairs = []  # ROW=FILE reports: cmd_table has refused --update for them, so --out is given
    for spec in args.reports:
        key, sep, path = spec.partition("=")
        if not sep or not key or not path:
            raise ValueError(f"--ablation: {spec!r} is not ROW=FILE.json")
        pairs.append((key, path))
    check_output(args.out, tuple(p for _, p in pairs))
    entries = [(key, path, read_json(path, "JSON report", ValueError, missing=FileNotFoundError,
                                     missing_msg="report not found")) for key, path in pairs]
    atomic_write_text(args.out, ablation_markdown(ablation_rows(entries)))
    print(f"wrote {args.out}")
    return 0


def _headline_table(args: argparse.Namespace) -> int:
    """``occtens eval table --headline DIR (--update FILE.md [--check] | --out FILE.md)``: the headline
    block (occtens.eval.tables.headline_markdown) written into FILE.md between its markers, or
    compared with what is there."""
    from occtens.eval.tables import HEADLINE_BLOCK, headline_markdown, headline_reports
    from occtens.io import atomic_write_text, check_output

    if args.reports or args.ablation:
        raise ValueError("--headline DIR reads its reports from DIR: no REPORTS, no --ablation")
    if args.update is None and args.out is None:
        raise ValueError("--headline DIR: expected --update FILE.md (or --out FILE.md for the block alone)")
    if args.out is not None:
        check_output(args.out, (args.update,))
    reps = headline_reports(args.headline)
    body = headline_markdown(reps, iou=args.with_iou)
    for rel in reps["missing"]:
        print(f"{Path(args.headline) / rel}: not found, left out of the table")
    if args.out is not None:
        atomic_write_text(args.out, body)
        print(f"wrote {args.out}")
    if args.update is None:
        return 0
    return _update_block(args, HEADLINE_BLOCK, body, f"occtens eval table --headline {args.headline}")


def _update_block(args: argparse.Namespace, name: str, body: str, command: str) -> int:
    """``--update FILE.md [--check]``: write ``body`` between FILE.md's ``<!-- results:NAME -->`` markers
    (atomically), or with ``--check`` write nothing and exit 1 naming the first line that differs from
    ``body``, with the ``command`` (its source) that regenerates it."""
    from occtens.eval.tables import block_difference, replace_block
    from occtens.io import atomic_write_text

    target = Path(args.update)
    try:
        text = target.read_text()
    except OSError as e:
        raise FileNotFoundError(f"{target}: cannot read the file to update ({e.strerror or e})") from None
    if args.check:
        diff = block_difference(text, name, body, str(target))
        if diff is None:
            print(f"{target}: the results block matches {command}")
            return 0
        line, have, want = diff
        print(f"{target}:{line}: the results block differs from what {command} gives (regenerate it: "
              f"{command} --update {target})\n  {target}: {have}\n  the JSONs: {want}", file=sys.stderr)
        return 1
    new = replace_block(text, name, body, str(target))
    if new == text:
        print(f"{target}: the results block already matches {command}")
    else:
        atomic_write_text(target, new)
        print(f"wrote the results block of {target}")
    return 0


def _print_summary(rep: dict[str, Any], keys: tuple[str, ...]) -> None:
    from occtens.eval.tables import fmt

    if rank_world()[0] != 0:
        return
    heads = list(rep.get("headline_steps", {}))
    parts = []
    for k in keys:
        parts.append(f"{k}: " + " ".join(f"{h}={fmt(rep.get(f'{k}_{h}'))}" for h in heads) + f" avg={fmt(rep.get(f'{k}_avg'))}")
    inp = f", input {rep['input']}" if rep.get("input_data") else ""
    print(f"{rep.get('predictor')} [{rep['protocol']}, {rep.get('poses')} poses{inp}, {rep['num_windows']} windows] "
          + "; ".join(parts))


def load_recon_model(path: str | Path) -> Any:
    """The SceneTokenizer to evaluate: a saved tokenizer folder (or its run folder), or a training
    checkpoint of a tokenizer run (``RUN/checkpoints/step_N``), so a long run can be measured on
    the real frames while it trains. (Here, in the command-line layer: the library's eval never
    loads the trainer's modules.)"""
    from occtens.config import from_dict
    from occtens.tokenizer.scene import SceneTokenizer, TokenizerConfig, load_tokenizer
    from occtens.train.checkpoint import checkpoint_model, is_checkpoint

    if not is_checkpoint(path):
        return load_tokenizer(path)
    cfg_d, weights, _ = checkpoint_model(path, "tokenizer")
    model = SceneTokenizer(from_dict(TokenizerConfig, cfg_d))
    model.load_state_dict(weights)
    return model.eval()


def _add_recon(evalsub: argparse._SubParsersAction) -> None:
    """Add ``eval recon`` (the tokenizer's reconstruction, :func:`occtens.eval.recon.evaluate_recon`)."""
    p = evalsub.add_parser("recon", help="tokenizer reconstruction mIoU / IoU and codebook usage")
    p.add_argument("--checkpoint", required=True,
                   help="tokenizer folder (config.json + model.safetensors), its run folder, or one of the run's "
                        "training checkpoints (RUN/checkpoints/step_N)")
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
    from occtens.data.index import SceneIndex, check_pose_sanity, input_folders
    from occtens.data.windows import OccFrames
    from occtens.eval.recon import evaluate_recon
    from occtens.io import atomic_write_json, check_output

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
