"""Exporting a trained world run as shipped weights: the files ``load_predictor`` needs, their
figures measured with the copies, and ``MANIFEST.json`` written last (:mod:`occtens.shipped`)."""

from __future__ import annotations

import platform
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch

from occtens.data.index import SceneIndex, input_folders
from occtens.io import atomic_write_bytes, atomic_write_json, prepare_output_folder
from occtens.pretrained import MANIFEST_FORMAT as FORMAT, MANIFEST_VERSION as VERSION
from occtens.pretrained import ShippedWeightsError
from occtens.runs import TokenizerRun, WorldRun
from occtens.shipped import EXPORT_FILES, file_records
from occtens.shipped.figures import TOLERANCE, evaluate_figures
from occtens.shipped.provenance import run_provenance, synth_provenance
from occtens.tokenizer.cache import weights_sha256

__all__ = ["export_weights", "ExportOptions", "MAX_TOTAL_BYTES"]

MAX_TOTAL_BYTES = 60_000_000  # at most about 60 MB of weights in the repository


def _safetensors_dtypes(path: Path) -> list[str]:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        return sorted({str(f.get_slice(k).get_dtype()) for k in f.keys()})


@dataclass
class ExportOptions:
    """How :func:`export_weights` measures the copy, and what it records beside the figures."""

    split: str = "val"  # of the index, measured on
    eval_windows: Sequence[int | None] = (None,)  # one figure set each: None = the whole split, N = N windows + frames
    device: str = "cpu"
    progress: bool = False
    force: bool = False  # replace a non-empty ``out`` whole
    tokenizer_run: str | Path | None = None  # None: the run the world run records
    synth_args: str | None = None  # the `occtens synth` options that wrote the index's data (checked)
    world_command: str | Sequence[str] | None = None  # None: the run records' argv
    tokenizer_command: str | Sequence[str] | None = None
    world_wall_minutes: float | None = None
    tokenizer_wall_minutes: float | None = None
    argv: Sequence[str] | None = None  # the export command, for ``created_by``


def export_weights(world_run: str | Path, out: str | Path, index_path: str | Path,
                   options: ExportOptions | None = None) -> dict[str, Any]:
    """Copy what ``load_predictor`` needs of ``world_run`` into ``out``, measure the figures with
    the copied files (one set per ``options.eval_windows`` entry) and write ``out/MANIFEST.json``
    last (module docstring). Every record that can refuse is read before the minutes of evaluation."""
    opts = options or ExportOptions()
    world_run = Path(world_run)
    world = WorldRun(world_run)
    tok_run, sha, total = _checked_runs(world, opts.tokenizer_run)
    provenance = {"tokenizer": {**run_provenance(tok_run, "tokenizer", opts.tokenizer_command,
                                                 opts.tokenizer_wall_minutes), "weights_sha256": sha},
                  "world": run_provenance(world_run, "world", opts.world_command, opts.world_wall_minutes)}
    index = SceneIndex.load(index_path)
    data = synth_provenance(index, index_path, opts.synth_args)
    out = prepare_output_folder(out, opts.force, inputs=(world_run, tok_run, index_path),
                                folders=input_folders(index_path))
    for name in EXPORT_FILES:
        atomic_write_bytes(out / name, world.file(name).read_bytes())
    files = file_records(out)
    figures = _figure_sets(out, index, opts)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "name": out.name,
        "created_by": "occtens " + shlex.join(list(opts.argv)) if opts.argv is not None else None,
        "files": files,
        "total_bytes": total,
        "dtypes": {n: _safetensors_dtypes(out / n) for n in files if n.endswith(".safetensors")},
        **provenance,
        "data": data,
        "evaluation": {"device": opts.device, "sampling": "greedy", "torch": torch.__version__,
                       "threads": torch.get_num_threads(), "python": platform.python_version(),
                       "machine": platform.machine(),
                       "code": "occtens.shipped.evaluate_figures (occtens.eval.api.evaluate, "
                               "occtens.eval.recon.evaluate_recon)"},
        "figures": figures,
        "tolerance": {**TOLERANCE, "rule": "|re-measured - recorded| <= tolerance for each figure listed "
                                           "(mIoU / IoU in percentage points, L2 in metres), on the recorded "
                                           "windows and frames of a figure set"},
    }
    atomic_write_json(WorldRun(out).manifest, manifest)
    return manifest


def _checked_runs(world: WorldRun, tokenizer_run: str | Path | None) -> tuple[Path, str, int]:
    """(the tokenizer run, its weights' checksum, the bytes to export) once the world run is whole,
    its tokenizer run is the one it trained with, and its files fit the repository."""
    world_run = world.path
    missing = world.missing(EXPORT_FILES)
    if missing:
        raise ShippedWeightsError(f"{world.file(missing[0])}: not found (is {world_run} a trained world run?)")
    record = world.tokenizer_record()
    tok_run = Path(tokenizer_run) if tokenizer_run is not None else Path(str(record.get("source", "")))
    tok = TokenizerRun(tok_run)
    if not tok.run_record.is_file():
        raise ShippedWeightsError(f"{tok.run_record}: the tokenizer run {world_run} was trained on is not "
                                  "there; pass --tokenizer-run")
    sha = weights_sha256(tok.load())
    if sha != record.get("weights_sha256"):
        raise ShippedWeightsError(f"{tok_run}: its tokenizer (weights {sha[:12]}) is not the one {world_run} was "
                                  f"trained with ({str(record.get('weights_sha256'))[:12]}): it trained on "
                                  "afterwards? pass --tokenizer-run with the run it was")
    total = sum(world.file(name).stat().st_size for name in EXPORT_FILES)
    if total > MAX_TOTAL_BYTES:
        raise ShippedWeightsError(f"{world_run}: {total / 1e6:.1f} MB of weights, more than the "
                                  f"{MAX_TOTAL_BYTES / 1e6:.0f} MB the repository takes")
    return tok_run, sha, total


def _figure_sets(out: Path, index: SceneIndex, opts: ExportOptions) -> list[dict[str, Any]]:
    """One figure set of the copied weights in ``out`` per ``opts.eval_windows`` entry, with how
    many synthetic val worlds (0..k-1) hold its windows and frames."""
    figures = []
    val_order = index.splits.get(opts.split, [])
    for spec in opts.eval_windows:
        fig = evaluate_figures(out, index, opts.split, windows=spec, frames=spec, device=opts.device,
                               progress=opts.progress)
        fig["requested"] = "all" if spec is None else spec
        used = set(val_order) if spec is None else {w[0] for w in fig["windows"]} | {f[0] for f in fig["frames"]}
        fig["synth_val_scenes"] = 1 + max(val_order.index(s) for s in used)
        figures.append(fig)
    return figures
