"""The ego priors of a frame (``WorldConfig.ego_priors``, :class:`~occtens.world.config.EgoPriors`;
none of it is in the paper): everything the TENSFormer computes beyond the paper's model.

Why: on two cores the world model gets a few thousand teacher-forced steps, and the multi-scale
residual codes of a frame change almost everywhere from one frame to the next once the ego moves
(docs/experiments.md: copying the previous frame's codes matches 4.8 % of the finest-scale
positions), so the model would have to learn a shift of codes by the ego motion from scratch.
The priors are inputs of stack 3 that a tied head reads as "this token" from the first step:

- **guidance residual**: the previous frame's guidance at position j, added to stack 3's input j
  (which predicts frame token j), with the occupancy head tied to the token embeddings: an
  untrained model copies the previous frame.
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

They enter the model in three places, each shared by training and generation: at construction
(:func:`attach_ego_priors`: the tied heads, the autoregression's buffer), where stack 3's input is
built (:func:`add_ego_priors`, from :func:`ego_embedding`) and in the heads
(:func:`scale_occ_logits`, :func:`ego_pose_logits`). Training reads a window's priors from its
batch (:func:`window_ego_embedding`), generation builds each frame's (:class:`FramePriors`).

A scene's first frame has no previous frame: its warp prior is the tokens of an all-free grid.
The token-level functions (:mod:`occtens.tokenizer.prior`) sit below the world model, with the
token cache that stores their output.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np
import torch
from torch import Tensor

from occtens.data.warp import se2_from_motion, warp_labels
from occtens.world.layout import flatten_scales
from occtens.world.pose import constant_velocity_autoregression

if TYPE_CHECKING:
    from occtens.world.model import TENSFormer, WorldBatch

__all__ = ["attach_ego_priors", "ego_embedding", "window_ego_embedding", "add_ego_priors", "scale_occ_logits",
           "ego_pose_logits", "pose_centre", "FramePriors", "WarpPrior", "fit_pose_autoregression"]


# ---------------------------------------------------------------------------------------- in the model
def attach_ego_priors(model: TENSFormer) -> None:
    """At construction, once the model's tables and heads exist: tie the heads the options tie and
    add the pose autoregression's buffer. Both stay the model's own attributes (``occ_head.weight``,
    ``pose_heads.<i>.weight``, ``pose_ar``), so its state dict has the keys it always had."""
    ego = model.ego
    if ego.tie_embeddings:
        model.occ_head.weight = model.tok_emb.weight  # one (V, D) table: embedding and head
    if ego.motion_prior and ego.pose_head == "categorical":
        # the previous pose's embedding scores its own bins highest from the start
        for head, emb in zip(model.pose_heads, model.pose_emb):
            head.weight = emb.weight
    if ego.motion_prior_order > 1:  # (3 K + 1, 3): lags 1..K (dx, dy, dtheta each), then a constant
        # until fitted: constant velocity, as order 1; persistent: fitted once, saved with the weights
        ar = constant_velocity_autoregression(ego.motion_prior_order)
        model.register_buffer("pose_ar", torch.from_numpy(ar).float())


def _prev_pose(prev_pose_3: Tensor | None) -> Tensor:
    """The previous frame's pose bins a motion-prior model needs, or a clear error without them."""
    if prev_pose_3 is None:
        raise ValueError("this world model has a motion prior: give the previous frame's pose bins")
    return prev_pose_3


def ego_embedding(model: TENSFormer, prior_L: Tensor | None, prev_pose_3: Tensor | None) -> Tensor | None:
    """(..., N, D) what the warp and motion priors add to stack 3's input of a frame (``...``: (B, T)
    in training, (B,) in generation): the previous pose's embedding at position 0 (``motion_prior``),
    the embedding of warp-prior token j - 1 at positions j >= 1 (``warp_prior``); zeros where a
    prior is off or not known yet (``prior_L`` None: before the frame's pose is drawn). None for a
    model with neither."""
    ego, cfg = model.ego, model.cfg
    if not (ego.warp_prior or ego.motion_prior):
        return None
    if ego.motion_prior:
        _prev_pose(prev_pose_3)
    lead = (prev_pose_3 if prev_pose_3 is not None else prior_L).shape[:-1]
    zeros = model.start.new_zeros
    first = model.embed_pose(prev_pose_3)[..., None, :] if ego.motion_prior else zeros(*lead, 1, cfg.width)
    rest = (model.tok_emb(prior_L) if ego.warp_prior and prior_L is not None
            else zeros(*lead, cfg.occ_tokens_per_frame, cfg.width))
    return torch.cat([first, rest], dim=-2)


def window_ego_embedding(model: TENSFormer, batch: WorldBatch) -> Tensor | None:
    """:func:`ego_embedding` (B, T, N, D) of every frame of a training window, from the batch's
    ``prior`` and ``prev_pose``; refuses a batch without the warp-prior tokens a warp prior reads."""
    if model.ego.warp_prior and batch.prior is None:
        raise ValueError("this world model has a warp prior: give the warp-prior tokens of every frame")
    return ego_embedding(model, batch.prior, batch.prev_pose)


def add_ego_priors(model: TENSFormer, x_BMD: Tensor, start: int, ctx_BND: Tensor,
                   ego_BND: Tensor | None) -> Tensor:
    """Stack 3's input at generation positions [start, start + M) (``x_BMD`` (..., M, D): the
    paper's input with its fixed embeddings) plus the priors at the same positions: the frame's
    :func:`ego_embedding` ``ego_BND`` (..., N, D) and, with ``guidance_residual``, the guidance
    ``ctx_BND`` (..., N, D) the frame is predicted from. Training adds them to all N positions at
    once, generation block by block: the same sums in the same order."""
    M = x_BMD.shape[-2]
    if ego_BND is not None:
        x_BMD = x_BMD + ego_BND[..., start:start + M, :]
    if model.ego.guidance_residual:
        x_BMD = x_BMD + ctx_BND[..., start:start + M, :]
    return x_BMD


def scale_occ_logits(model: TENSFormer, logits_BLV: Tensor) -> Tensor:
    """The occupancy logits of a tied head (``tie_embeddings``): the table's rows are unit-variance
    vectors, so the logits are scaled like attention scores (1 / sqrt(width))."""
    return logits_BLV * model.cfg.width ** -0.5 if model.ego.tie_embeddings else logits_BLV


def pose_centre(model: TENSFormer, pose_lags_BK3: Tensor | None) -> Tensor:
    """(..., K, 3) pose bins of the previous K frames (lag 1 first) -> (..., 3) float centres in
    bins: the fitted autoregression ``model.pose_ar`` (``motion_prior_order`` K > 1), in float32
    (or float64) outside any autocast, like the Gaussian head it feeds."""
    K = model.ego.motion_prior_order
    if pose_lags_BK3 is None or pose_lags_BK3.shape[-2:] != (K, 3):
        got = None if pose_lags_BK3 is None else tuple(pose_lags_BK3.shape)
        raise ValueError(f"this world model's pose prior reads the previous {K} frames' pose bins: "
                         f"give pose_lags of shape (..., {K}, 3), got {got}")
    dt = torch.promote_types(model.pose_ar.dtype, torch.float32)
    with torch.autocast(pose_lags_BK3.device.type, enabled=False):
        x = pose_lags_BK3.flatten(-2).to(dt)
        return x @ model.pose_ar[:-1].to(dt) + model.pose_ar[-1].to(dt)


def ego_pose_logits(model: TENSFormer, h_BD: Tensor, prev_pose_B3: Tensor | None,
                    pose_lags_BK3: Tensor | None) -> list[Tensor]:
    """The pose logits [(..., V_x), (..., V_y), (..., V_theta)] of a model with ego priors: a
    Gaussian head centred on the previous pose bins ``prev_pose_B3`` (``motion_prior``), or with
    ``motion_prior_order`` K > 1 on :func:`pose_centre` of ``pose_lags_BK3`` (..., K, 3); heads
    tied to the pose embeddings (``motion_prior``) scaled like the tied occupancy head."""
    ego = model.ego
    if ego.pose_head == "gaussian":
        if ego.motion_prior_order > 1:
            centres = pose_centre(model, pose_lags_BK3).unbind(-1)
        elif ego.motion_prior:
            centres = _prev_pose(prev_pose_B3).unbind(-1)
        else:
            centres = (None,) * 3
        return [head(h_BD, c) for head, c in zip(model.pose_heads, centres)]
    if ego.motion_prior:
        return [head(h_BD) * model.cfg.width ** -0.5 for head in model.pose_heads]
    return [head(h_BD) for head in model.pose_heads]


# ---------------------------------------------------------------------------------------- in generation
class FramePriors:
    """What the generation loop knows of the priors of the frame ``f`` it generates: the previous
    pose bins and the previous K frames' (``prev_pose`` (B, 3), ``lags`` (B, K, 3) or None; from
    ``pose_hist``, the history's and generated frames' bins, a history shorter than K repeating its
    first frame), and the frame's :func:`ego_embedding` ``emb`` (B, N, D) (None without ego
    priors): the start block's at first, every block's once the frame's pose is drawn
    (:meth:`after_pose` asks ``prior_fn`` for the warp prior then)."""

    def __init__(self, model: TENSFormer, prior_fn: Callable[[int, Tensor], Tensor] | None, f: int,
                 pose_hist: list[Tensor] | None) -> None:
        K = model.cfg.pose_lags
        self.model, self.prior_fn, self.f = model, prior_fn, f
        self.prev_pose = None if pose_hist is None else pose_hist[-1]
        self.lags = (None if pose_hist is None or K == 1
                     else torch.stack([pose_hist[max(len(pose_hist) - j, 0)] for j in range(1, K + 1)], dim=1))
        if model.cfg.reads_warp_prior and prior_fn is None:
            raise ValueError("this world model has a warp prior: the generation loop needs a prior function")
        self.emb = None if model.ego is None else ego_embedding(model, None, self.prev_pose)

    def after_pose(self, pose_bins_B3: Tensor) -> None:
        if self.model.cfg.reads_warp_prior:
            prior = self.prior_fn(self.f, pose_bins_B3)
            self.emb = ego_embedding(self.model, prior.to(pose_bins_B3.device).long(), self.prev_pose)


class WarpPrior:
    """The generation loop's prior function (:data:`occtens.world.generate.PriorFn`) for a
    ``warp_prior`` model: frame f's prior is the last observed frame ``last_labels_BXYZ``
    re-rendered from frame f's pose in it (the generated pose bins accumulated, ``decode_bins``:
    bins (B, 3) int64 -> motions (B, 3), the motion tokenizer's) and encoded. Training's prior
    warps the true previous frame; at inference the last true frame is the last history frame,
    and warping it over several steps keeps real labels in the prior, where re-rendering each
    decoded generated frame would compound the tokenizer's blur (docs/experiments.md measures
    both: this one is better at every horizon)."""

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
