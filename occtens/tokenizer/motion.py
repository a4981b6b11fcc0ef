"""Motion tokenizer: relative ego motion (dx, dy, dtheta) <-> one token (docs/architecture.md: The motion tokenizer).

Each component is cut into ``V`` uniform bins of width ``w`` placed so that zero motion is a bin
centre exactly: bin ``b`` decodes to ``(b - z) * w`` with ``z`` the zero bin, so a stopped or
straight-driving ego decodes to exactly (0, 0, 0) instead of a bias that compounds over the
horizon. ``w`` and ``z`` are the smallest width and its zero bin whose V bins cover the range
(configured, or fitted to the training motions as robust percentiles) widened to contain zero.
One token is the paper's ``ix + iy * V_x + itheta * V_x * V_y``; the world model's factorised pose
heads predict the three component bins (:meth:`MotionTokenizer.split_tokens`,
:meth:`~MotionTokenizer.join_bins`, :meth:`~MotionTokenizer.decode_bins`).

Why uniform bins: the planning floor is dominated by errors that repeat step after step (a
constant speed lands in the same bin every step, so the dx error grows linearly with the
horizon, and a heading error grows the lateral error quadratically), so what matters is the
largest bin width where motions are common; with factorised heads a fine grid (hundreds of bins
per component) costs the world model only a wider softmax per head, and a uniform grid keeps
zero a centre for any range, including asymmetric ones (dx is almost never negative).

Motions outside the covered range are clamped into the edge bins and counted, since a world
model can only ever say what its vocabulary holds: :meth:`MotionTokenizer.round_trip_error`
reports what that costs, per step and as the planning L2 floor at 1 / 2 / 3 s. A *commanded*
motion is the user's, not data: :meth:`MotionTokenizer.check_commands` refuses one outside the
range (naming the step, the component and the range) or, asked to, clips it and says by how much.

Saved as one JSON file (config + bin widths and zero bins), written atomically; loading refuses a
file of another format, version or config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from occtens.config import ConfigError, from_dict, to_dict
from occtens.data.index import SceneIndex
from occtens.data.poses import relative_motions
from occtens.io import atomic_write_json, read_json
from occtens.tokenizer.config import MotionTokenizerConfig

__all__ = ["MotionTokenizer", "MotionTokenizerError", "compose_trajectory", "zero_centred_bins", "split_motions",
           "COMPONENTS", "UNITS"]

FORMAT = "occtens-motion-tokenizer"
VERSION = 2  # 1: bins from range_min, without a centre at zero
COMPONENTS = ("dx", "dy", "dtheta")  # the three motion components, in order
UNITS = ("m", "m", "rad")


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


def split_motions(index: SceneIndex, split: str | None) -> list[np.ndarray]:
    """Per scene of ``split`` with >= 2 frames: the (T - 1, 3) relative ego motions (dx, dy, dtheta)
    of its later frames (row 0 of :func:`relative_motions` is not a motion)."""
    return [relative_motions(scene.ego2global_array())[1:] for scene in index.split_scenes(split)
            if len(scene.frames) >= 2]


def zero_centred_bins(lo: float, hi: float, V: int) -> tuple[float, int]:
    """The narrowest ``V`` equal bins with a centre at 0 that cover ``[min(lo, 0), max(hi, 0)]``.

    Returns ``(w, z)``: bin ``b`` is centred at ``(b - z) * w`` and covers ``(b - z -/+ 0.5) * w``,
    so the bins span ``[-(z + 0.5) w, (V - z - 0.5) w]``. For each zero bin z the width must cover
    both sides, ``w(z) = max(-lo / (z + 0.5), hi / (V - z - 0.5))``; the smallest over z wins
    (ties to the lower z).
    """
    lo, hi = min(float(lo), 0.0), max(float(hi), 0.0)
    if not hi > lo:
        raise ValueError(f"range [{lo}, {hi}] is empty")
    z = np.arange(V, dtype=np.float64)
    w = np.maximum(-lo / (z + 0.5), hi / (V - z - 0.5))
    best = int(np.argmin(w))
    return float(w[best]), best


class MotionTokenizer:
    """Zero-centred uniform (dx, dy, dtheta) quantizer; ``fit`` it on training motions unless ranges are configured."""

    def __init__(self, cfg: MotionTokenizerConfig) -> None:
        cfg.validate()
        self.cfg = cfg
        self.bin_width: np.ndarray | None = None  # (3,) float64
        self.zero_bin: np.ndarray | None = None  # (3,) int64
        if cfg.range_min is not None and cfg.range_max is not None:
            self._set_bins(np.asarray(cfg.range_min, dtype=np.float64), np.asarray(cfg.range_max, dtype=np.float64))
        self.num_clamped = np.zeros(3, dtype=np.int64)  # per component, over all encode calls
        self.num_encoded = 0

    # ------------------------------------------------------------------ sizes
    @property
    def vocab_size(self) -> int:
        return self.cfg.vocab_size

    @property
    def num_bins(self) -> tuple[int, int, int]:
        """(V_x, V_y, V_theta): the sizes of the three factorised pose heads."""
        return self.cfg.num_bins

    @property
    def fitted(self) -> bool:
        return self.bin_width is not None

    @property
    def range_min(self) -> np.ndarray:
        """(3,) lower edge of the first bin of each component (motions below it are clamped)."""
        self._need_bins()
        return -(self.zero_bin + 0.5) * self.bin_width

    @property
    def range_max(self) -> np.ndarray:
        """(3,) upper edge of the last bin of each component (motions above it are clamped)."""
        self._need_bins()
        return (np.asarray(self.num_bins) - self.zero_bin - 0.5) * self.bin_width

    def _need_bins(self) -> None:
        if self.bin_width is None:
            raise MotionTokenizerError("motion tokenizer has no ranges: configure range_min/range_max or call fit()")

    def _set_bins(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Bins that cover [lo, hi] (and zero) per component, zero on a bin centre."""
        wz = [zero_centred_bins(a, b, V) for a, b, V in zip(lo, hi, self.num_bins)]
        self.bin_width = np.array([w for w, _ in wz], dtype=np.float64)
        self.zero_bin = np.array([z for _, z in wz], dtype=np.int64)
        self._check_bins("MotionTokenizer")

    def _check_bins(self, where: str) -> None:
        w, z = self.bin_width, self.zero_bin
        if w is None or w.shape != (3,) or not np.all(np.isfinite(w)) or not np.all(w > 0):
            raise MotionTokenizerError(f"{where}: bin_width must be 3 finite numbers > 0, got {w}")
        if z is None or z.shape != (3,) or np.any(z < 0) or np.any(z >= np.asarray(self.num_bins)):
            raise MotionTokenizerError(f"{where}: zero_bin must be 3 bins within num_bins {self.num_bins}, got {z}")

    # ------------------------------------------------------------------ fitting
    def fit(self, motions: np.ndarray | torch.Tensor) -> "MotionTokenizer":
        """Set the bins from training motions (..., 3): robust percentiles widened by a margin (and to zero).

        Ranges given in the config win: then this only checks there is data and returns.
        """
        m = _as_numpy(motions).reshape(-1, 3)
        m = m[np.all(np.isfinite(m), axis=1)]
        if m.shape[0] == 0:
            raise MotionTokenizerError("fit: no finite motions to fit the ranges to (empty training split?)")
        if self.cfg.range_min is not None:
            return self
        p = self.cfg.fit_percentile
        lo = np.minimum(np.percentile(m, p, axis=0), 0.0)
        hi = np.maximum(np.percentile(m, 100.0 - p, axis=0), 0.0)
        # a component that never moves (e.g. dy of a straight-driving toy set) still needs bins;
        # spans below a micrometre / microradian are float noise (e.g. 1e-17 from pose round trips)
        flat = ~(hi - lo > 1e-6)
        lo, hi = np.where(flat, lo - 1e-3, lo), np.where(flat, hi + 1e-3, hi)
        span = hi - lo
        self._set_bins(lo - self.cfg.fit_margin * span, hi + self.cfg.fit_margin * span)
        return self

    # ------------------------------------------------------------------ tokens
    def bins(self, motions):
        """(..., 3) motions -> (..., 3) int64 bins (nearest centre, clamped into range, and counted);
        numpy in -> numpy out, torch in -> torch out (on the motions' device)."""
        b = self._bins(motions)
        return torch.from_numpy(b).to(motions.device) if isinstance(motions, torch.Tensor) else b

    def _bins(self, motions: np.ndarray | torch.Tensor) -> np.ndarray:
        self._need_bins()
        m = _as_numpy(motions).astype(np.float64)
        if m.shape[-1] != 3:
            raise ValueError(f"motions must end in 3 components (dx, dy, dtheta), got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("motions contain NaN or inf")
        V = np.asarray(self.num_bins)
        u = m / self.bin_width + self.zero_bin  # in bin units; bin b covers [b - 0.5, b + 0.5)
        clamped = self.outside(m)
        self.num_clamped += clamped.reshape(-1, 3).sum(0)
        self.num_encoded += int(np.prod(m.shape[:-1]))
        return np.clip(np.floor(u + 0.5).astype(np.int64), 0, V - 1)

    def outside(self, motions) -> np.ndarray:
        """(..., 3) bool: the values outside [range_min, range_max], which :meth:`bins` clamps into an
        edge bin (a value on the outer edge, up to float rounding, is inside; NaN is not outside)."""
        self._need_bins()
        m = _as_numpy(motions).astype(np.float64)
        tol = 1e-9 * self.bin_width  # in metres / radians, so a huge value cannot overflow
        return (m < self.range_min - tol) | (m > self.range_max + tol)

    def check_commands(self, motions_F3, where: str, clip: bool = False,
                       hint: str = "pass --clip-commands to clip") -> tuple[np.ndarray, list[dict[str, Any]]]:
        """Commanded motions (F, 3) that this tokenizer can say exactly as asked, or refused.

        A value outside the range would be clamped into an edge bin without a word (a 1e9 m step
        becomes the largest dx bin), so it is a ValueError naming ``where``, the first such step
        (1-based) and component, the allowed range and ``hint``. With ``clip=True`` the values are
        clipped to the range instead; returns (the motions, one record per clipped value:
        ``{"step", "component", "commanded", "clipped_to", "by"}``), the records empty when nothing
        was outside.
        """
        m = np.array(_as_numpy(motions_F3), dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3:
            raise ValueError(f"{where}: commanded motions must be (steps, 3), got shape {m.shape}")
        bad = np.argwhere(self.outside(m))
        if bad.size == 0:
            return m, []
        lo, hi = self.range_min, self.range_max
        if not clip:
            t, c = (int(x) for x in bad[0])
            more = f" ({len(bad) - 1} more value(s) outside)" if len(bad) > 1 else ""
            raise ValueError(f"{where}: step {t + 1} {COMPONENTS[c]} = {m[t, c]:g} {UNITS[c]} is outside the motion "
                             f"tokenizer's range [{lo[c]:.3g}, {hi[c]:.3g}] {UNITS[c]}{more}; {hint}")
        out = np.clip(m, lo, hi)
        records = [{"step": int(t) + 1, "component": COMPONENTS[c], "commanded": float(m[t, c]),
                    "clipped_to": float(out[t, c]), "by": float(m[t, c] - out[t, c])} for t, c in bad]
        return out, records

    def join_bins(self, bins):
        """(..., 3) component bins -> (...) tokens ``ix + iy * V_x + itheta * V_x * V_y`` (numpy or torch, int64)."""
        self._check_bin_range(bins)
        vx, vy, _ = self.num_bins
        return bins[..., 0] + bins[..., 1] * vx + bins[..., 2] * (vx * vy)

    def split_tokens(self, tokens):
        """(...) tokens -> (..., 3) int64 component bins (ix, iy, itheta); numpy or torch, on the tokens' device."""
        if (tokens < 0).any() or (tokens >= self.vocab_size).any():
            raise ValueError(f"motion tokens must be in [0, {self.vocab_size}), got {tokens.min()}..{tokens.max()}")
        vx, vy, _ = self.num_bins
        parts = [tokens % vx, (tokens // vx) % vy, tokens // (vx * vy)]
        if isinstance(tokens, torch.Tensor):
            return torch.stack(parts, dim=-1).long()
        return np.stack(parts, axis=-1).astype(np.int64)

    def decode_bins(self, bins):
        """(..., 3) component bins -> (..., 3) bin-centre motions ``(b - z) * w`` (zero bin -> exactly 0).

        A tensor gives a float32 tensor on its device, anything else a float64 array.
        """
        self._need_bins()
        self._check_bin_range(bins)
        if isinstance(bins, torch.Tensor):
            z = torch.as_tensor(self.zero_bin, device=bins.device)
            w = torch.as_tensor(self.bin_width, dtype=torch.float64, device=bins.device)
            return ((bins.long() - z).double() * w).float()
        return (np.asarray(bins, dtype=np.int64) - self.zero_bin) * self.bin_width

    def _check_bin_range(self, bins) -> None:
        V = np.asarray(self.num_bins)
        if bins.shape[-1] != 3:
            raise ValueError(f"motion bins must end in 3 components (ix, iy, itheta), got shape {tuple(bins.shape)}")
        b = _as_numpy(bins).reshape(-1, 3)
        if b.size and (np.any(b < 0) or np.any(b >= V)):
            raise ValueError(f"motion bins must be in [0, {tuple(V)}) per component, got {b.min(0)}..{b.max(0)}")

    def encode(self, motions):
        """(..., 3) motions -> (...) int64 tokens; numpy in -> numpy out, torch in -> torch out."""
        tok = self.join_bins(self._bins(motions))
        if isinstance(motions, torch.Tensor):
            return torch.from_numpy(tok).to(motions.device)
        return tok

    def decode(self, tokens):
        """(...) tokens -> (..., 3) bin-centre motions (float32 tensor for a tensor, float64 array otherwise)."""
        t = tokens.long() if isinstance(tokens, torch.Tensor) else np.asarray(tokens).astype(np.int64)
        return self.decode_bins(self.split_tokens(t))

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
        self._need_bins()
        return {"format": FORMAT, "version": VERSION, "config": to_dict(self.cfg),
                "bin_width": self.bin_width.tolist(), "zero_bin": self.zero_bin.tolist()}

    def save(self, path: str | Path) -> Path:
        return atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path, expected_config: MotionTokenizerConfig | None = None) -> "MotionTokenizer":
        path = Path(path)
        d = read_json(path, "motion tokenizer file", MotionTokenizerError)
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise MotionTokenizerError(f"{path}: not an {FORMAT} file")
        if d.get("version") != VERSION:
            raise MotionTokenizerError(
                f"{path}: version {d.get('version')!r}, this code reads {VERSION} (bins centred on zero motion); "
                "fit a new one (`occtens tokenize --motion-bins 128,64,128 ...` fits one on the split)")
        try:
            cfg = from_dict(MotionTokenizerConfig, d["config"])
        except (ConfigError, KeyError) as e:
            raise MotionTokenizerError(f"{path}: bad config ({e})") from None
        if expected_config is not None and to_dict(cfg) != to_dict(expected_config):
            a, b = to_dict(cfg), to_dict(expected_config)
            diff = sorted(k for k in a if a[k] != b.get(k))
            raise MotionTokenizerError(f"{path}: saved motion tokenizer config differs from the expected one in {diff}")
        tok = cls(cfg)
        try:
            tok.bin_width = np.asarray(d["bin_width"], dtype=np.float64)
            tok.zero_bin = np.asarray(d["zero_bin"], dtype=np.int64)
        except (KeyError, TypeError, ValueError) as e:
            raise MotionTokenizerError(f"{path}: missing or bad bins ({e})") from None
        tok._check_bins(str(path))
        return tok


def _as_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)

