"""Training windows over a token cache (``occtens tokenize``): the world model never decodes a label file.

:class:`TokenWindows` loads every scene of a cache once (a frame of the paper preset is 1376
int16 tokens, so a whole split fits in memory) and yields windows of ``window`` consecutive
frames of one scene, starting every ``stride`` frames::

    occ         int64 (T, L)  scene tokens of each frame, scales flattened coarse to fine
    pose        int64 (T, 3)  motion bins (dx, dy, dtheta) of each frame's pose token
    pose_valid  bool  (T,)    False where the frame has no previous frame (a scene's first)
    prev_pose   int64 (T, 3)  the previous frame's pose bins (the motion prior; a scene's first
                              frame gets its own, zero-motion bins)
    prior       int64 (T, L)  the warp prior's scene tokens (only from a cache made with priors)
    pose_lags   int64 (T, K, 3) the previous K frames' pose bins, lag 1 first (only for ``lags`` K > 1:
                              an ``ego_priors.motion_prior_order`` K model); before a scene's start,
                              its first frame's zero-motion bins

The last three are the ego priors' inputs (``WorldConfig.ego_priors``, not in the paper). The pose
bins of a scene's first frame are those of zero motion (what the cache stores for it), and
``pose_valid`` keeps them out of the pose loss. :func:`collate_token_windows` stacks B windows
into the :class:`~occtens.world.model.WorldBatch` a teacher-forced pass reads.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from occtens.tokenizer.cache import load_scene_tokens, load_token_cache
from occtens.tokenizer.motion import MotionTokenizer
from occtens.world.model import WorldBatch

__all__ = ["TokenWindows", "collate_token_windows"]


class TokenWindows(Dataset):
    """Windows of ``window`` frames over the scenes of the token cache in ``cache_dir``."""

    def __init__(self, cache_dir: str | Path, window: int, stride: int = 1, tokenizer: Any | None = None,
                 lags: int = 1) -> None:
        if window < 1 or stride < 1 or lags < 1:
            raise ValueError(f"TokenWindows: window, stride and lags must be >= 1, got {window}, {stride}, {lags}")
        self.lags = int(lags)
        self.cache_dir = Path(cache_dir)
        self.manifest = load_token_cache(self.cache_dir, tokenizer)
        self.motion = MotionTokenizer.load(self.cache_dir / self.manifest["motion_tokenizer"])
        K = len(self.manifest["scales"])
        self.scales = tuple(self.manifest["scales"])
        self.window = int(window)
        self._occ: list[np.ndarray] = []
        self._pose: list[np.ndarray] = []
        self._valid: list[np.ndarray] = []
        self._prior: list[np.ndarray] = []
        self.has_priors = bool(self.manifest.get("priors", False))
        self.windows: list[tuple[int, int]] = []
        for entry in self.manifest["scenes"]:
            d = load_scene_tokens(self.cache_dir, entry, K)
            T = d["idx"][0].shape[0]
            # kept in the cache's own index dtype (int16 for up to 32768 codes), widened per window
            self._occ.append(np.concatenate([i.reshape(T, -1) for i in d["idx"]], axis=1)
                             .astype(self.manifest["index_dtype"]))
            self._pose.append(self.motion.split_tokens(d["motion_tokens"].astype(np.int64)))
            self._valid.append(d["motion_valid"].astype(bool))
            if self.has_priors:
                self._prior.append(np.concatenate([i.reshape(T, -1) for i in d["prior"]], axis=1)
                                   .astype(self.manifest["index_dtype"]))
            s = len(self._occ) - 1
            self.windows.extend((s, t0) for t0 in range(0, T - window + 1, stride))

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        s, t0 = self.windows[i]
        sl = slice(t0, t0 + self.window)
        pose = self._pose[s]
        prev = pose[max(t0 - 1, 0):t0 + self.window - 1]
        if t0 == 0:
            prev = np.concatenate([pose[:1], prev], 0)
        item = {
            "occ": torch.from_numpy(self._occ[s][sl].astype(np.int64)),
            "pose": torch.from_numpy(pose[sl]),
            "pose_valid": torch.from_numpy(self._valid[s][sl].copy()),
            "prev_pose": torch.from_numpy(prev.copy()),
        }
        if self.has_priors:
            item["prior"] = torch.from_numpy(self._prior[s][sl].astype(np.int64))
        if self.lags > 1:
            t = np.arange(t0, t0 + self.window)[:, None] - np.arange(1, self.lags + 1)[None, :]  # (T, K)
            item["pose_lags"] = torch.from_numpy(pose[np.maximum(t, 0)])
        return item

    def scene_motions(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every scene's (pose bins (T, 3) int64, motion valid (T,) bool): what a pose prior is fitted on."""
        return list(zip(self._pose, self._valid))


def collate_token_windows(items: list[dict[str, torch.Tensor]]) -> WorldBatch:
    """B :class:`TokenWindows` items -> one :class:`WorldBatch` (each field stacked to (B, T, ...))."""
    return WorldBatch(**{k: torch.stack([it[k] for it in items]) for k in items[0]})
