"""Motion tokenizer: relative ego motion (dx, dy, dtheta) <-> one token (DESIGN 3.2).

Each component is cut into uniform bins over a range (configured, or fitted to the training
motions as robust percentiles); token = ix + iy * V_x + itheta * V_x * V_y; a token decodes to its
bin centres. Motions outside the range are clamped into the edge bins and counted, since a world
model can only ever say what its vocabulary holds: :meth:`MotionTokenizer.round_trip_error` reports
what that costs, per step and as the planning L2 floor at 1 / 2 / 3 s.

Saved as one JSON file (config + fitted ranges), written atomically; loading refuses a file of
another format, version or config.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from occtens.config import ConfigError, from_dict, to_dict
from occtens.io import atomic_write_json
from occtens.tokenizer.config import MotionTokenizerConfig

__all__ = ["MotionTokenizer", "MotionTokenizerError", "compose_trajectory"]

FORMAT = "occtens-motion-tokenizer"
VERSION = 1


class MotionTokenizerError(ValueError):
    """A motion tokenizer file that is unreadable or does not match what is asked of it."""


def compose_trajectory(motions_NT3: np.ndarray) -> np.ndarray:
    """Chain per-step relative motions into positions (N, T, 2) in the frame of the step before the first.

    Step j's motion is frame j's pose in frame j-1's ego frame (contract 3), so
    p_j = p_{j-1} + R(theta_{j-1}) (dx_j, dy_j) and theta_j = theta_{j-1} + dtheta_j.
    """
    m = np.asarray(motions_NT3, dtype=np.float64)
    N, T, _ = m.shape
    pos = np.zeros((N, T, 2))
    p = np.zeros((N, 2))
    th = np.zeros(N)
    for j in range(T):
        c, s = np.cos(th), np.sin(th)
        p = p + np.stack([c * m[:, j, 0] - s * m[:, j, 1], s * m[:, j, 0] + c * m[:, j, 1]], axis=1)
        th = th + m[:, j, 2]
        pos[:, j] = p
    return pos


class MotionTokenizer:
    """Uniform (dx, dy, dtheta) quantizer; ``fit`` it on training motions unless ranges are configured."""

    def __init__(self, cfg: MotionTokenizerConfig, range_min: tuple[float, float, float] | None = None,
                 range_max: tuple[float, float, float] | None = None) -> None:
        cfg.validate()
        self.cfg = cfg
        lo = range_min if range_min is not None else cfg.range_min
        hi = range_max if range_max is not None else cfg.range_max
        self.range_min: np.ndarray | None = None if lo is None else np.asarray(lo, dtype=np.float64)
        self.range_max: np.ndarray | None = None if hi is None else np.asarray(hi, dtype=np.float64)
        if self.range_min is not None:
            self._check_ranges("MotionTokenizer")
        self.num_clamped = np.zeros(3, dtype=np.int64)  # per component, over all encode calls
        self.num_encoded = 0

    # ------------------------------------------------------------------ sizes
    @property
    def vocab_size(self) -> int:
        return self.cfg.vocab_size

    @property
    def fitted(self) -> bool:
        return self.range_min is not None

    @property
    def bin_width(self) -> np.ndarray:
        self._need_ranges()
        return (self.range_max - self.range_min) / np.asarray(self.cfg.num_bins, dtype=np.float64)

    def _need_ranges(self) -> None:
        if self.range_min is None:
            raise MotionTokenizerError("motion tokenizer has no ranges: configure range_min/range_max or call fit()")

    def _check_ranges(self, where: str) -> None:
        for name, r in (("range_min", self.range_min), ("range_max", self.range_max)):
            if r is None or r.shape != (3,) or not np.all(np.isfinite(r)):
                raise MotionTokenizerError(f"{where}: {name} must be 3 finite numbers, got {r}")
        if not np.all(self.range_max > self.range_min):
            raise MotionTokenizerError(f"{where}: range_max {self.range_max} must exceed range_min {self.range_min}")

    # ------------------------------------------------------------------ fitting
    def fit(self, motions: np.ndarray | torch.Tensor) -> "MotionTokenizer":
        """Set the ranges from training motions (..., 3): robust percentiles widened by a margin.

        Ranges given in the config win: then this only checks there is data and returns.
        """
        m = _as_numpy(motions).reshape(-1, 3)
        m = m[np.all(np.isfinite(m), axis=1)]
        if m.shape[0] == 0:
            raise MotionTokenizerError("fit: no finite motions to fit the ranges to (empty training split?)")
        if self.cfg.range_min is not None:
            return self
        p = self.cfg.fit_percentile
        lo = np.percentile(m, p, axis=0)
        hi = np.percentile(m, 100.0 - p, axis=0)
        span = hi - lo
        # a component that never varies (e.g. a straight-driving toy set) still needs a non-empty range;
        # spans below a micrometre / microradian are float noise (e.g. 1e-17 from pose round trips)
        flat = ~(span > 1e-6)
        half = np.maximum(np.abs(lo), 1e-3) / 2
        lo, hi = np.where(flat, lo - half, lo), np.where(flat, hi + half, hi)
        span = hi - lo
        self.range_min = lo - self.cfg.fit_margin * span
        self.range_max = hi + self.cfg.fit_margin * span
        self._check_ranges("fit")
        return self

    # ------------------------------------------------------------------ tokens
    def bins(self, motions: np.ndarray | torch.Tensor) -> np.ndarray:
        """(..., 3) motions -> (..., 3) int64 bin indices (clamped into range, and counted)."""
        self._need_ranges()
        m = _as_numpy(motions).astype(np.float64)
        if m.shape[-1] != 3:
            raise ValueError(f"motions must end in 3 components (dx, dy, dtheta), got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("motions contain NaN or inf")
        V = np.asarray(self.cfg.num_bins)
        u = (m - self.range_min) / (self.range_max - self.range_min) * V
        out = np.floor(u).astype(np.int64)
        clamped = (out < 0) | (out > V - 1)
        # the top edge itself belongs to the last bin, not out of range
        clamped &= ~np.isclose(m, self.range_max)
        self.num_clamped += clamped.reshape(-1, 3).sum(0)
        self.num_encoded += int(np.prod(m.shape[:-1]))
        return np.clip(out, 0, V - 1)

    def encode(self, motions):
        """(..., 3) motions -> (...) long tokens; numpy in -> numpy out, torch in -> torch out."""
        b = self.bins(motions)
        vx, vy, _ = self.cfg.num_bins
        tok = b[..., 0] + b[..., 1] * vx + b[..., 2] * (vx * vy)
        if isinstance(motions, torch.Tensor):
            return torch.from_numpy(tok).to(motions.device)
        return tok

    def split_tokens(self, tokens) -> np.ndarray:
        """(...) tokens -> (..., 3) int64 component bins (ix, iy, itheta)."""
        t = _as_numpy(tokens).astype(np.int64)
        vx, vy, _ = self.cfg.num_bins
        return np.stack([t % vx, (t // vx) % vy, t // (vx * vy)], axis=-1)

    def decode_bins(self, bins) -> np.ndarray:
        """(..., 3) component bins -> (..., 3) float64 bin-centre motions."""
        self._need_ranges()
        b = _as_numpy(bins).astype(np.int64)
        return self.range_min + (b + 0.5) * self.bin_width

    def decode(self, tokens):
        """(...) tokens -> (..., 3) bin-centre motions (float32 tensor for a tensor, float64 array otherwise)."""
        self._need_ranges()
        t = _as_numpy(tokens).astype(np.int64)
        if t.size and (t.min() < 0 or t.max() >= self.vocab_size):
            raise ValueError(f"motion tokens must be in [0, {self.vocab_size}), got {t.min()}..{t.max()}")
        vx, vy, _ = self.cfg.num_bins
        b = np.stack([t % vx, (t // vx) % vy, t // (vx * vy)], axis=-1)
        m = self.range_min + (b + 0.5) * self.bin_width
        if isinstance(tokens, torch.Tensor):
            return torch.from_numpy(m.astype(np.float32)).to(tokens.device)
        return m

    def round_trip_error(self, motions, horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0)) -> dict[str, Any]:
        """What decode(encode(m)) loses: per-step errors and the planning L2 floor.

        ``motions`` is (S, T, 3) (S sequences of T consecutive steps), (T, 3), or a list of
        (T_i, 3) sequences (scenes of different lengths). The floor at h s
        is the mean, over every window start, of the L2 between the trajectory chained from the
        true motions and from the decoded ones, ``h / dt`` steps ahead (accumulated error).
        """
        if isinstance(motions, (list, tuple)):
            seqs = [_as_numpy(s).astype(np.float64) for s in motions]
        else:
            m = _as_numpy(motions).astype(np.float64)
            seqs = [m] if m.ndim == 2 else list(m)
        if not seqs or any(s.ndim != 2 or s.shape[-1] != 3 or s.shape[0] == 0 for s in seqs):
            raise ValueError("motions must be (S, T, 3), (T, 3) or a list of (T_i, 3) sequences, none empty")
        before = self.num_clamped.copy()
        recs = [self.decode(self.encode(s)) for s in seqs]
        clamped = (self.num_clamped - before).tolist()
        err = np.concatenate([r - s for r, s in zip(recs, seqs)], 0)
        xy = np.linalg.norm(err[..., :2], axis=-1)
        th = np.abs(err[..., 2])
        out: dict[str, Any] = {
            "num_steps": int(xy.size),
            "xy_l2_mean": float(xy.mean()),
            "xy_l2_max": float(xy.max()),
            "dtheta_abs_mean": float(th.mean()),
            "dtheta_abs_max": float(th.max()),
            "clamped": {"dx": clamped[0], "dy": clamped[1], "dtheta": clamped[2]},
            "bin_width": self.bin_width.tolist(),
            "planning_l2_floor": {},
        }
        for h in horizons_s:
            n = int(round(h / self.cfg.dt))
            # every window of n steps in every sequence long enough
            starts = [(i, t0) for i, s in enumerate(seqs) if n >= 1 for t0 in range(s.shape[0] - n + 1)]
            if not starts:
                continue
            true_w = np.stack([seqs[i][t0:t0 + n] for i, t0 in starts])
            rec_w = np.stack([recs[i][t0:t0 + n] for i, t0 in starts])
            d = np.linalg.norm(compose_trajectory(true_w)[:, -1] - compose_trajectory(rec_w)[:, -1], axis=-1)
            out["planning_l2_floor"][f"{h:g}s"] = float(d.mean())
        return out

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict[str, Any]:
        self._need_ranges()
        return {"format": FORMAT, "version": VERSION, "config": to_dict(self.cfg),
                "range_min": self.range_min.tolist(), "range_max": self.range_max.tolist()}

    def save(self, path: str | Path) -> Path:
        return atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path, expected_config: MotionTokenizerConfig | None = None) -> "MotionTokenizer":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise MotionTokenizerError(f"{path}: motion tokenizer file not found") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise MotionTokenizerError(f"{path}: unreadable ({e})") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise MotionTokenizerError(f"{path}: not an {FORMAT} file")
        if d.get("version") != VERSION:
            raise MotionTokenizerError(f"{path}: version {d.get('version')!r}, this code reads {VERSION}")
        try:
            cfg = from_dict(MotionTokenizerConfig, d["config"])
        except (ConfigError, KeyError) as e:
            raise MotionTokenizerError(f"{path}: bad config ({e})") from None
        if expected_config is not None and to_dict(cfg) != to_dict(expected_config):
            a, b = to_dict(cfg), to_dict(expected_config)
            diff = sorted(k for k in a if a[k] != b.get(k))
            raise MotionTokenizerError(f"{path}: saved motion tokenizer config differs from the expected one in {diff}")
        try:
            lo = np.asarray(d["range_min"], dtype=np.float64)
            hi = np.asarray(d["range_max"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise MotionTokenizerError(f"{path}: missing or bad ranges ({e})") from None
        tok = cls(cfg)
        tok.range_min, tok.range_max = lo, hi
        tok._check_ranges(str(path))
        return tok


def _as_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)

