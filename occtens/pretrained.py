"""Weights saved beside their config: ``RUN/config.json`` + ``RUN/model.safetensors``.

``config.json`` records the config's kind and fields, plus the SHA-256 and size of the weights
file, so that loading refuses a config that does not match the model and a truncated or swapped
weights file, instead of loading something that runs but is wrong.

The config is tied to its weights too: ``checksum`` is the SHA-256 of the kind, the config fields
and the weights entry as saved, so editing e.g. ``scales`` or ``beta`` in ``config.json`` (which
changes what the model computes without changing any tensor shape) is refused. A config whose
fields give other tensor shapes than the weights is refused by the strict load. The weights file
must be a plain file name inside the folder. Folders saved before the checksum existed load
with a warning (:data:`NO_CHECKSUM_WARNING`), so that earlier runs stay usable.

Every weights load of the project (the CLI's ``forecast`` / ``eval --predictor`` / ``eval recon
--checkpoint``, the Python loaders, the demo) ends in :func:`load_pretrained_state`, so the checks
live here, once: the ``MANIFEST.json`` of a shipped-weights folder (the folder's own,
or its parent's for the tokenizer inside one) is verified file by file (:func:`verify_manifest`),
the weights must match ``config.json``, every tensor must be finite (a NaN weight runs and gives
plausible but wrong figures, so it is refused naming the tensor), and a state dict that does not
fit the model is summarised in one line (counts and the first keys with shapes) rather than
torch's listing of every key.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from occtens.config import ConfigError, from_dict, to_dict
from occtens.io import atomic_write_bytes, atomic_write_json, is_safe_component, read_json
from occtens.runs import CONFIG_FILE, MANIFEST_FILE, WEIGHTS_FILE  # the file names of a model folder

__all__ = ["save_pretrained", "load_pretrained_config", "load_pretrained_state", "CheckpointError", "load_pretrained_extra",
           "ShippedWeightsError", "MANIFEST_FILE", "MANIFEST_FORMAT", "MANIFEST_VERSION", "sha256_file",
           "read_manifest", "verify_manifest", "covering_manifest", "check_finite", "state_mismatch"]

C = TypeVar("C")

NO_CHECKSUM_WARNING = "has no config checksum (saved by an older version): its fields are not verified"


MANIFEST_FORMAT = "occtens-shipped-weights"
MANIFEST_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint folder that is missing, truncated, or does not match what is asked of it."""


class ShippedWeightsError(CheckpointError):
    """A shipped-weights folder that is missing, incomplete or not what its MANIFEST.json records."""


# ---------------------------------------------------------------------------------------- manifest
def sha256_file(path: Path) -> str:
    """SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_manifest(folder: str | Path) -> dict[str, Any]:
    """``folder/MANIFEST.json``, its structure checked (not yet its files: :func:`verify_manifest`)."""
    folder = Path(folder)
    path = folder / MANIFEST_FILE
    m = read_json(path, "shipped-weights manifest", ShippedWeightsError,
                  missing_msg=f"not found (is {folder} a shipped-weights folder? `occtens export-weights` writes it)")
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT or not isinstance(m.get("files"), dict):
        raise ShippedWeightsError(f"{path}: not an occtens shipped-weights manifest "
                                  f"(format {MANIFEST_FORMAT!r} with 'files')")
    if m.get("version") != MANIFEST_VERSION:
        raise ShippedWeightsError(f"{path}: manifest version {m.get('version')!r}, this occtens reads "
                                  f"{MANIFEST_VERSION}")
    return m


def verify_manifest(folder: str | Path) -> dict[str, Any]:
    """The manifest of ``folder`` after checking every file it lists (a plain relative name inside
    the folder, present, same size, same SHA-256) and that the folder holds no other file;
    ShippedWeightsError names the first file that fails."""
    folder = Path(folder)
    m = read_manifest(folder)
    where = folder / MANIFEST_FILE
    for name, rec in m["files"].items():
        parts = Path(name).parts
        if not parts or Path(name).is_absolute() or not all(is_safe_component(c) for c in parts):
            raise ShippedWeightsError(f"{where}: lists {name!r}, not a file name inside {folder}")
        if not isinstance(rec, dict):
            raise ShippedWeightsError(f"{where}: the record of {name!r} is not a mapping of sha256 and bytes")
        path = folder / name
        if not path.is_file():
            raise ShippedWeightsError(f"{path}: missing (listed in {where})")
        size = path.stat().st_size
        if size != rec.get("bytes"):
            raise ShippedWeightsError(f"{path}: {size} bytes, {where} records {rec.get('bytes')} "
                                      "(truncated or replaced)")
        sha = sha256_file(path)
        if sha != rec.get("sha256"):
            raise ShippedWeightsError(f"{path}: SHA-256 {sha[:12]}..., {where} records "
                                      f"{str(rec.get('sha256'))[:12]}... (the file was changed)")
    listed = set(m["files"]) | {MANIFEST_FILE}
    extra = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()
                   and str(p.relative_to(folder)) not in listed)
    if extra:
        raise ShippedWeightsError(f"{folder / extra[0]}: not listed in {where} "
                                  f"({len(extra)} unlisted file(s)); the folder holds exactly what it records")
    return m


def covering_manifest(run_dir: str | Path) -> Path | None:
    """The folder whose MANIFEST.json vouches for the model folder ``run_dir``: ``run_dir`` itself
    when it holds one, or its parent when the parent's manifest lists files under ``run_dir``
    (the tokenizer copy inside a shipped world model); None for a plain run folder."""
    run_dir = Path(run_dir)
    if (run_dir / MANIFEST_FILE).exists():
        return run_dir  # a run folder never holds one: whatever it is, it is verified
    parent = run_dir.resolve().parent
    if (parent / MANIFEST_FILE).is_file():
        try:  # another program's MANIFEST.json beside a run folder is none of ours
            m = json.loads((parent / MANIFEST_FILE).read_text())
        except (OSError, ValueError):
            return parent  # unreadable: verify_manifest says so, naming it
        if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT:
            return None
        files = m.get("files")
        prefix = run_dir.resolve().name + "/"
        if not isinstance(files, dict) or any(str(n).startswith(prefix) for n in files):
            return parent
    return None


# ---------------------------------------------------------------------------------------- tensors
def check_finite(state: dict[str, torch.Tensor], path: Path, model: torch.nn.Module | None = None) -> None:
    """Refuse a state dict with a NaN or inf in any floating tensor, naming the first such tensor
    (a parameter or a buffer of ``model``), how many values it holds and how many tensors are hit."""
    bad = []
    for k, v in state.items():
        if v.is_floating_point() or v.is_complex():
            n = int((~torch.isfinite(v)).sum())
            if n:
                bad.append((k, n, v.numel()))
    if not bad:
        return
    k, n, total = bad[0]
    buffers = {name for name, _ in model.named_buffers()} if model is not None else set()
    what = "buffer" if k in buffers else "parameter"
    more = f" ({len(bad) - 1} more tensor(s) hold some too)" if len(bad) > 1 else ""
    raise CheckpointError(f"{path}: {what} {k} holds {n} non-finite value(s) (NaN or inf) of {total}{more}: "
                          "the weights are broken (a diverged training or a damaged file)")


def _shape(t: Any) -> str:
    return str(tuple(t.shape))


def state_mismatch(state: dict[str, torch.Tensor], model: torch.nn.Module) -> str | None:
    """One line on how ``state`` does not fit ``model`` (strict load): how many keys are missing,
    unexpected or of another shape, with the first two of each (and their shapes); None when it fits."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shaped = [k for k in own if k in state and tuple(own[k].shape) != tuple(state[k].shape)]
    if not (missing or unexpected or shaped):
        return None
    parts = []
    if shaped:
        ex = "; ".join(f"{k}: file {_shape(state[k])}, model {_shape(own[k])}" for k in shaped[:2])
        parts.append(f"{len(shaped)} of another shape (e.g. {ex})")
    if missing:
        ex = ", ".join(f"{k} {_shape(own[k])}" for k in missing[:2])
        parts.append(f"{len(missing)} missing from the file (e.g. {ex})")
    if unexpected:
        ex = ", ".join(f"{k} {_shape(state[k])}" for k in unexpected[:2])
        parts.append(f"{len(unexpected)} unexpected (e.g. {ex})")
    return "; ".join(parts)


def save_pretrained(out_dir: str | Path, model: torch.nn.Module, config: Any, kind: str | None = None,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write the weights, then the config that vouches for them (so a crash between leaves no valid pair)."""
    out_dir = Path(out_dir)
    state: dict[str, torch.Tensor] = {}
    seen: set[tuple[int, torch.device]] = set()
    for k, v in model.state_dict().items():
        v = v.detach()
        key = (v.untyped_storage().data_ptr(), v.device)
        # safetensors refuses tensors that share memory (tied embeddings: the world model's occupancy head is
        # its token embedding); the file stores each name's own copy and loading ties them again
        state[k] = (v.clone() if key in seen else v).contiguous().cpu()
        seen.add(key)
    blob = st_save(state)
    atomic_write_bytes(out_dir / WEIGHTS_FILE, blob)
    meta = {
        "kind": kind or type(config).__name__,
        "config": to_dict(config),
        "weights": {"file": WEIGHTS_FILE, "sha256": hashlib.sha256(blob).hexdigest(), "bytes": len(blob)},
        "extra": extra or {},
    }
    meta["checksum"] = _config_checksum(meta)
    atomic_write_json(out_dir / CONFIG_FILE, meta)
    return out_dir


def _config_checksum(meta: dict[str, Any]) -> str:
    """SHA-256 of what config.json vouches for: kind, config fields and the weights entry."""
    vouched = {k: meta[k] for k in ("kind", "config", "weights")}
    return hashlib.sha256(json.dumps(vouched, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _read_meta(run_dir: Path, kind: str | None) -> dict[str, Any]:
    """config.json, checked: its structure, its ``kind`` (when given), then its checksum."""
    path = run_dir / CONFIG_FILE
    meta = read_json(path, "model config", CheckpointError,
                     missing_msg=f"not found (is {run_dir} a saved model folder?)")
    if not isinstance(meta, dict) or not {"kind", "config", "weights"} <= set(meta):
        raise CheckpointError(f"{path}: not an occtens model config (needs kind, config, weights)")
    w = meta["weights"]
    if (not isinstance(meta["config"], dict) or not isinstance(w, dict) or not isinstance(w.get("file"), str)
            or not isinstance(w.get("sha256"), str) or type(w.get("bytes")) is not int):
        raise CheckpointError(f"{path}: malformed: 'config' must be a mapping and 'weights' a mapping of "
                              "file (str), sha256 (str), bytes (int)")
    if not is_safe_component(w["file"]):
        raise CheckpointError(f"{path}: weights file {w['file']!r} is not a file name inside {run_dir}")
    if kind is not None and meta["kind"] != kind:
        raise CheckpointError(f"{path}: holds a {meta['kind']!r} model, expected {kind!r}")
    if "checksum" not in meta:
        warnings.warn(f"{path}: {NO_CHECKSUM_WARNING}", stacklevel=3)
    elif meta["checksum"] != _config_checksum(meta):
        raise CheckpointError(f"{path}: config fields or weights entry were changed after saving "
                              "(checksum differs); the weights were trained with another config")
    return meta


def load_pretrained_extra(run_dir: str | Path, kind: str) -> dict[str, Any]:
    """The ``extra`` record saved beside the weights (e.g. the tokenizer a world model was trained on)."""
    extra = _read_meta(Path(run_dir), kind).get("extra") or {}
    if not isinstance(extra, dict):
        raise CheckpointError(f"{Path(run_dir) / CONFIG_FILE}: 'extra' must be a mapping")
    return extra


def load_pretrained_config(run_dir: str | Path, cls: type[C], kind: str | None = None) -> C:
    """The validated config saved in ``run_dir``; refuses another kind."""
    run_dir = Path(run_dir)
    meta = _read_meta(run_dir, kind or cls.__name__)
    try:
        return from_dict(cls, meta["config"])
    except ConfigError as e:
        raise CheckpointError(f"{run_dir / CONFIG_FILE}: {e}") from None


def load_pretrained_state(run_dir: str | Path, model: torch.nn.Module, config: Any | None = None,
                          kind: str | None = None) -> torch.nn.Module:
    """Load verified weights into ``model`` (strict). If ``config`` is given it must equal the saved one."""
    run_dir = Path(run_dir)
    shipped = covering_manifest(run_dir)
    if shipped is not None:  # before anything of it is read: every file as its record says
        verify_manifest(shipped)
    meta = _read_meta(run_dir, None if config is None else kind or type(config).__name__)
    if config is not None:
        # through the dataclass first: a field added after the checkpoint was written reads as its
        # default (new fields must default to the behaviour that existed before them)
        try:
            saved = to_dict(from_dict(type(config), meta["config"]))
        except ConfigError as e:
            raise CheckpointError(f"{run_dir / CONFIG_FILE}: {e}") from None
        now = to_dict(config)
        if saved != now:
            diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
            raise CheckpointError(
                f"{run_dir / CONFIG_FILE}: saved config differs from the requested one in {diff}"
            )
    wpath = run_dir / meta["weights"]["file"]
    try:
        blob = wpath.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{wpath}: weights file not found") from None
    if len(blob) != meta["weights"]["bytes"] or hashlib.sha256(blob).hexdigest() != meta["weights"]["sha256"]:
        raise CheckpointError(
            f"{wpath}: weights do not match config.json (size {len(blob)} vs {meta['weights']['bytes']} bytes, "
            "or checksum differs): truncated or replaced file"
        )
    try:
        state = st_load(blob)
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"{wpath}: not a readable safetensors file ({e})") from None
    check_finite(state, wpath, model)
    misfit = state_mismatch(state, model)
    if misfit is not None:  # torch's own message lists every key: 15 KB for a width change
        raise CheckpointError(f"{wpath}: weights do not fit the model built from {run_dir / CONFIG_FILE}: "
                              f"{len(state)} tensors in the file, {misfit}")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{wpath}: weights do not fit the model: {first}") from None
    return model
