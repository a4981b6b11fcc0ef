"""Shipped weights: a trained world model inside the repository, with the record that vouches for it.

``weights/<name>/`` (``cpu``: the CPU presets' tokenizer and world model trained on the synthetic
world) is an ordinary world-run export (:class:`occtens.runs.WorldRun`), so
``occtens.world.load_predictor(folder, grid)`` and ``occtens eval ... --predictor weights/cpu`` take
it as they take a run folder::

    config.json + model.safetensors      the TENSFormer (float32, as trained)
    motion_tokenizer.json                the motion tokenizer of its pose tokens
    tokenizer/config.json + model.safetensors   the scene tokenizer it was trained on
    run.json                             the world run's own record (argv, preset, data)
    MANIFEST.json                        this package's record, written last

``MANIFEST.json`` holds the SHA-256 and size of every other file (:func:`verify_shipped` refuses
a missing, changed or unexpected file, naming it), how the weights were made (the exact
``occtens synth`` / ``index`` / ``train`` commands, presets and overrides, the resolved configs,
step counts and training times, read from the runs' own ``run.json``, ``train_config.json`` and
``metrics.csv``), and the figures measured with the shipped files on the synthetic val split
with the existing evaluation code: recon mIoU / IoU, forecast mIoU / IoU at 1 / 2 / 3 s with the
model's own poses, planning L2 at 1 / 2 / 3 s, and the tolerance within which a re-measurement
must agree (:data:`TOLERANCE`).

A figure set names what it was measured on: ``"all"`` windows / frames of the split, or a
deterministic subset (:func:`occtens.eval.api.spread_positions`, recorded as the exact
``[scene, start]`` windows and ``[scene, token]`` frames), so the slow test can re-measure the
smallest set in minutes on data it synthesizes itself (only the val scenes the set needs: a
synthetic val world depends on the seed and its index only).

``occtens export-weights --world RUN --out weights/cpu --data INDEX --synth-args "--seed 0"``
writes the folder (:func:`export_weights`); :func:`load_shipped` finds and verifies it.

The package does one job per module, and this one loads light: finding and verifying the
weights (here) imports neither the trainer nor the evaluation; the rest is imported on first
use of its names (``from occtens.shipped import export_weights`` works as before):

- :mod:`occtens.shipped.figures`: measuring and comparing figure sets (:func:`evaluate_figures`,
  :func:`compare_figures`, :func:`check_figure_set`, :data:`TOLERANCE`);
- :mod:`occtens.shipped.provenance`: how the runs and the data were made (:func:`run_provenance`,
  :func:`synth_provenance`);
- :mod:`occtens.shipped.export`: writing the folder (:func:`export_weights`, :data:`MAX_TOTAL_BYTES`);
- :mod:`occtens.shipped.cli`: ``occtens export-weights`` (:func:`register`).
"""

from __future__ import annotations

import argparse
import importlib
import os
from pathlib import Path
from typing import Any, Sequence

from occtens.io import is_safe_component
from occtens.pretrained import MANIFEST_FILE, ShippedWeightsError, sha256_file
from occtens.runs import WorldRun

__all__ = [
    "SHIPPED_ROOT", "WEIGHTS_ENV", "MANIFEST_FILE", "EXPORT_FILES", "TOLERANCE", "MAX_TOTAL_BYTES",
    "ShippedWeightsError", "file_records", "verify_shipped", "load_shipped", "evaluate_figures",
    "compare_figures", "check_figure_set", "run_provenance", "synth_provenance", "export_weights", "ExportOptions",
    "register",
]

REPO = Path(__file__).resolve().parents[2]
WEIGHTS_ENV = "OCCTENS_WEIGHTS"  # a folder of shipped weights other than the repository's weights/
SHIPPED_ROOT = REPO / "weights"
# what load_predictor reads, plus the world run's own record; nothing else is exported
EXPORT_FILES = WorldRun.EXPORT_FILES

# the names of the heavier modules, imported when first asked for
_LAZY = {
    "TOLERANCE": "figures", "evaluate_figures": "figures", "compare_figures": "figures",
    "check_figure_set": "figures",
    "run_provenance": "provenance", "synth_provenance": "provenance",
    "export_weights": "export", "ExportOptions": "export", "MAX_TOTAL_BYTES": "export",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


def file_records(folder: str | Path, names: Sequence[str] = EXPORT_FILES) -> dict[str, dict[str, Any]]:
    """{relative name: {"sha256", "bytes"}} of ``names`` under ``folder``."""
    run = WorldRun(folder)
    return {n: {"sha256": sha256_file(run.file(n)), "bytes": run.file(n).stat().st_size} for n in names}


def verify_shipped(folder: str | Path) -> dict[str, Any]:
    """The manifest of ``folder`` after checking every file it lists (present, same size, same
    SHA-256) and that the folder holds no other file; ShippedWeightsError names the first file
    that fails. The check itself is :func:`occtens.pretrained.verify_manifest`, which every weights
    load runs on a folder with a manifest (the CLI's included)."""
    return WorldRun(folder).verify(manifest_required=True)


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
    run = WorldRun(folder)
    if not run.manifest.is_file():
        have = sorted(p.name for p in base.iterdir() if WorldRun(p).manifest.is_file()) if base.is_dir() else []
        raise ShippedWeightsError(f"{run.manifest}: not found; shipped weights in {base}: "
                                  f"{', '.join(have) or 'none'} (`occtens export-weights` writes them)")
    if verify:
        verify_shipped(folder)
    return folder


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``export-weights`` to the ``occtens`` parser (:mod:`occtens.shipped.cli`)."""
    from occtens.shipped.cli import register as add_export_weights

    add_export_weights(sub)
