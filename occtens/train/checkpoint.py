"""Training checkpoints that are either complete and verified, or not checkpoints at all.

Layout under ``RUN_DIR/checkpoints/``::

    step_00000120/state.pt        torch.save of one dict (weights, optimizer, scheduler, RNG, position)
    step_00000120/manifest.json   written *after* state.pt: its byte size and SHA-256
    latest                        the name of the newest complete checkpoint (atomically replaced)

A save writes everything into a hidden temporary folder, fsyncs each file, then renames the folder
to its final name (atomic on POSIX) and only then moves ``latest``. A crash at any point leaves
either the previous checkpoint as ``latest`` or the new one complete; a folder without a manifest,
or whose ``state.pt`` does not match the manifest's size and checksum (truncated, swapped, bit
rot), is refused with :class:`CheckpointError` naming the file - never loaded as valid.

``state.pt`` is read with ``torch.load(weights_only=True)``: plain containers, numbers, strings and
tensors only (RNG states are converted to those), so loading a checkpoint never runs pickled code.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import random
import re
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from occtens.io import atomic_write_text, fsync_dir, read_json
from occtens.pretrained import CheckpointError

__all__ = [
    "CheckpointError",
    "CKPT_FORMAT",
    "save_checkpoint",
    "load_checkpoint",
    "is_checkpoint",
    "checkpoint_model",
    "latest_checkpoint",
    "list_checkpoints",
    "capture_rng_state",
    "restore_rng_state",
]

CKPT_FORMAT = "occtens-train-checkpoint"
CKPT_VERSION = 1
STATE_FILE = "state.pt"
MANIFEST_FILE = "manifest.json"
LATEST_FILE = "latest"
_NAME_RE = re.compile(r"^step_(\d{8,})$")


def _ckpt_name(step: int) -> str:
    return f"step_{step:08d}"


def _sha256(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()


def _write_fsync(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(ckpt_root: str | Path, step: int, state: dict[str, Any], keep: int = 2) -> Path:
    """Write ``state`` as checkpoint ``step`` under ``ckpt_root``; point ``latest`` at it; prune to ``keep``.

    Returns the checkpoint folder. Only complete checkpoints count towards ``keep``; the newest
    one is never pruned.
    """
    root = Path(ckpt_root)
    root.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save({"format": CKPT_FORMAT, "version": CKPT_VERSION, "step": int(step), **state}, buf)
    blob = buf.getvalue()
    name = _ckpt_name(step)
    final = root / name
    tmp = root / f".{name}.tmp-{os.getpid()}-{time.monotonic_ns()}"
    tmp.mkdir()
    try:
        _write_fsync(tmp / STATE_FILE, blob)
        manifest = {
            "format": CKPT_FORMAT,
            "version": CKPT_VERSION,
            "step": int(step),
            "files": {STATE_FILE: {"bytes": len(blob), "sha256": _sha256(blob)}},
        }
        _write_fsync(tmp / MANIFEST_FILE, (json.dumps(manifest, indent=1) + "\n").encode())
        fsync_dir(tmp)
        if final.exists():  # re-saving a step (e.g. a resumed run that stops at once): replace it
            old = root / f".{name}.old-{os.getpid()}-{time.monotonic_ns()}"
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(root)
    atomic_write_text(root / LATEST_FILE, name + "\n")
    _prune(root, keep, protect=name)
    return final


def list_checkpoints(ckpt_root: str | Path) -> list[tuple[int, Path]]:
    """(step, folder) of the folders that look like complete checkpoints (manifest present), by step."""
    root = Path(ckpt_root)
    if not root.is_dir():
        return []
    out = []
    for p in root.iterdir():
        m = _NAME_RE.match(p.name)
        if m and p.is_dir() and (p / MANIFEST_FILE).is_file():
            out.append((int(m.group(1)), p))
    return sorted(out)


def _prune(root: Path, keep: int, protect: str) -> None:
    ckpts = list_checkpoints(root)
    for _, p in ckpts[: max(0, len(ckpts) - keep)]:
        if p.name != protect:
            shutil.rmtree(p, ignore_errors=True)
    # leftovers of interrupted saves are never checkpoints (one writer per run: rank 0)
    for p in root.iterdir():
        if p.name.startswith(".step_") and (".tmp-" in p.name or ".old-" in p.name):
            shutil.rmtree(p, ignore_errors=True)


def latest_checkpoint(ckpt_root: str | Path) -> Path | None:
    """The folder ``latest`` names, or None when the run has no checkpoint yet.

    Refuses (CheckpointError) a ``latest`` that names a missing folder, rather than silently
    falling back to an older state.
    """
    root = Path(ckpt_root)
    lf = root / LATEST_FILE
    if not lf.is_file():
        if list_checkpoints(root):
            raise CheckpointError(
                f"{lf}: missing although {root} holds checkpoints; pass one explicitly with --resume-from"
            )
        return None
    name = lf.read_text().strip()
    if not _NAME_RE.match(name):
        raise CheckpointError(f"{lf}: does not name a checkpoint folder (got {name!r})")
    path = root / name
    if not path.is_dir():
        raise CheckpointError(f"{lf}: names {name}, which does not exist in {root}")
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read and verify a checkpoint folder; refuses incomplete or corrupted ones."""
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: checkpoint folder not found")
    mpath = path / MANIFEST_FILE
    manifest = read_json(mpath, "checkpoint manifest", CheckpointError,
                         missing_msg=f"missing - {path} is an incomplete checkpoint (its save was interrupted)")
    if not isinstance(manifest, dict) or manifest.get("format") != CKPT_FORMAT:
        raise CheckpointError(f"{mpath}: not an occtens training checkpoint manifest")
    if manifest.get("version") != CKPT_VERSION:
        raise CheckpointError(f"{mpath}: checkpoint version {manifest.get('version')!r}, expected {CKPT_VERSION}")
    want = manifest.get("files", {}).get(STATE_FILE)
    if not isinstance(want, dict) or "bytes" not in want or "sha256" not in want:
        raise CheckpointError(f"{mpath}: does not record {STATE_FILE}'s size and checksum")
    spath = path / STATE_FILE
    try:
        blob = spath.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{spath}: missing (the manifest lists it)") from None
    if len(blob) != want["bytes"]:
        raise CheckpointError(
            f"{spath}: {len(blob)} bytes but the manifest records {want['bytes']}: truncated or replaced checkpoint"
        )
    if _sha256(blob) != want["sha256"]:
        raise CheckpointError(f"{spath}: SHA-256 differs from the manifest's: corrupted or replaced checkpoint")
    try:
        state = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a bad pickle
        raise CheckpointError(f"{spath}: not a readable checkpoint ({e})") from None
    if not isinstance(state, dict) or state.get("format") != CKPT_FORMAT or state.get("step") != manifest.get("step"):
        raise CheckpointError(f"{spath}: content does not match its manifest (format or step)")
    return state


def is_checkpoint(path: str | Path) -> bool:
    """True when ``path`` is a training checkpoint folder (``RUN/checkpoints/step_N``): it holds a
    manifest.json of this format (complete or not: :func:`load_checkpoint` decides that)."""
    mpath = Path(path) / MANIFEST_FILE
    if not mpath.is_file():
        return False
    try:
        return json.loads(mpath.read_text()).get("format") == CKPT_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def checkpoint_model(path: str | Path, stage: str) -> tuple[dict[str, Any], dict[str, torch.Tensor], int]:
    """(model config as saved, model state_dict, step) of a verified checkpoint of ``stage``.

    Lets a mid-run checkpoint be evaluated without waiting for the run's export; a checkpoint of
    another stage, or one without a saved model config, is refused naming the folder."""
    state = load_checkpoint(path)
    if state.get("stage") != stage:
        raise CheckpointError(f"{path}: a checkpoint of the {state.get('stage')!r} stage, not of {stage!r}")
    if not isinstance(state.get("model_config"), dict) or not isinstance(state.get("model"), dict):
        raise CheckpointError(f"{path}: the checkpoint holds no model config or model weights")
    return state["model_config"], state["model"], int(state["step"])


# ---- RNG state, as plain containers + tensors so that weights_only loading accepts it ----


def capture_rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """Python, numpy, torch (CPU) and, on CUDA, this device's generator state."""
    np_state = np.random.get_state(legacy=True)  # ('MT19937', keys uint32[624], pos, has_gauss, cached_gaussian)
    out: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {
            "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64).copy()),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "torch": torch.get_rng_state(),
    }
    if device is not None and device.type == "cuda":
        out["cuda"] = torch.cuda.get_rng_state(device)
    return out


def restore_rng_state(state: dict[str, Any], device: torch.device | None = None) -> None:
    """Inverse of :func:`capture_rng_state`."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state(
        ("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    torch.set_rng_state(state["torch"])
    if device is not None and device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)
