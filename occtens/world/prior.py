"""The ego-motion priors of a frame (``WorldConfig.warp_prior`` / ``motion_prior``; not in the paper).

Why: on two cores the world model gets a few thousand teacher-forced steps, and the multi-scale
residual codes of a frame change almost everywhere from one frame to the next once the ego moves
(docs/experiments.md: copying the previous frame's codes matches 4.8 % of the finest-scale
positions), so the model would have to learn a shift of codes by the ego motion from scratch.
Both priors are inputs of stack 3 that a tied head reads as "this token" from the first step:

- **warp prior** of frame t: the scene tokens of the previous frame's occupancy re-rendered from
  frame t's pose (:func:`occtens.data.warp.warp_labels`, nearest neighbour) and encoded by the
  frozen tokenizer: what a static world would look like after the ego's motion. The pose of frame
  t is generated before its scene tokens, so the prior is known before any of them is drawn; when
  the pose is forced (ground-truth poses, a commanded trajectory) the prior follows the force.
  Training uses the GT previous frame and the GT motion as quantised by the motion tokenizer (the
  token cache stores the priors); generation uses the last true frame it has, the last history
  frame, re-rendered from the accumulated generated poses (:class:`WarpPrior`).
- **motion prior** of frame t: the pose bins of frame t-1 (constant velocity), added to the start
  position that predicts frame t's pose. With ``motion_prior_order`` K > 1 the Gaussian pose
  head's centre is a linear autoregression on frames t-1 .. t-K (:func:`fit_pose_autoregression`):
  on the synthetic world an order-2 fit predicts the next motion about twice as well as constant
  velocity, which 1200 batch-1 steps did not teach the head's offset (docs/experiments.md).

A scene's first frame has no previous frame: its warp prior is the tokens of an all-free grid.
The token-level functions (:mod:`occtens.tokenizer.prior`) sit below the world model, with the
token cache that stores their output.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from torch import Tensor

from occtens.data.warp import se2_from_motion, warp_labels
from occtens.world.model import flatten_scales
from occtens.world.pose import constant_velocity_autoregression

__all__ = ["WarpPrior", "fit_pose_autoregression"]


class WarpPrior:
    """The generation loop's prior function (:data:`occtens.world.generate.PriorFn`) at inference:
    frame f's prior is the last observed frame ``last_labels_BXYZ`` re-rendered from frame f's pose
    in it (the generated pose bins accumulated, ``decode_bins``: bins (B, 3) int64 -> motions
    (B, 3), the motion tokenizer's) and encoded. Training's prior warps the true previous frame;
    at inference the last true frame is the last history frame, and warping it over several steps
    keeps real labels in the prior, where re-rendering each decoded generated frame would compound
    the tokenizer's blur (docs/experiments.md measures both: this one is better at every horizon)."""

    def __init__(self, tokenizer, last_labels_BXYZ: Tensor, decode_bins: Callable[[np.ndarray], np.ndarray]) -> None:
        self.tokenizer, self.last, self.decode_bins = tokenizer, last_labels_BXYZ, decode_bins
        self.grid = tokenizer.cfg.grid_spec()
        self.pose_B33: Tensor | None = None  # frame f's pose in the last history frame
        # per generated frame: the exact re-rendered labels (B, X, Y, Z) and their tokens (B, L),
        # which the exact-keep output (WorldPredictor keep_exact) composes with the decoded frame
        self.warped: list[Tensor] = []
        self.tokens: list[Tensor] = []

    @torch.no_grad()
    def __call__(self, f: int, pose_bins_B3: Tensor) -> Tensor:
        motion = torch.from_numpy(np.asarray(self.decode_bins(pose_bins_B3.cpu().numpy()), dtype=np.float64))
        step = se2_from_motion(motion)
        self.pose_B33 = step if f == 0 else self.pose_B33 @ step
        with torch.autocast(device_type=pose_bins_B3.device.type, enabled=False):
            src = self.last.to(pose_bins_B3.device)
            warped, _ = warp_labels(src, self.pose_B33[:, None].to(src.device), self.grid)
            tokens = flatten_scales(self.tokenizer.encode(warped[:, 0]))
        del self.warped[f:], self.tokens[f:]
        self.warped.append(warped[:, 0])
        self.tokens.append(tokens)
        return tokens


def fit_pose_autoregression(scenes: list[tuple[np.ndarray, np.ndarray]], order: int,
                            ridge: float = 1.0) -> tuple[np.ndarray, dict]:
    """Least-squares AR(``order``) of the pose bins: bins_t ~ sum_j bins_{t-j} A_j + c.

    ``scenes``: per scene (pose bins (T, 3), motion valid (T,)), as
    :meth:`occtens.world.data.TokenWindows.scene_motions` gives. Fitted on every frame whose own
    and ``order`` previous motions are real (a scene's first frame has none), in float64, with a
    ridge of weight ``ridge`` pulling the lag coefficients towards constant velocity:
    a handful of frames, or motions that never vary, then give constant velocity rather than a
    singular fit. Uniform bins make this a linear predictor of the motions themselves. Returns
    (coefficients (3 order + 1, 3): lag 1's three rows first, the constant last, the layout of
    ``TENSFormer.pose_ar``; a report with the rows used and the mean absolute one-step error in
    bins of the fit and of constant velocity).
    """
    if order < 1 or ridge < 0:
        raise ValueError(f"fit_pose_autoregression: order must be >= 1 and ridge >= 0, got {order}, {ridge}")
    n_coef = 3 * order + 1
    X, Y = [np.zeros((0, n_coef))], [np.zeros((0, 3))]
    for pose, valid in scenes:
        pose = np.asarray(pose, dtype=np.float64)
        valid = np.asarray(valid, dtype=bool)
        for t in range(order, len(pose)):
            if valid[t - order:t + 1].all():
                X.append(np.concatenate([pose[t - j] for j in range(1, order + 1)] + [np.ones(1)])[None])
                Y.append(pose[t][None])
    Xa, Ya = np.concatenate(X), np.concatenate(Y)
    cv = constant_velocity_autoregression(order)
    # the constant is barely penalised (a motion's mean is not a deviation from constant velocity);
    # its 1e-6 keeps the system solvable with no rows at all
    penalty = np.diag(np.r_[np.full(n_coef - 1, ridge), 1e-6])
    coef = np.linalg.solve(Xa.T @ Xa + penalty, Xa.T @ Ya + penalty @ cv)
    mae = lambda pred: np.abs(pred - Ya).mean(0).round(3).tolist() if len(Ya) else [0.0] * 3  # noqa: E731
    return coef, {"rows": len(Xa), "mae": mae(Xa @ coef), "mae_cv": mae(Xa @ cv)}
