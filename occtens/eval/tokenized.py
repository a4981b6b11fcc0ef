"""Baselines passed through a scene tokenizer: ``tokenized:ego-warp-cv`` = decode(encode(ego-warp-cv)).

Why: a world model generates every frame through its tokenizer, so the best it can do by copying
the warp prior it is given (the last frame re-rendered from the new pose) is the exact warp passed
through that tokenizer. ``tokenized:ego-warp-cv`` (own poses) and ``tokenized:ego-warp-gt`` (GT poses)
are that reference: the gap between a warp and its tokenized row is what the tokenizer alone costs
a perfectly moved scene, and a model below its tokenized warp adds nothing to what it is given.

:class:`ThroughTokenizer` wraps any predictor: its ``occ`` (B, F, X, Y, Z) is replaced by
decode(encode(occ)) frame by frame, its trajectory, motion and pose kind kept.
:func:`resolve_tokenizer_dir` takes a tokenizer folder or a world-model run (then the run's own
copy of its tokenizer, ``RUN/tokenizer``: the tokenizer the model generates through).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from occtens.grid import GridSpec

__all__ = ["PREFIX", "ThroughTokenizer", "resolve_tokenizer_dir", "is_tokenized", "make_tokenized"]

PREFIX = "tokenized:"
_WORLD_TOKENIZER_DIR = "tokenizer"  # occtens.world.predictor.TOKENIZER_DIR: a world run's copy


def is_tokenized(name: str) -> bool:
    return str(name).startswith(PREFIX)


class ThroughTokenizer:
    """Wraps a predictor: ``occ`` replaced by decode(encode(occ)) per frame (on ``device``), all else kept."""

    def __init__(self, inner: Any, tokenizer: Any, device: str | torch.device = "cpu", name: str | None = None) -> None:
        self.inner = inner
        self.device = torch.device(device)
        self.tok = tokenizer.to(self.device).eval()
        self.name = name or f"{getattr(inner, 'name', type(inner).__name__)}+tokenizer"
        if hasattr(inner, "poses"):
            self.poses = inner.poses
        if hasattr(inner, "needs_occupancy"):
            self.needs_occupancy = inner.needs_occupancy

    @torch.no_grad()
    def _through(self, occ: torch.Tensor) -> torch.Tensor:
        occ = torch.as_tensor(occ)
        flat = occ.reshape(-1, *occ.shape[2:]).to(self.device)
        rec = self.tok.decode_labels(self.tok.indices_to_fhat(self.tok.encode(flat)))
        return rec.reshape(occ.shape).to(device="cpu", dtype=occ.dtype)

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        out = dict(self.inner.predict(batch))
        if "occ" in out:
            out["occ"] = self._through(out["occ"])
        return out


def resolve_tokenizer_dir(path: str | Path) -> Path:
    """A tokenizer folder (``config.json`` + weights) or a world-model run (its ``tokenizer/`` copy)."""
    p = Path(path)
    if (p / _WORLD_TOKENIZER_DIR / "config.json").is_file():
        return p / _WORLD_TOKENIZER_DIR
    if (p / "config.json").is_file():
        return p
    raise ValueError(f"--tokenizer {p}: neither a tokenizer folder (config.json) nor a world-model run "
                     f"({_WORLD_TOKENIZER_DIR}/config.json)")


def make_tokenized(name: str, grid: GridSpec, tokenizer: str | Path | None, device: str = "cpu") -> ThroughTokenizer:
    """``tokenized:BASELINE`` through the tokenizer at ``tokenizer`` (a folder or a world-model run)."""
    from occtens.eval.baselines import BASELINE_NAMES, BASELINES
    from occtens.tokenizer import load_tokenizer

    base = name[len(PREFIX):]
    if base not in BASELINES:
        raise ValueError(f"unknown baseline {base!r} in {name!r}; baselines: {', '.join(BASELINE_NAMES)}")
    if tokenizer is None:
        raise ValueError(f"--predictor {name}: needs --tokenizer (a tokenizer folder or a world-model run, "
                         "whose own tokenizer is then used)")
    tok_dir = resolve_tokenizer_dir(tokenizer)
    tok = load_tokenizer(tok_dir)
    tok.cfg.grid_spec().check_fits(grid, name, f"the tokenizer {tok_dir}")
    return ThroughTokenizer(BASELINES[base](grid), tok, device=device, name=name)
