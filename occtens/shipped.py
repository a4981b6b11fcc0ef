"""Shipped weights: a trained world model inside the repository, with the record that vouches for it.

``weights/<name>/`` (``cpu``: the CPU presets' tokenizer and world model trained on the synthetic
world) is an ordinary world-run export, so ``occtens.world.load_predictor(folder, grid)`` and
``occtens eval ... --predictor weights/cpu`` take it as they take a run folder::

    config.json + model.safetensors      the TENSFormer (float32, as trained)
    motion_tokenizer.json                the motion tokenizer of its pose tokens
    tokenizer/config.json + model.safetensors   the scene tokenizer it was trained on
    run.json                             the world run's own record (argv, preset, data)
    MANIFEST.json                        this module's record, written last

``MANIFEST.json`` holds the SHA-256 and size of every other file (:func:`verify_shipped` refuses
a missing, changed or unexpected file, naming it), how the weights were made (the exact
``occtens synth`` / ``index`` / ``train`` commands, presets and overrides, the resolved configs,
step counts and training times, read from the runs' own ``run.json``, ``train_config.json`` and
``metrics.csv``), and the figures measured with the shipped files on the synthetic val split
with the existing evaluation code (:func:`occtens.eval.api.evaluate`,
:func:`occtens.eval.recon.evaluate_recon`): recon mIoU / IoU, forecast mIoU / IoU at 1 / 2 / 3 s
with the model's own poses, planning L2 at 1 / 2 / 3 s, and the tolerance within which a
re-measurement must agree (:data:`TOLERANCE`).

A figure set names what it was measured on: ``"all"`` windows / frames of the split, or a
deterministic subset (:func:`occtens.eval.api.spread_positions`, recorded as the exact
``[scene, start]`` windows and ``[scene, token]`` frames), so the slow test can re-measure the
smallest set in minutes on data it synthesizes itself (only the val scenes the set needs: a
synthetic val world depends on the seed and its index only).

``occtens export-weights --world RUN --out weights/cpu --data INDEX --synth-args "--seed 0"``
writes the folder (:func:`export_weights`); :func:`load_shipped` finds and verifies it.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import shlex
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

import torch
import yaml
from torch.utils.data import Subset

from occtens.data.index import SceneIndex, input_folders
from occtens.data.readers import read_occ3d
from occtens.data.windows import OccFrames
from occtens.eval.api import evaluate, spread_positions
from occtens.eval.recon import evaluate_recon
from occtens.io import atomic_write_bytes, atomic_write_json, is_safe_component, prepare_output_folder, read_json
from occtens.pretrained import MANIFEST_FILE, MANIFEST_FORMAT as FORMAT, MANIFEST_VERSION as VERSION
from occtens.pretrained import ShippedWeightsError, load_pretrained_extra, verify_manifest
from occtens.pretrained import sha256_file as _sha256_file
from occtens.tokenizer.cache import weights_sha256
from occtens.tokenizer.scene import load_tokenizer
from occtens.train.trainer import METRICS_CSV, TRAIN_CONFIG_FILE
from occtens.world.predictor import MOTION_FILE, TOKENIZER_DIR, load_predictor

__all__ = [
    "SHIPPED_ROOT", "WEIGHTS_ENV", "MANIFEST_FILE", "EXPORT_FILES", "TOLERANCE", "MAX_TOTAL_BYTES",
    "ShippedWeightsError", "file_records", "verify_shipped", "load_shipped", "evaluate_figures",
    "compare_figures", "check_figure_set", "run_provenance", "synth_provenance", "export_weights", "register",
]

REPO = Path(__file__).resolve().parents[1]
WEIGHTS_ENV = "OCCTENS_WEIGHTS"  # a folder of shipped weights other than the repository's weights/
SHIPPED_ROOT = REPO / "weights"
# what load_predictor reads, plus the world run's own record; nothing else is exported
EXPORT_FILES = ("config.json", "model.safetensors", MOTION_FILE, "run.json",
                f"{TOKENIZER_DIR}/config.json", f"{TOKENIZER_DIR}/model.safetensors")
MAX_TOTAL_BYTES = 60_000_000  # at most about 60 MB of weights in the repository
# |re-measured - recorded| allowed per figure (mIoU / IoU in percentage points, L2 in metres).
# On one machine the figures repeat exactly (float32, greedy decoding, the sampling generator
# seeded per call); another CPU or thread count can sum in another order and flip a near-tie
# between two codes or two pose bins, which moves a subset's figures by far less than these.
TOLERANCE: dict[str, dict[str, float]] = {
    "recon": {"miou": 0.2, "iou": 0.2},
    "forecast": {f"{m}_{h}": 0.5 for m in ("miou", "iou") for h in ("1s", "2s", "3s")},
    "planning": {f"l2_at_{h}": 0.05 for h in ("1s", "2s", "3s")},
}
# recorded beside the checked figures (not compared: a subset's rates move in steps of 1 / windows)
_INFO = {"forecast": ("miou_avg", "iou_avg", "miou_present_avg"),
         "planning": ("l2_at_avg", "collision_box_1s", "collision_box_2s", "collision_box_3s")}


# ---------------------------------------------------------------------------------------- files
def file_records(folder: str | Path, names: Sequence[str] = EXPORT_FILES) -> dict[str, dict[str, Any]]:
    """{relative name: {"sha256", "bytes"}} of ``names`` under ``folder``."""
    folder = Path(folder)
    return {n: {"sha256": _sha256_file(folder / n), "bytes": (folder / n).stat().st_size} for n in names}


def verify_shipped(folder: str | Path) -> dict[str, Any]:
    """The manifest of ``folder`` after checking every file it lists (present, same size, same
    SHA-256) and that the folder holds no other file; ShippedWeightsError names the first file
    that fails. The check itself is :func:`occtens.pretrained.verify_manifest`, which every weights
    load runs on a folder with a manifest (the CLI's included)."""
    return verify_manifest(folder)


def load_shipped(name: str = "cpu", verify: bool = True, root: str | Path | None = None) -> Path:
    """The folder of the shipped weights ``name`` (``root``, default ``$OCCTENS_WEIGHTS`` or the
    repository's ``weights/``), its checksums verified first unless ``verify=False``. Pass it to
    :func:`occtens.world.load_predictor` like a run folder."""
    base = Path(root if root is not None else os.environ.get(WEIGHTS_ENV) or SHIPPED_ROOT)
    # a name, not a path: "../x", "/abs" or "a/b" would load weights from elsewhere under the
    # shipped label, and so would a folder here that is a link out of ``base``
    if not isinstance(name, str) or not is_safe_component(name):
        raise ShippedWeightsError(f"load_shipped({name!r}): not the name of a folder in {base} "
                                  "(a plain folder name such as 'cpu'; load_predictor takes any path)")
    folder = base / name
    if folder.exists() and folder.resolve().parent != base.resolve():
        raise ShippedWeightsError(f"{folder}: links to {folder.resolve()}, outside {base}: not shipped weights")
    if not (folder / MANIFEST_FILE).is_file():
        have = sorted(p.name for p in base.iterdir() if (p / MANIFEST_FILE).is_file()) if base.is_dir() else []
        raise ShippedWeightsError(f"{folder / MANIFEST_FILE}: not found; shipped weights in {base}: "
                                  f"{', '.join(have) or 'none'} (`occtens export-weights` writes them)")
    if verify:
        verify_shipped(folder)
    return folder


# ---------------------------------------------------------------------------------------- figures
def _frame_subset(frames: OccFrames, spec: int | Sequence[Sequence[Any]] | None) -> tuple[Any, Any]:
    """(the frames to reconstruct, their record): all, ``spread_positions`` of N, or [scene, token] pairs."""
    keys = [(scene, frame.token) for scene, frame in frames.items]
    if spec is None:
        return frames, "all"
    if isinstance(spec, int):
        pos = spread_positions(len(keys), spec)
    else:
        where = {k: i for i, k in enumerate(keys)}
        missing = [tuple(k) for k in spec if tuple(k) not in where]
        if missing:
            raise ValueError(f"frame {missing[0]} is not in split {frames.split!r}")
        pos = [where[tuple(k)] for k in spec]
    return Subset(frames, pos), [list(keys[p]) for p in pos]


def evaluate_figures(folder: str | Path, index: SceneIndex, split: str = "val",
                     windows: int | Sequence[Sequence[Any]] | None = None,
                     frames: int | Sequence[Sequence[Any]] | None = None, device: str = "cpu",
                     progress: bool = False) -> dict[str, Any]:
    """One figure set of the world model in ``folder`` on ``split`` of ``index``: the tokenizer's
    reconstruction of ``frames``, forecasting and planning (its own poses, greedy) on ``windows``
    (each None = all, an int N = the spread subset, or the recorded pairs)."""
    t0 = time.perf_counter()
    predictor = load_predictor(folder, index.grid, device=device)
    reps = evaluate(predictor, index, ("forecast", "planning"), split=split, windows=windows, progress=progress)
    fc, pl = reps["forecast"], reps["planning"]
    ds, frame_record = _frame_subset(OccFrames(index, split), frames)
    rec = evaluate_recon(predictor.tokenizer, ds, device=device, progress=progress)
    return {
        "split": split,
        "windows": fc["windows"],
        "num_windows": fc["num_windows"],
        "frames": frame_record,
        "num_frames": rec["num_frames"],
        "protocol": fc["protocol"],
        "history": fc["history"],
        "future": fc["future"],
        "poses": fc["poses"],
        # a horizon beyond the model's future (e.g. 3 s of a 3-step model) is None
        "recon": {k: rec[k] for k in TOLERANCE["recon"]},
        "forecast": {k: fc.get(k) for k in (*TOLERANCE["forecast"], *_INFO["forecast"])},
        "planning": {k: pl.get(k) for k in (*TOLERANCE["planning"], *_INFO["planning"])},
        "seconds": round(time.perf_counter() - t0, 1),
    }


def compare_figures(recorded: dict[str, Any], measured: dict[str, Any],
                    tolerance: dict[str, dict[str, float]]) -> list[str]:
    """Every checked figure of ``measured`` that is further from ``recorded`` than ``tolerance``
    (or missing), as one line each; empty when they agree."""
    problems = []
    for group, tol in tolerance.items():
        if not isinstance(tol, dict):  # the manifest's "rule" line
            continue
        for key, t in tol.items():
            a = recorded.get(group, {}).get(key)
            b = measured.get(group, {}).get(key)
            if a is None or b is None:
                if a != b:
                    problems.append(f"{group}.{key}: recorded {a}, measured {b}")
            elif abs(float(a) - float(b)) > float(t) + 1e-9:  # inclusive: 1.0 vs 0.95 is within 0.05
                problems.append(f"{group}.{key}: recorded {a:.4f}, measured {b:.4f} (tolerance {t})")
    return problems


def check_figure_set(manifest: dict[str, Any]) -> dict[str, Any]:
    """The figure set the slow test re-measures: the one with the fewest windows."""
    sets = manifest.get("figures") or []
    if not sets:
        raise ShippedWeightsError(f"{MANIFEST_FILE}: records no figures")
    return min(sets, key=lambda s: s["num_windows"])


# ---------------------------------------------------------------------------------------- provenance
def _metrics_rows(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / METRICS_CSV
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


def _parse_train_command(used: Any, stage: str, where: str, hint: str = "") -> argparse.Namespace:
    """``used`` (the words after "occtens") parsed as an ``occtens train STAGE`` command, or a clear error."""
    from occtens.cli import build_parser

    if not isinstance(used, list) or used[:2] != ["train", stage]:
        raise ShippedWeightsError(f"{where}: {used!r} is not an `occtens train {stage}` command{hint}")
    try:
        return build_parser().parse_args(used)
    except SystemExit:  # argparse has printed why
        raise ShippedWeightsError(f"{shlex.join(used)}: not a valid `occtens train {stage}` command") from None


def run_provenance(run_dir: str | Path, stage: str, command: str | Sequence[str] | None = None,
                   wall_minutes: float | None = None) -> dict[str, Any]:
    """How the run in ``run_dir`` was made, from its own records (run.json, train_config.json,
    metrics.csv): the command (``command`` when given, one string or every invocation in order
    when the run was resumed under other settings: the first names the preset and config), preset,
    overrides and config file, the resolved config sections of ``stage``, steps, the training loop's
    time and, when given, the measured wall time."""
    from occtens.train.cli import preset_overrides

    run_dir = Path(run_dir)
    record = read_json(run_dir / "run.json", "run record", ShippedWeightsError,
                       missing_msg=f"not found (is {run_dir} a training run folder?)")
    argv = record.get("argv")
    commands = [command] if isinstance(command, str) else list(command or [])
    given = [shlex.split(c)[1:] for c in commands]  # the words after "occtens"
    for words in given[1:]:
        _parse_train_command(words, stage, "the given command")
    used = given[0] if given else argv
    args = _parse_train_command(used, stage, "the given command" if given else str(run_dir / "run.json"),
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
    train_cfg = read_json(run_dir / TRAIN_CONFIG_FILE, "training config", ShippedWeightsError).get("config", {})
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
    from occtens.cli import main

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
    with tempfile.TemporaryDirectory(prefix="occtens_synth_check_") as tmp:
        out = Path(tmp) / "data"
        if main(["synth", "--out", str(out), *args, "--train-scenes", "0", "--val-scenes", "1", "--quiet"]) != 0:
            raise ValueError(f"--synth-args {synth_args!r}: `occtens synth` refused them")
        fresh = read_occ3d(out)
        scene_new, scene_old = fresh.split_scenes("val")[0], index.scene(val[0])
        if scene_new.name != scene_old.name or len(scene_new) != len(scene_old):
            raise ValueError(f"{index_path}: val scene {val[0]!r} is not what `occtens synth {synth_args}` writes "
                             f"first ({scene_new.name!r}, {len(scene_new)} frames): pass the --synth-args the data "
                             "was made with")
        for fa, fb in zip(scene_new.frames, scene_old.frames):
            a, b = fresh.label_file(fa), index.label_file(fb)
            if _sha256_file(a) != _sha256_file(b):
                raise ValueError(f"{b}: differs from what `occtens synth {synth_args}` writes for it: the data "
                                 "was made with other arguments or another version of the generator")
    rec.update({"synth_args": args, "synth_command": "occtens synth --out DATA " + shlex.join(args),
                "verified": f"val scene {val[0]} written again: every label file identical"})
    return rec


# ---------------------------------------------------------------------------------------- export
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


def _safetensors_dtypes(path: Path) -> list[str]:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        return sorted({str(f.get_slice(k).get_dtype()) for k in f.keys()})


def export_weights(world_run: str | Path, out: str | Path, index_path: str | Path, *, split: str = "val",
                   tokenizer_run: str | Path | None = None, synth_args: str | None = None,
                   eval_windows: Sequence[int | None] = (None,), world_command: str | Sequence[str] | None = None,
                   tokenizer_command: str | Sequence[str] | None = None, world_wall_minutes: float | None = None,
                   tokenizer_wall_minutes: float | None = None, force: bool = False, device: str = "cpu",
                   progress: bool = False, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Copy what ``load_predictor`` needs of ``world_run`` into ``out``, measure the figures with
    the copied files (one set per ``eval_windows`` entry: None = the whole split, N = the spread
    subset of N windows and N frames) and write ``out/MANIFEST.json`` last (module docstring)."""
    world_run = Path(world_run)
    for name in EXPORT_FILES:
        if not (world_run / name).is_file():
            raise ShippedWeightsError(f"{world_run / name}: not found (is {world_run} a trained world run?)")
    record = load_pretrained_extra(world_run, "WorldConfig").get("tokenizer") or {}
    tok_run = Path(tokenizer_run) if tokenizer_run is not None else Path(str(record.get("source", "")))
    if not (tok_run / "run.json").is_file():
        raise ShippedWeightsError(f"{tok_run / 'run.json'}: the tokenizer run {world_run} was trained on is not "
                                  "there; pass --tokenizer-run")
    sha = weights_sha256(load_tokenizer(tok_run))
    if sha != record.get("weights_sha256"):
        raise ShippedWeightsError(f"{tok_run}: its tokenizer (weights {sha[:12]}) is not the one {world_run} was "
                                  f"trained with ({str(record.get('weights_sha256'))[:12]}): it trained on "
                                  "afterwards? pass --tokenizer-run with the run it was")
    total = sum((world_run / name).stat().st_size for name in EXPORT_FILES)
    if total > MAX_TOTAL_BYTES:
        raise ShippedWeightsError(f"{world_run}: {total / 1e6:.1f} MB of weights, more than the "
                                  f"{MAX_TOTAL_BYTES / 1e6:.0f} MB the repository takes")
    # every record that can refuse is read before the minutes of evaluation
    provenance = {"tokenizer": {**run_provenance(tok_run, "tokenizer", tokenizer_command, tokenizer_wall_minutes),
                                "weights_sha256": sha},
                  "world": run_provenance(world_run, "world", world_command, world_wall_minutes)}
    index = SceneIndex.load(index_path)
    data = synth_provenance(index, index_path, synth_args)
    out = prepare_output_folder(out, force, inputs=(world_run, tok_run, index_path), folders=input_folders(index_path))
    for name in EXPORT_FILES:
        atomic_write_bytes(out / name, (world_run / name).read_bytes())
    files = file_records(out)
    figures = []
    val_order = index.splits.get(split, [])
    for spec in eval_windows:
        fig = evaluate_figures(out, index, split, windows=spec, frames=spec, device=device, progress=progress)
        fig["requested"] = "all" if spec is None else spec
        used = set(val_order) if spec is None else {w[0] for w in fig["windows"]} | {f[0] for f in fig["frames"]}
        fig["synth_val_scenes"] = 1 + max(val_order.index(s) for s in used)  # val worlds 0..k-1 hold the set
        figures.append(fig)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "name": out.name,
        "created_by": "occtens " + shlex.join(list(argv)) if argv is not None else None,
        "files": files,
        "total_bytes": total,
        "dtypes": {n: _safetensors_dtypes(out / n) for n in files if n.endswith(".safetensors")},
        **provenance,
        "data": data,
        "evaluation": {"device": device, "sampling": "greedy", "torch": torch.__version__,
                       "threads": torch.get_num_threads(), "python": platform.python_version(),
                       "machine": platform.machine(),
                       "code": "occtens.shipped.evaluate_figures (occtens.eval.api.evaluate, "
                               "occtens.eval.recon.evaluate_recon)"},
        "figures": figures,
        "tolerance": {**TOLERANCE, "rule": "|re-measured - recorded| <= tolerance for each figure listed "
                                           "(mIoU / IoU in percentage points, L2 in metres), on the recorded "
                                           "windows and frames of a figure set"},
    }
    atomic_write_json(out / MANIFEST_FILE, manifest)
    return manifest


# ---------------------------------------------------------------------------------------- CLI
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
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    data = args.data
    if data is None:
        data = read_json(Path(args.world) / "run.json", "run record", ShippedWeightsError).get("data")
        if not data:
            raise ShippedWeightsError(f"{Path(args.world) / 'run.json'}: records no data; pass --data")
    m = export_weights(args.world, args.out, data, split=args.split, tokenizer_run=args.tokenizer_run,
                       synth_args=args.synth_args, eval_windows=_parse_window_specs(args.eval_windows),
                       world_command=args.world_command, tokenizer_command=args.tokenizer_command,
                       world_wall_minutes=args.world_wall_minutes, tokenizer_wall_minutes=args.tokenizer_wall_minutes,
                       force=args.force, device=args.device, progress=not args.no_progress,
                       argv=_export_argv(args, data))
    from occtens.eval.tables import fmt

    for fig in m["figures"]:
        r, f, pl = fig["recon"], fig["forecast"], fig["planning"]

        def at(d: dict[str, Any], key: str, digits: int = 2) -> str:
            return " / ".join(fmt(d[f"{key}_{h}"], digits) for h in ("1s", "2s", "3s"))

        print(f"[{fig['num_windows']} windows, {fig['num_frames']} frames] recon mIoU {fmt(r['miou'])} IoU "
              f"{fmt(r['iou'])}; forecast mIoU {at(f, 'miou')}, IoU {at(f, 'iou')}; planning L2 "
              f"{at(pl, 'l2_at', 3)} m ({fig['seconds']:.0f} s)")
    print(f"wrote {Path(args.out) / MANIFEST_FILE} ({m['total_bytes'] / 1e6:.1f} MB of weights)")
    return 0
