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
from dataclasses import dataclass, replace
from itertools import groupby, islice
from pathlib import Path
from typing import Any, Iterable, Iterator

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

__all__ = ["tokenize_split", "TokenizeOptions", "load_token_cache", "weights_sha256",
           "load_scene_tokens", "TokenCacheError", "StaleTokenCacheError", "FORMAT", "VERSION"]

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


@dataclass
class TokenizeOptions:
    """How :func:`tokenize_split` runs. Only ``priors`` changes what a cache holds, and ``device``
    is recorded (module docstring); the rest changes how fast it is made, not its bytes."""

    batch_size: int = 4  # frames encoded at once; a batch never holds two scenes
    num_workers: int = 0
    device: str | torch.device = "cpu"
    progress: bool = False
    source: dict[str, Any] | None = None  # recorded in the manifest: what the tokens were made from
    priors: bool = False  # also store each frame's warp prior (a second encode per frame)


@dataclass
class _SplitContext:
    """What every scene of one split is tokenized with."""

    model: Any  # the SceneTokenizer, on ``device``, in eval mode
    motion_tokenizer: Any
    grid: Any
    device: str | torch.device
    idx_dtype: Any  # np.int16, or np.int32 for a codebook above 32768 codes
    empty: list[np.ndarray] | None  # with priors: the all-free grid's tokens [(1, s_k, s_k)], the first frame's


@torch.no_grad()
def tokenize_split(model, index, split: str | None, out_dir: str | Path, motion_tokenizer,
                   options: TokenizeOptions | None = None, **fields: Any) -> dict[str, Any]:
    """Tokenize every frame of ``split`` of ``index`` with ``model`` into ``out_dir``, one scene
    at a time (one loader, batches that never hold two scenes); returns the manifest, written last.

    ``fields``: :class:`TokenizeOptions` fields by name (``batch_size=3, priors=True``), which
    replace those of ``options``.
    """
    opts = replace(options or TokenizeOptions(), **fields)
    out_dir = Path(out_dir)
    cache = TokenCache(out_dir)
    frames = OccFrames(index, split)
    if len(frames) == 0:
        raise ValueError(f"split {split!r} of the index has no frames to tokenize")
    model = model.to(opts.device).eval()
    V = model.cfg.codebook_size
    ctx = _SplitContext(model, motion_tokenizer, index.grid, opts.device,
                        np.int16 if V <= np.iinfo(np.int16).max + 1 else np.int32,
                        [e.cpu().numpy() for e in empty_prior_tokens(model, 1, opts.device)] if opts.priors else None)
    scenes = {s.name: s for s in index.split_scenes(split)}
    entries: list[dict[str, Any]] = []
    for name, batches in _scene_batches(frames, opts):
        arrays = _tokenize_scene(ctx, scenes[name], batches)
        rel = TokenCache.scene_relpath(name)
        atomic_save_npz(out_dir / rel, **arrays)
        entries.append({"name": name, "file": rel, "frames": len(arrays["timestamps"])})
    motion_tokenizer.save(cache.motion_tokenizer)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "split": split,
        "tokenizer": {"config": to_dict(model.cfg), "weights_sha256": weights_sha256(model)},
        "scales": list(model.cfg.scales),
        "codebook_size": V,
        "index_dtype": np.dtype(ctx.idx_dtype).name,
        "precision": "float32",
        "device": str(torch.device(opts.device)),
        "motion_tokenizer": cache.motion_tokenizer.name,
        "motion_vocab_size": motion_tokenizer.vocab_size,
        "priors": bool(opts.priors),
        "num_frames": sum(e["frames"] for e in entries),
        "scenes": entries,
        "data_sha256": split_sha256(index, split),
        "index_sha256": index_sha256(index),
        "source": opts.source or {},
    }
    atomic_write_json(cache.manifest, manifest)
    return manifest


def _scene_batches(frames: OccFrames, opts: TokenizeOptions) -> Iterator[tuple[str, Iterator[dict[str, Any]]]]:
    """(scene name, its frames' batches in time order) for each run of one scene's frames in
    ``frames``, from one loader, so its workers serve every scene. A scene's batches must be
    consumed before the next scene's are asked for."""
    runs = [(name, [i for i, _ in group]) for name, group in
            groupby(enumerate(frames.items), key=lambda item: item[1][0])]
    chunks = [[pos[i:i + opts.batch_size] for i in range(0, len(pos), opts.batch_size)] for _, pos in runs]
    loader = DataLoader(frames, batch_sampler=[c for scene in chunks for c in scene], num_workers=opts.num_workers,
                        collate_fn=collate_frames)
    batches = iter(tqdm(loader, desc="tokenize", unit="batch") if opts.progress else loader)
    for (name, _), scene_chunks in zip(runs, chunks):
        yield name, islice(batches, len(scene_chunks))


def _tokenize_scene(ctx: _SplitContext, scene, batches: Iterable[dict[str, Any]]) -> dict[str, np.ndarray]:
    """The arrays of ``scene``'s cache file (module docstring) from the batches of all its frames,
    in time order (``labels`` (B, X, Y, Z) of :func:`~occtens.data.windows.collate_frames`)."""
    rel = relative_motions(scene.ego2global_array())  # (T, 3) float64
    quantised = ctx.motion_tokenizer.decode_bins(ctx.motion_tokenizer.bins(rel)) if ctx.empty is not None else None
    idx_chunks: list[list[np.ndarray]] = []  # per batch, per scale (B, s_k, s_k)
    prior_chunks: list[list[np.ndarray]] = []
    prev: torch.Tensor | None = None  # (X, Y, Z): the frame before the batch
    T = 0
    for batch in batches:
        labels = batch["labels"].to(ctx.device)
        idx_chunks.append([i.cpu().numpy() for i in ctx.model.encode(labels)])
        if quantised is not None:
            prior_chunks.append(_priors(ctx, labels, prev, quantised[T:T + labels.shape[0]]))
            prev = labels[-1]
        T += labels.shape[0]
    if T != len(scene.frames):
        raise RuntimeError(f"scene {scene.name}: tokenized {T} frames, the index lists {len(scene.frames)}")
    arrays = {f"idx_{k}": np.concatenate(per_scale, 0).astype(ctx.idx_dtype)
              for k, per_scale in enumerate(zip(*idx_chunks))}
    arrays.update({f"prior_{k}": np.concatenate(per_scale, 0).astype(ctx.idx_dtype)
                   for k, per_scale in enumerate(zip(*prior_chunks))})
    motion = rel.astype(np.float32)
    valid = np.ones(T, dtype=bool)
    valid[0] = False
    arrays.update(
        motion=motion, motion_valid=valid,
        motion_tokens=np.asarray(ctx.motion_tokenizer.encode(motion.astype(np.float64)), dtype=np.int32),
        frame_tokens=np.array([f.token for f in scene.frames]),
        timestamps=np.array([f.timestamp for f in scene.frames], dtype=np.int64),
    )
    return arrays


def _priors(ctx: _SplitContext, labels_BXYZ: torch.Tensor, prev_XYZ: torch.Tensor | None,
            motion_B3: np.ndarray) -> list[np.ndarray]:
    """Warp priors [(B, s_k, s_k)] of a batch of one scene's consecutive frames: each frame's
    previous frame (``prev_XYZ`` for the first; None: it is the scene's first frame, whose prior
    is the all-free grid's tokens) re-rendered from its quantised motion ``motion_B3`` and encoded."""
    first = labels_BXYZ[:1] if prev_XYZ is None else prev_XYZ[None]
    prev = torch.cat([first, labels_BXYZ[:-1]])
    out = [t.cpu().numpy() for t in warp_prior_tokens(ctx.model, prev, torch.as_tensor(motion_B3), ctx.grid)]
    if prev_XYZ is None:
        for k in range(len(out)):
            out[k][0] = ctx.empty[k][0]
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
