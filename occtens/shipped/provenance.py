"""Provenance of shipped weights: how the runs were made (their own records) and the data
(the ``occtens synth`` arguments that write it again, checked)."""

from __future__ import annotations

import argparse
import csv
import shlex
import tempfile
from pathlib import Path
from typing import Any, Sequence

import yaml

from occtens.data.index import SceneIndex
from occtens.data.readers import read_occ3d
from occtens.io import read_json
from occtens.pretrained import ShippedWeightsError, sha256_file
from occtens.runs import TrainRun

__all__ = ["run_provenance", "synth_provenance"]

REPO = Path(__file__).resolve().parents[2]


def _metrics_rows(run_dir: Path) -> list[dict[str, str]]:
    path = TrainRun(run_dir).metrics_csv
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _loop_seconds(rows: list[dict[str, str]], batch_size: int) -> float | None:
    """The training loop's time from metrics.csv: each logged train window lasted
    (steps since the last log) x batch / samples_per_s (validation and checkpoints inside a
    window included; start-up, tokenizing and the final validation not)."""
    total, prev, seen = 0.0, 0, False
    for r in rows:
        if r.get("split") != "train" or not r.get("samples_per_s"):
            continue
        step = int(r["step"])
        if step > prev:
            total += (step - prev) * batch_size / float(r["samples_per_s"])
            seen = True
        prev = step
    return round(total, 3) if seen else None  # ms: a tiny test run lasts well under 0.1 s


def _last_val(rows: list[dict[str, str]], keys: Sequence[str]) -> dict[str, Any] | None:
    vals = [r for r in rows if r.get("split") == "val"]
    if not vals:
        return None
    last = vals[-1]
    return {"step": int(last["step"]), **{k: float(last[k]) for k in keys if last.get(k)}}


def _command_parser(register: Any) -> argparse.ArgumentParser:
    """A parser of the ``occtens`` commands one area's ``register`` adds (a recorded command line
    is read with the options its command defines, without building every area's parser)."""
    parser = argparse.ArgumentParser(prog="occtens")
    register(parser.add_subparsers(dest="command", metavar="COMMAND"))
    return parser


def _parse_train_command(used: Any, stage: str, where: str, hint: str = "") -> argparse.Namespace:
    """``used`` (the words after "occtens") parsed as an ``occtens train STAGE`` command, or a clear error."""
    from occtens.train.cli import register

    if not isinstance(used, list) or used[:2] != ["train", stage]:
        raise ShippedWeightsError(f"{where}: {used!r} is not an `occtens train {stage}` command{hint}")
    try:
        return _command_parser(register).parse_args(used)
    except SystemExit:  # argparse has printed why
        raise ShippedWeightsError(f"{shlex.join(used)}: not a valid `occtens train {stage}` command") from None


def _synth_config(args: list[str], synth_args: str) -> Any:
    """The SynthConfig of ``occtens synth ARGS`` writing its first val scene only (the check of
    :func:`synth_provenance`), as the ``synth`` command builds it from its options."""
    from occtens.data.synthetic import SynthConfig
    from occtens.data.synthetic.cli import register

    refused = f"--synth-args {synth_args!r}: `occtens synth` refused them"
    try:
        ns = _command_parser(register).parse_args(["synth", "--out", "-", *args, "--train-scenes", "0",
                                                   "--val-scenes", "1", "--quiet"])
    except SystemExit:  # argparse has printed why
        raise ValueError(refused) from None
    try:
        return SynthConfig(train_scenes=ns.train_scenes, val_scenes=ns.val_scenes, frames=ns.frames, seed=ns.seed,
                           style=ns.style, lidar_sweeps=ns.lidar_sweeps, perception_noise=bool(ns.perception_noise),
                           workers=ns.workers, compress_level=ns.compress_level, unseen=bool(ns.unseen)).validate()
    except ValueError as e:
        raise ValueError(f"{refused} ({e})") from None


def run_provenance(run_dir: str | Path, stage: str, command: str | Sequence[str] | None = None,
                   wall_minutes: float | None = None) -> dict[str, Any]:
    """How the run in ``run_dir`` was made, from its own records (run.json, train_config.json,
    metrics.csv): the command (``command`` when given, one string or every invocation in order
    when the run was resumed under other settings: the first names the preset and config), preset,
    overrides and config file, the resolved config sections of ``stage``, steps, the training loop's
    time and, when given, the measured wall time."""
    from occtens.train.cli import preset_overrides

    run_dir = Path(run_dir)
    run = TrainRun(run_dir)
    record = read_json(run.run_record, "run record", ShippedWeightsError,
                       missing_msg=f"not found (is {run_dir} a training run folder?)")
    argv = record.get("argv")
    commands = [command] if isinstance(command, str) else list(command or [])
    given = [shlex.split(c)[1:] for c in commands]  # the words after "occtens"
    for words in given[1:]:
        _parse_train_command(words, stage, "the given command")
    used = given[0] if given else argv
    args = _parse_train_command(used, stage, "the given command" if given else str(run.run_record),
                                "" if given else f"; pass --{stage}-command")
    section = f"{stage}_train"
    config_file = None
    if args.config:
        path = next((p for p in (Path(args.config), REPO / args.config) if p.is_file()), None)
        config_file = {"path": args.config,
                       "content": yaml.safe_load(path.read_text()) if path is not None else None}
    cfg = record.get("config") or {}
    sections = (("tokenizer", "tokenizer_recipe", "motion", "tokenizer_train") if stage == "tokenizer"
                else ("world", "world_recipe", "world_train"))
    train_cfg = read_json(run.train_config, "training config", ShippedWeightsError).get("config", {})
    rows = _metrics_rows(run_dir)
    steps = max((int(r["step"]) for r in rows if r.get("split") == "train"), default=None)
    return {
        "run": str(run_dir.resolve()),
        "command": "occtens " + shlex.join(used),
        "commands": ["occtens " + shlex.join(w) for w in given] if given else ["occtens " + shlex.join(used)],
        "command_source": "given to occtens export-weights" if given else "run.json argv",
        "invocations": record.get("invocations"),
        "recorded_argv": argv,
        "resumed_from": record.get("resumed_from"),
        "world_size": record.get("world_size"),
        "preset": record.get("preset"),
        "overrides": preset_overrides(args, section),
        "config_file": config_file,
        "config": {k: cfg.get(k) for k in sections},
        "train_config": train_cfg,
        "data": record.get("data"),
        "steps": steps,
        "train_loop_seconds": _loop_seconds(rows, int(train_cfg.get("batch_size", 1))),
        "wall_seconds": None if wall_minutes is None else round(60.0 * wall_minutes, 1),
        "wall_source": "given to occtens export-weights" if wall_minutes is not None else None,
        "last_val": _last_val(rows, ("miou", "iou", "loss") if stage == "tokenizer" else ("loss", "loss_occ", "loss_pose")),
    }


def synth_provenance(index: SceneIndex, index_path: str | Path, synth_args: str | None) -> dict[str, Any]:
    """The data record: the ``occtens synth`` arguments that write the index's data, checked by
    writing the first val scene again and comparing its label files byte for byte; None-synth
    (the data is not regenerable) when ``synth_args`` is None."""
    from occtens.data.synthetic import generate_dataset

    rec: dict[str, Any] = {"index": str(Path(index_path).resolve()), "root": str(index.root),
                           "index_command": "occtens index --source occ3d --root DATA --out INDEX"}
    if synth_args is None:
        rec.update({"synth_args": None, "synth_command": None})
        return rec
    args = shlex.split(synth_args)
    if any(a == "--out" or a.startswith("--out=") for a in args):
        raise ValueError("--synth-args: give the `occtens synth` options without --out")
    val = index.splits.get("val") or []
    if not val:
        raise ValueError(f"{index_path}: no val split to check the synth arguments against")
    cfg = _synth_config(args, synth_args)
    with tempfile.TemporaryDirectory(prefix="occtens_synth_check_") as tmp:
        out = Path(tmp) / "data"
        generate_dataset(out, cfg)
        fresh = read_occ3d(out)
        scene_new, scene_old = fresh.split_scenes("val")[0], index.scene(val[0])
        if scene_new.name != scene_old.name or len(scene_new) != len(scene_old):
            raise ValueError(f"{index_path}: val scene {val[0]!r} is not what `occtens synth {synth_args}` writes "
                             f"first ({scene_new.name!r}, {len(scene_new)} frames): pass the --synth-args the data "
                             "was made with")
        for fa, fb in zip(scene_new.frames, scene_old.frames):
            a, b = fresh.label_file(fa), index.label_file(fb)
            if sha256_file(a) != sha256_file(b):
                raise ValueError(f"{b}: differs from what `occtens synth {synth_args}` writes for it: the data "
                                 "was made with other arguments or another version of the generator")
    rec.update({"synth_args": args, "synth_command": "occtens synth --out DATA " + shlex.join(args),
                "verified": f"val scene {val[0]} written again: every label file identical"})
    return rec
