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

__all__ = ["save_pretrained", "load_pretrained_config", "load_pretrained_state", "CheckpointError", "load_pretrained_extra"]

C = TypeVar("C")

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
NO_CHECKSUM_WARNING = "has no config checksum (saved by an older version): its fields are not verified"


class CheckpointError(ValueError):
    """A checkpoint folder that is missing, truncated, or does not match what is asked of it."""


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
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{wpath}: weights do not fit the model: {e}") from None
    return model
