"""``occtens train tokenizer|world ...``: one subcommand per training stage, all on the shared Trainer.

Each stage is a stage module (:mod:`occtens.train.tokenizer_stage`, :mod:`occtens.train.world_stage`)
that knows nothing of the command line; this module adds its subcommand with the shared options
(:func:`add_common_args`) and runs it through :func:`run_training`. A stage module is imported
when its command runs, so building the ``occtens`` parser does not load the trainer. The same
command line works plain (one process) and under ``torchrun --nproc_per_node W -m occtens.cli
train STAGE ...``.

Every stage command holds the run folder's lock (:mod:`occtens.train.lock`) before it writes
anything, and checks ``--data`` against the checksums the run recorded
(:mod:`occtens.train.inputs`): a resume on other data needs ``--allow-new-data`` (tokenizer) or
``--retokenize`` (world).
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
from pathlib import Path
from typing import Any

from occtens.config import to_dict
from occtens.io import atomic_write_json, check_output
from occtens.runs import TrainRun

__all__ = ["register", "add_common_args", "preset_overrides", "resolve_preset", "run_training"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``train`` and its stage subcommands to the ``occtens`` parser."""
    p = sub.add_parser("train", help="train a stage (tokenizer, world) on the shared DDP trainer",
                       description=__doc__.splitlines()[0])
    stages = p.add_subparsers(dest="stage", metavar="STAGE")
    pt = stages.add_parser(
        "tokenizer",
        help="train the scene tokenizer (and fit the motion tokenizer)",
        description="Train the scene tokenizer on single frames of a scene index; the model lands in "
        "RUN_DIR/config.json + model.safetensors, the motion tokenizer in RUN_DIR/motion_tokenizer.json.",
    )
    add_common_args(pt)
    pt.add_argument("--allow-new-data", action="store_true",
                    help="with --resume: continue the run on --data even though it is not the data the run "
                    "trained on (refused otherwise; the change is printed and recorded in run.json)")
    pt.set_defaults(func=run_tokenizer_stage)
    pw = stages.add_parser(
        "world",
        help="train the TENSFormer world model on a trained tokenizer",
        description="Tokenize the index's splits with a trained tokenizer (kept in RUN_DIR/tokens) and train "
        "the TENSFormer on windows of them; the model lands in RUN_DIR/config.json + model.safetensors.",
    )
    add_common_args(pw)
    pw.add_argument("--tokenizer", required=True, metavar="TOK_RUN",
                    help="a trained tokenizer run (config.json, model.safetensors, motion_tokenizer.json), or a "
                         "world run / shipped weights such as weights/cpu: the tokenizer it was trained on")
    pw.add_argument("--retokenize", action="store_true",
                    help="with --resume: tokenize --data again when it is not the data the run trained on and "
                    "continue on the new tokens (refused otherwise; the change is printed and recorded in run.json)")
    pw.set_defaults(func=run_world_stage)

    def no_stage(args: argparse.Namespace) -> int:
        p.print_help()
        return 2

    p.set_defaults(func=no_stage)


def add_common_args(p: argparse.ArgumentParser) -> None:
    """The options every stage shares (preset, data, run folder, overrides, limits, resume)."""
    from occtens.presets import PRESET_NAMES

    p.add_argument("--preset", choices=PRESET_NAMES, default=None,
                   help="named settings (default: cpu; with --resume and no --preset/--config/--set: the run's own)")
    p.add_argument("--data", required=True, metavar="INDEX.json", help="scene index (occtens index ...)")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder: checkpoints, logs, final model")
    p.add_argument("--config", metavar="FILE.yaml", help="YAML overrides of the preset (nested or dotted keys)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one preset field, e.g. tokenizer.codebook_size=1024 (repeatable)")
    p.add_argument("--max-steps", type=int, metavar="N", help="total optimizer steps (the schedule's length)")
    p.add_argument("--max-minutes", type=float, metavar="M",
                   help="stop this invocation after M minutes (checkpointed, resumable)")
    p.add_argument("--precision", choices=("fp32", "bf16", "fp16"), help="autocast precision")
    p.add_argument("--batch-size", type=int, metavar="B", help="global batch (divided over the processes)")
    p.add_argument("--num-workers", type=int, metavar="N", help="DataLoader workers per process")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="compute device (default: auto)")
    p.add_argument("--resume", action="store_true",
                   help="continue RUN_DIR from its latest checkpoint (starts fresh if it has none)")
    p.add_argument("--resume-from", metavar="CKPT_DIR", help="continue from this checkpoint folder instead")
    p.add_argument("--train-split", default="train", help="index split to train on (default: train)")
    p.add_argument("--val-split", default="val", help="index split to validate on ('' = none; default: val)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-tensorboard", action="store_true", help="no TensorBoard events (CSV only)")


def preset_overrides(args: argparse.Namespace, train_section: str) -> list[str]:
    """``--set`` items plus the dedicated flags, as dotted overrides of the preset."""
    out = list(args.set)
    flags = {"max_steps": args.max_steps, "max_minutes": args.max_minutes, "precision": args.precision,
             "batch_size": args.batch_size, "num_workers": args.num_workers, "device": args.device}
    for k, v in flags.items():
        if v is not None:
            out.append(f"{train_section}.{k}={_yaml_number(v) if isinstance(v, float) else v}")
    return out


def _yaml_number(v: float) -> str:
    """A float as YAML reads it back as a float: YAML 1.1 takes ``1e-06`` for a string, ``1.0e-06`` not."""
    s = repr(v)
    return s.replace("e", ".0e", 1) if "e" in s and "." not in s else s


def resolve_preset(args: argparse.Namespace, train_section: str) -> Any:
    """The preset this invocation trains with.

    A fresh run: ``--preset`` (default cpu) + ``--config`` + ``--set`` + the dedicated flags. A
    ``--resume`` that names no preset, config file or ``--set``: the preset saved in the run's
    ``run.json``, so that continuing a run does not mean retyping its overrides (the dedicated
    flags such as ``--max-steps`` / ``--max-minutes`` still apply on top).
    """
    from occtens.config import ConfigError, apply_overrides, from_dict
    from occtens.presets import Preset, get_preset

    overrides = preset_overrides(args, train_section)
    resuming = args.resume or args.resume_from is not None
    record = TrainRun(args.out).run_record
    if resuming and args.preset is None and args.config is None and not args.set and record.is_file():
        try:
            saved = json.loads(record.read_text())["config"]
            preset = from_dict(Preset, saved)
        except (OSError, KeyError, TypeError, json.JSONDecodeError, ConfigError) as e:
            raise ValueError(f"{record}: cannot read the run's saved preset ({e}); pass --preset explicitly") from None
        preset = apply_overrides(preset, overrides)
        preset.validate()
        return preset
    return get_preset(args.preset or "cpu", overrides, config_file=args.config)


def _write_run_record(path: Path, record: dict[str, Any], argv: list[str], world_size: int,
                      resumed_from: Path | None) -> None:
    """``run.json``: the run's record plus every invocation that trained it (a resumed run keeps the earlier ones,
    so the commands that produced the weights, steps and schedule changes included, stay on file)."""
    invocations: list[dict[str, Any]] = []
    if resumed_from is not None and path.is_file():
        try:
            invocations = list(json.loads(path.read_text()).get("invocations", []))
        except (OSError, ValueError):
            invocations = []  # an unreadable old record: keep this invocation at least
    invocations.append({"argv": list(argv), "world_size": world_size,
                        "resumed_from": str(resumed_from) if resumed_from is not None else None,
                        "data_sha256": (record.get("inputs") or {}).get("data_sha256")})
    atomic_write_json(path, {**record, "argv": list(argv), "world_size": world_size,
                             "resumed_from": str(resumed_from) if resumed_from is not None else None,
                             "invocations": invocations})


def _check_inputs(args: argparse.Namespace, index: Any, env: Any) -> tuple[dict[str, Any], bool]:
    """Rank 0, under the run lock and before anything is written: the checksums of ``--data``'s
    splits, checked against the run's record (:func:`occtens.train.inputs.check_run_inputs`).

    Returns (the checksums for ``run.json``, whether the folder has trained state); refuses other
    data on resume unless the stage's flag (``--allow-new-data`` / ``--retokenize``) allows it.
    """
    from occtens.data.fingerprint import input_checksums
    from occtens.distributed import decide_on_main
    from occtens.train.inputs import check_run_inputs

    flag, allow = (("--retokenize", args.retokenize) if args.stage == "world"
                   else ("--allow-new-data", args.allow_new_data))

    def decide() -> tuple[dict[str, Any], bool]:
        now = input_checksums(index, [args.train_split, args.val_split or None])
        trained, note = check_run_inputs(args.out, now, args.data, resuming=args.resume or args.resume_from is not None,
                                         resume_from=args.resume_from, allow=allow, flag=flag)
        if note:
            print(f"[{args.stage}] {note}", flush=True)
        return now, trained

    return decide_on_main(decide, env.is_main)


def run_training(stage: Any, train_cfg: Any, args: argparse.Namespace, run_record: dict[str, Any],
                 index: Any = None) -> int:
    """Build the Trainer for ``stage``, fit, print a summary on rank 0; map training failures to CLI errors.

    Holds the run folder's lock (:mod:`occtens.train.lock`) throughout; with ``index`` (and no
    ``inputs`` in ``run_record`` yet) first checks ``--data`` against the run (:func:`_check_inputs`).
    """
    import contextlib

    from occtens.cli import CLIError
    from occtens.data.index import input_folders
    from occtens.distributed import barrier, init_distributed, shutdown_distributed
    from occtens.train.lock import hold_run_lock
    from occtens.train.trainer import NonFiniteError, Trainer

    check_output(args.out, (args.data, args.config), folder=True, folders=input_folders(args.data))
    env = init_distributed(train_cfg.device)
    trainer = None
    lock = contextlib.ExitStack()
    try:
        lock.enter_context(hold_run_lock(args.out, env.is_main))  # before anything is written
        if index is not None and "inputs" not in run_record:
            run_record = {**run_record, "inputs": _check_inputs(args, index, env)[0]}
        out = Path(args.out)
        trainer = Trainer(stage, train_cfg, out, resume=args.resume or args.resume_from is not None,
                          resume_from=args.resume_from, progress=not args.no_progress,
                          tensorboard=not args.no_tensorboard, env=env)
        if env.is_main:  # after the Trainer accepted the folder (it refuses to overwrite another run)
            _write_run_record(TrainRun(out).run_record, run_record, getattr(args, "argv", sys.argv[1:]), env.world_size,
                              trainer.resumed_from)
        try:
            res = trainer.fit()
        except NonFiniteError as e:
            raise CLIError(str(e)) from None
        if env.is_main:
            val = res.last_val_metrics
            extra = ""
            if "miou" in val:
                extra = f"; val recon mIoU {val['miou']:.2f}, IoU {val['iou']:.2f}"
            print(f"trained {stage.name} to step {res.step} (stopped by {res.stopped_by}) in {out}{extra}")
        barrier()  # (a no-op in one process) no rank tears its group down while another still talks to it
        return 0
    finally:
        # free the DDP wrapper (its reducer holds the process group) before destroying the group:
        # a gloo group released during interpreter shutdown instead can abort the process
        # ("terminate called without an active exception", seen once in a 2-process CLI test)
        trainer = None
        gc.collect()
        shutdown_distributed()
        lock.close()


def preset_record(preset: Any, args: argparse.Namespace) -> dict[str, Any]:
    return {"preset": preset.name, "config": to_dict(preset), "data": str(Path(args.data).resolve()),
            "train_split": args.train_split, "val_split": args.val_split or None}


def run_tokenizer_stage(args: argparse.Namespace) -> int:
    """``occtens train tokenizer``."""
    from occtens.data.index import SceneIndex
    from occtens.train.tokenizer_stage import TokenizerStage

    preset = resolve_preset(args, "tokenizer_train")
    index = SceneIndex.load(args.data)
    stage = TokenizerStage(
        preset.tokenizer, index, recipe=preset.tokenizer_recipe, motion_cfg=preset.motion, index_path=args.data,
        train_split=args.train_split, val_split=args.val_split or None, seed=preset.tokenizer_train.seed,
    )
    return run_training(stage, preset.tokenizer_train, args, preset_record(preset, args), index=index)


def run_world_stage(args: argparse.Namespace) -> int:
    """``occtens train world``: rank 0 copies the tokenizer and tokenizes the splits, then every rank trains."""
    from occtens.data.index import SceneIndex, input_folders
    from occtens.distributed import decide_on_main, init_distributed
    from occtens.train.lock import hold_run_lock
    from occtens.train.world_stage import WorldStage, prepare_world_run

    preset = resolve_preset(args, "world_train")
    check_output(args.out, (args.data, args.config, args.tokenizer), folder=True, folders=input_folders(args.data))
    env = init_distributed(preset.world_train.device)
    index = SceneIndex.load(args.data)
    with hold_run_lock(args.out, env.is_main):  # before the tokenizer copy and the token caches are written
        inputs, trained = _check_inputs(args, index, env)
        # a cache of other data is made again with --retokenize, or in a folder that has not trained on it
        record = decide_on_main(lambda: prepare_world_run(args.tokenizer, index, args.data, args.out,
                                                          [args.train_split, args.val_split or None],
                                                          device=str(env.device), progress=not args.no_progress,
                                                          priors=preset.world.reads_warp_prior,
                                                          retokenize=args.retokenize or not trained),
                                env.is_main)
        stage = WorldStage(preset.world, preset.world_recipe, args.out, record, train_split=args.train_split,
                           val_split=args.val_split or None)
        run = preset_record(preset, args)
        run["tokenizer"] = record
        run["inputs"] = inputs
        return run_training(stage, preset.world_train, args, run)
