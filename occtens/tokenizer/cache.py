"""Token cache: every frame of a split tokenized once, for world-model training (``occtens tokenize``).

Layout of ``OUT`` (its paths: :class:`occtens.runs.TokenCache`)::

    OUT/manifest.json            format, version, tokenizer config + weights checksum, scales,
                                 the precision (float32) and device the tokens were made with,
                                 the motion tokenizer file, per scene {name, file, frames}, and
                                 the checksums of the data tokenized (``data_sha256``: the
                                 split's frames and label files, ``index_sha256``: the whole
                                 index; occtens.data.fingerprint)
    OUT/motion_tokenizer.json    the motion tokenizer used (fitted here or copied from --motion)
    OUT/scenes/<scene>.npz       per scene, frames in time order:
        idx_<k>          (T, s_k, s_k) int16 (int32 when V > 32767): scene tokens of scale k (0-based)
        motion           (T, 3) float32 (dx, dy, dtheta) of frame t in frame t-1 (row 0: vs nothing)
        motion_valid     (T,) bool (False at the scene's first frame)
        motion_tokens    (T,) int32 (the first frame's is the token of zero motion)
        frame_tokens     (T,) str sample tokens; timestamps (T,) int64 microseconds
        prior_<k>        (T, s_k, s_k), only in a cache made with ``priors=True`` (manifest
                         ``"priors": true``): the warp prior of each frame (occtens.world.prior),
                         the previous frame re-rendered from this frame's quantised motion and
                         encoded (the first frame's: an all-free grid's tokens)

Every file is written atomically and the manifest last, so a crash leaves either no manifest or
one that lists only complete scene files. :func:`load_token_cache` checks the manifest against
the tokenizer that will consume it and, given the data's checksum, against the data (a cache of
other data, or one made before caches recorded their data, raises :class:`StaleTokenCacheError`).
The tokens are the float32 choices of
:meth:`SceneTokenizer.encode` (autocast off); the device is recorded because float32 results can
differ between devices (CUDA convolutions use TF32 by default), which flips rare near-ties
between two codes.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from occtens.config import to_dict
from occtens.data.fingerprint import index_sha256, split_sha256
from occtens.data.poses import relative_motions
from occtens.data.windows import OccFrames, collate_frames
from occtens.io import atomic_save_npz, atomic_write_json, read_json
from occtens.runs import TokenCache
from occtens.tokenizer.prior import empty_prior_tokens, warp_prior_tokens

__all__ = ["tokenize_split", "load_token_cache", "weights_sha256", "load_scene_tokens", "TokenCacheError",
           "StaleTokenCacheError", "FORMAT", "VERSION"]

FORMAT = "occtens-token-cache"
VERSION = 2  # 1: no precision / device recorded (tokens possibly made under autocast)


class TokenCacheError(ValueError):
    """A token cache folder that is incomplete or was made by another tokenizer."""


class StaleTokenCacheError(TokenCacheError):
    """A complete token cache made from other data than the caller's (or of unknown data)."""

    def __init__(self, message: str, have: str | None, want: str) -> None:
        super().__init__(message)
        self.have, self.want = have, want


def weights_sha256(model) -> str:
    """Checksum of the weights as they are now (identifies the tokenizer that made the tokens)."""
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@torch.no_grad()
def tokenize_split(model, index, split: str | None, out_dir: str | Path, motion_tokenizer,
                   batch_size: int = 4, num_workers: int = 0, device: str | torch.device = "cpu",
                   progress: bool = False, source: dict[str, Any] | None = None, priors: bool = False) -> dict[str, Any]:
    """Tokenize every frame of ``split`` of ``index`` with ``model`` into ``out_dir``; returns the manifest.

    ``priors``: also store each frame's warp prior (module docstring), for a world model with
    ``warp_prior``; it costs a second encode per frame.
    """

    out_dir = Path(out_dir)
    cache = TokenCache(out_dir)
    frames = OccFrames(index, split)
    if len(frames) == 0:
        raise ValueError(f"split {split!r} of the index has no frames to tokenize")
    scenes = {s.name: s for s in index.split_scenes(split)}
    V = model.cfg.codebook_size
    idx_dtype = np.int16 if V <= np.iinfo(np.int16).max + 1 else np.int32
    model = model.to(device).eval()
    loader = DataLoader(frames, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate_frames)
    it = loader
    if progress:

        it = tqdm(loader, desc="tokenize", unit="batch")
    entries: list[dict[str, Any]] = []
    pending: dict[str, list] = {}  # scene -> per-scale lists of (n, s, s) arrays
    pending_prior: dict[str, list] = {}
    order: list[str] = []
    seen: dict[str, int] = {}  # frames of each scene tokenized so far
    last_labels: dict[str, torch.Tensor] = {}
    quantised: dict[str, np.ndarray] = {}  # per scene: relative motions at their bin centres
    empty = [e.cpu().numpy() for e in empty_prior_tokens(model, 1, device)] if priors else None

    def flush(name: str) -> None:
        scene = scenes[name]
        per_scale = pending.pop(name)
        idx = [np.concatenate(chunks, 0).astype(idx_dtype) for chunks in per_scale]
        T = idx[0].shape[0]
        if T != len(scene.frames):
            raise RuntimeError(f"scene {name}: tokenized {T} frames, the index lists {len(scene.frames)}")
        motion = relative_motions(scene.ego2global_array()).astype(np.float32)
        valid = np.ones(T, dtype=bool)
        valid[0] = False
        mtok = np.asarray(motion_tokenizer.encode(motion.astype(np.float64)), dtype=np.int32)
        arrays = {f"idx_{k}": a for k, a in enumerate(idx)}
        if priors:
            arrays.update({f"prior_{k}": np.concatenate(chunks, 0).astype(idx_dtype)
                           for k, chunks in enumerate(pending_prior.pop(name))})
        arrays.update(
            motion=motion, motion_valid=valid, motion_tokens=mtok,
            frame_tokens=np.array([f.token for f in scene.frames]),
            timestamps=np.array([f.timestamp for f in scene.frames], dtype=np.int64),
        )
        for state in (seen, last_labels, quantised):  # the prior state of a finished scene
            state.pop(name, None)
        rel = TokenCache.scene_relpath(name)
        atomic_save_npz(out_dir / rel, **arrays)
        entries.append({"name": name, "file": rel, "frames": T})

    for batch in it:
        labels = batch["labels"].to(device)
        idx = model.encode(labels)
        if priors:
            prior = _batch_priors(model, index.grid, labels, batch["scene"], scenes, seen, last_labels, quantised,
                                  motion_tokenizer, empty)
        for b, name in enumerate(batch["scene"]):
            if name not in pending:
                if order and order[-1] in pending:
                    flush(order[-1])
                pending[name] = [[] for _ in idx]
                pending_prior[name] = [[] for _ in idx]
                order.append(name)
            for k, i in enumerate(idx):
                pending[name][k].append(i[b:b + 1].cpu().numpy())
                if priors:
                    pending_prior[name][k].append(prior[k][b:b + 1])
    for name in list(pending):
        flush(name)

    motion_tokenizer.save(cache.motion_tokenizer)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "split": split,
        "tokenizer": {"config": to_dict(model.cfg), "weights_sha256": weights_sha256(model)},
        "scales": list(model.cfg.scales),
        "codebook_size": V,
        "index_dtype": np.dtype(idx_dtype).name,
        "precision": "float32",
        "device": str(torch.device(device)),
        "motion_tokenizer": cache.motion_tokenizer.name,
        "motion_vocab_size": motion_tokenizer.vocab_size,
        "priors": bool(priors),
        "num_frames": sum(e["frames"] for e in entries),
        "scenes": entries,
        "data_sha256": split_sha256(index, split),
        "index_sha256": index_sha256(index),
        "source": source or {},
    }
    atomic_write_json(cache.manifest, manifest)
    return manifest


def _batch_priors(model, grid, labels_BXYZ: torch.Tensor, names: list[str], scenes: dict, seen: dict[str, int],
                  last_labels: dict[str, torch.Tensor], quantised: dict[str, np.ndarray], motion_tokenizer,
                  empty: list[np.ndarray]) -> list[np.ndarray]:
    """Warp priors [(B, s_k, s_k)] of a batch of frames in scene order (the previous frame may be
    in the batch before); updates the per-scene counters."""
    prev, motion, first = [], [], []
    for b, name in enumerate(names):
        i = seen.get(name, 0)
        if name not in quantised:
            rel = relative_motions(scenes[name].ego2global_array())
            quantised[name] = motion_tokenizer.decode_bins(motion_tokenizer.bins(rel))
        first.append(i == 0)
        prev.append(last_labels[name] if i > 0 else labels_BXYZ[b])
        motion.append(quantised[name][i])
        last_labels[name] = labels_BXYZ[b]
        seen[name] = i + 1
    out = [t.cpu().numpy() for t in warp_prior_tokens(model, torch.stack(prev), torch.as_tensor(np.stack(motion)), grid)]
    for b, f in enumerate(first):
        if f:
            for k in range(len(out)):
                out[k][b] = empty[k][0]
    return out


def load_token_cache(cache_dir: str | Path, model=None, data_sha256: str | None = None) -> dict[str, Any]:
    """The manifest of a token cache; with ``model`` given, refuses tokens made by another tokenizer;
    with ``data_sha256`` (:func:`occtens.data.fingerprint.split_sha256` of the data the caller means)
    refuses tokens of other data, or of unrecorded data, with :class:`StaleTokenCacheError`."""
    cache_dir = Path(cache_dir)
    path = TokenCache(cache_dir).manifest
    m = read_json(path, "token cache manifest", TokenCacheError,
                  missing_msg="not found (run `occtens tokenize` first, or the run did not finish)")
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise TokenCacheError(f"{path}: not an {FORMAT} manifest")
    if m.get("version") != VERSION:
        raise TokenCacheError(f"{path}: token cache version {m.get('version')!r}, this code reads {VERSION} "
                              "(tokens made in float32, precision and device recorded): re-run `occtens tokenize`")
    if model is not None:
        if m["tokenizer"]["config"] != to_dict(model.cfg):
            raise TokenCacheError(f"{path}: tokens were made by a tokenizer with another config")
        if m["tokenizer"]["weights_sha256"] != weights_sha256(model):
            raise TokenCacheError(f"{path}: tokens were made by a tokenizer with other weights")
    for e in m["scenes"]:
        if not (cache_dir / e["file"]).is_file():
            raise TokenCacheError(f"{path}: scene file {e['file']} is missing")
    if data_sha256 is not None and m.get("data_sha256") != data_sha256:
        have = m.get("data_sha256")
        what = (f"made from other data (data checksum {have[:12]}, the data now has {data_sha256[:12]})"
                if isinstance(have, str) else "made before token caches recorded their data (no data checksum)")
        raise StaleTokenCacheError(f"{path}: tokens were {what}", have if isinstance(have, str) else None,
                                   data_sha256)
    return m


def load_scene_tokens(cache_dir: str | Path, entry: dict[str, Any], num_scales: int) -> dict[str, Any]:
    """One scene's arrays: ``idx`` (list of (T, s_k, s_k) int64), motion, motion_tokens, ..."""
    path = Path(cache_dir) / entry["file"]
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise TokenCacheError(f"{path}: unreadable token file ({e})") from None
    try:
        idx = [d.pop(f"idx_{k}").astype(np.int64) for k in range(num_scales)]
    except KeyError as e:
        raise TokenCacheError(f"{path}: missing {e.args[0]}") from None
    d["idx"] = idx
    if "prior_0" in d:
        d["prior"] = [d.pop(f"prior_{k}").astype(np.int64) for k in range(num_scales)]
    return d
