"""One generation loop for forecasting, pose control and planning (docs/architecture.md: Generation).

Per future frame: stack 3 runs block by block with a KV cache (pose token first, then scale 1,
..., scale K, each scale's next-scale input built by the frozen tokenizer from the tokens just
drawn); the finished frame is appended to stack 1's KV cache and stack 2 turns it into the
guidance for the next frame. History frames are prefilled once. When stack 1's window is full
(``context_frames``), it slides: the last ``keep`` frames' tokens are prefilled again at time
indices 0.. (no tokenizer work: the frames are kept as tokens), so a rollout can run any length.

What is drawn at each point is decided by a *chooser*, ``choose(kind, logits, frame, start)``
(``kind`` is "pose" with a list of three (B, V_c) logits, or "occ" with (B, M, V) logits of the
M tokens from frame position ``start`` on: a scale block, or one token for NTP), which returns
the tokens. :func:`generate` uses the sampling chooser (greedy / temperature /
top-k / top-p from a seeded generator), with the pose tokens forced to commanded bins for pose
control; a test drives the same loop with a chooser that returns known tokens to check the
cached logits against the teacher-forced pass.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor

from occtens.world.config import SamplingConfig, WorldConfig
from occtens.world.model import TENSFormer
from occtens.world.prior import FramePriors

__all__ = ["Generation", "sample_logits", "generate", "run_generation", "Chooser", "PriorFn"]

Chooser = Callable[[str, "Tensor | list[Tensor]", int, int], Tensor]
# prior(frame f, frame f's pose bins (B, 3)) -> warp-prior scene tokens (B, L)
PriorFn = Callable[[int, Tensor], Tensor]


@dataclass
class Generation:
    """The tokens of the generated frames: scene tokens (B, F, L) and pose bins (B, F, 3) (None
    for a model without a pose token)."""

    occ_idx: Tensor
    pose_bins: Tensor | None


def sample_logits(logits_BMV: Tensor, cfg: SamplingConfig, generator: torch.Generator | None) -> Tensor:
    """(..., V) logits -> (...) long: argmax at temperature 0, else a draw after top-k / top-p filtering."""
    if cfg.temperature == 0:
        return logits_BMV.argmax(dim=-1)
    logits = logits_BMV.float() / cfg.temperature
    V = logits.shape[-1]
    if cfg.top_k is not None and cfg.top_k < V:
        kth = torch.topk(logits, cfg.top_k, dim=-1).values[..., -1:]
        logits = logits.masked_fill(logits < kth, float("-inf"))
    if cfg.top_p is not None and cfg.top_p < 1:
        sorted_l, order = torch.sort(logits, dim=-1, descending=True)
        p_sorted = torch.softmax(sorted_l, dim=-1)
        drop_sorted = p_sorted.cumsum(-1) - p_sorted >= cfg.top_p  # keep the smallest set reaching top_p
        drop = torch.zeros_like(drop_sorted).scatter(-1, order, drop_sorted)
        logits = logits.masked_fill(drop, float("-inf"))
    probs = torch.softmax(logits, dim=-1).reshape(-1, V)
    return torch.multinomial(probs, 1, generator=generator).reshape(logits.shape[:-1])


class _CachedEngine:
    """The stacks through preallocated KV caches: each step computes only its new positions."""

    def __init__(self, model: TENSFormer, B: int, dtype: torch.dtype, device: torch.device) -> None:
        self.model = model
        self.tcache = model.new_temporal_caches(B, dtype, device)
        self.gcache = model.new_generation_caches(B, dtype, device)

    def frames(self, x_BTND: Tensor, t0: int) -> Tensor:
        """Stack 1 outputs of embedded frames at window times [t0, t0 + T) (earlier ones cached)."""
        return self.model.temporal_step(x_BTND, self.tcache, t0)

    def begin(self, ctx_BND: Tensor) -> None:
        self.model.generation_prefill(ctx_BND, self.gcache)

    def step(self, x_BMD: Tensor, start: int) -> Tensor:
        return self.model.generation_step(x_BMD, self.gcache, start)


class _UncachedEngine:
    """The same steps recomputed from scratch over everything so far (the no-KV-cache reference)."""

    def __init__(self, model: TENSFormer) -> None:
        self.model = model
        self.window: Tensor | None = None
        self.seq: list[Tensor] = []
        self.ends: list[int] = []

    def frames(self, x_BTND: Tensor, t0: int) -> Tensor:
        m = self.model
        self.window = x_BTND if t0 == 0 else torch.cat([self.window[:, :t0], x_BTND], dim=1)
        B, T, N, D = self.window.shape
        h = m.temporal(self.window.reshape(B, T * N, D), m.temporal_block_ends(T)).reshape(B, T, N, D)
        return h[:, t0:]

    def begin(self, ctx_BND: Tensor) -> None:
        self.seq, self.ends = [ctx_BND], [ctx_BND.shape[1]]

    def step(self, x_BMD: Tensor, start: int) -> Tensor:
        M = x_BMD.shape[1]
        self.seq.append(x_BMD)
        self.ends.append(self.model.N + start + M)
        return self.model.generation(torch.cat(self.seq, dim=1), self.ends)[:, -M:]


def _cache_dtype(model: TENSFormer, device: torch.device) -> torch.dtype:
    """The dtype the attention's keys / values have: autocast's when it is on (bf16 projections
    stored in a float32 cache would be cast back to bf16, the whole cached prefix at every step,
    before each attention call), else the weights'."""
    if torch.is_autocast_enabled(device.type):
        return torch.get_autocast_dtype(device.type)
    return next(model.parameters()).dtype


def _tens_frame(model: TENSFormer, tokenizer: object, eng: _CachedEngine | _UncachedEngine, ctx: Tensor, t: int,
                f: int, choose: Chooser, pri: FramePriors) -> tuple[Tensor, Tensor | None]:
    """Stack 3 for one frame, block by block: (pose,) scale 1, ..., scale K. Returns (occ (B, L), bins)."""
    cfg, B = model.cfg, ctx.shape[0]
    starts, dtype = cfg.scale_starts, model.start.dtype
    h = eng.step(model.embed_generation_block(model.start_block(B), 0, t, ctx, pri.emb), 0)
    pose_bins = None
    if model.P:
        pose_bins = choose("pose", model.pose_logits(h[:, 0], pri.prev_pose, pri.lags), f, 0)
        pri.after_pose(pose_bins)
        h = eng.step(model.embed_generation_block(model.embed_pose(pose_bins)[:, None], 1, t, ctx, pri.emb), 1)
    f_hat = None
    scale_tokens = []
    for k, s in enumerate(cfg.scales):
        idx_k = choose("occ", model.occ_logits(h), f, starts[k])  # (B, s_k^2)
        scale_tokens.append(idx_k)
        if k == cfg.num_scales - 1:
            break
        f_hat, nxt_BMC = tokenizer.next_scale_input(k, f_hat, idx_k.reshape(B, s, s))
        x = model.embed_next_scale(nxt_BMC.to(dtype))
        h = eng.step(model.embed_generation_block(x, starts[k + 1], t, ctx, pri.emb), starts[k + 1])
    return torch.cat(scale_tokens, dim=1), pose_bins


def _ntp_frame(model: TENSFormer, eng: _CachedEngine | _UncachedEngine, ctx: Tensor, t: int, f: int,
               choose: Chooser, pri: FramePriors) -> tuple[Tensor, Tensor | None]:
    """Stack 3 for one frame, one token per step in raster order (the NTP ablation)."""
    B = ctx.shape[0]
    h = eng.step(model.embed_generation_block(model.start_block(B), 0, t, ctx, pri.emb), 0)
    pose_bins, tokens = None, []
    for j in range(model.N):
        if j < model.P:
            pose_bins = choose("pose", model.pose_logits(h[:, 0], pri.prev_pose, pri.lags), f, 0)
            pri.after_pose(pose_bins)
            x = model.embed_pose(pose_bins)[:, None]
        else:
            tok = choose("occ", model.occ_logits(h), f, j)  # (B, 1)
            tokens.append(tok)
            x = model.tok_emb(tok)
        if j == model.N - 1:
            break
        h = eng.step(model.embed_generation_block(x, j + 1, t, ctx, pri.emb), j + 1)
    return torch.cat(tokens, dim=1), pose_bins


def _window_keep(cfg: WorldConfig, hist_occ_BHL: Tensor, keep: int | None) -> int:
    """The frames kept when stack 1's window slides (default the model's history length, within
    1 .. context_frames - 1), after refusing a history the model cannot take."""
    _, H, L = hist_occ_BHL.shape
    if L != cfg.occ_tokens_per_frame:
        raise ValueError(f"history has {L} scene tokens per frame, the model needs {cfg.occ_tokens_per_frame}")
    if not 1 <= H <= cfg.context_frames - 1:
        raise ValueError(f"history of {H} frames: the model's window holds 1..{cfg.context_frames - 1} given frames")
    keep = cfg.history if keep is None else keep
    return max(1, min(keep, cfg.context_frames - 1))


@torch.no_grad()
def run_generation(model: TENSFormer, tokenizer: object, hist_occ_BHL: Tensor, hist_pose_BH3: Tensor | None,
                   steps: int, choose: Chooser, keep: int | None = None, use_cache: bool = True,
                   prior_fn: PriorFn | None = None) -> Generation:
    """The loop itself (module docstring): ``steps`` frames after the given history.

    ``tokenizer`` supplies ``next_scale_input`` (the frozen scene tokenizer). ``keep``: frames
    kept when stack 1's window slides (default: the model's history length). ``choose`` gets the
    frame position of the first token the logits predict (0 = the pose token).
    ``use_cache=False`` recomputes every step from scratch instead of reading KV caches: the same
    tokens and logits, much slower (the reference the latency benchmark compares against).
    ``prior_fn`` gives a model with a warp prior (``ego_priors.warp_prior``, not in the paper) the
    warp prior of each frame once its pose is drawn (:class:`occtens.world.prior.WarpPrior`: the
    last history frame re-rendered and encoded).
    """
    cfg = model.cfg
    B, H, _ = hist_occ_BHL.shape
    keep = _window_keep(cfg, hist_occ_BHL, keep)
    dev = hist_occ_BHL.device
    eng = _CachedEngine(model, B, _cache_dtype(model, dev), dev) if use_cache else _UncachedEngine(model)
    if not model.P:
        hist_pose_BH3 = None

    occ_hist = [hist_occ_BHL[:, i] for i in range(H)]
    pose_hist = None if hist_pose_BH3 is None else [hist_pose_BH3[:, i] for i in range(H)]
    h1 = eng.frames(model.embed_frames(hist_occ_BHL, hist_pose_BH3, 0), 0)
    ctx = model.guidance(h1[:, -1:])[:, 0]
    n = H  # frames in stack 1's window
    out_occ, out_pose = [], []
    for f in range(steps):
        if n == cfg.context_frames:  # slide: re-prefill the last `keep` frames at times 0..keep-1
            occ_w = torch.stack(occ_hist[-keep:], 1)
            pose_w = None if pose_hist is None else torch.stack(pose_hist[-keep:], 1)
            h_slid = eng.frames(model.embed_frames(occ_w, pose_w, 0), 0)
            # the next frame (time `keep`) is guided by the last kept frame's state in the slid
            # window, as in training and as a fresh generation from those frames would be; the
            # state from the full window (time context_frames - 1) guides no frame in training
            ctx = model.guidance(h_slid[:, -1:])[:, 0]
            n = keep
        t = n
        eng.begin(ctx)
        pri = FramePriors(model, prior_fn, f, pose_hist)
        if cfg.variant == "ntp":
            occ, pose_bins = _ntp_frame(model, eng, ctx, t, f, choose, pri)
        else:
            occ, pose_bins = _tens_frame(model, tokenizer, eng, ctx, t, f, choose, pri)
        out_occ.append(occ)
        occ_hist.append(occ)
        if pose_bins is not None:
            pose_bins = pose_bins.to(dev)
            out_pose.append(pose_bins)
            pose_hist.append(pose_bins)
        if f == steps - 1:  # nothing follows the last frame: its stack-1 pass and guidance would go unread
            break
        x = model.embed_frames(occ[:, None], None if pose_bins is None else pose_bins[:, None], t)
        ctx = model.guidance(eng.frames(x, t))[:, 0]
        n += 1
    return Generation(occ_idx=torch.stack(out_occ, 1), pose_bins=torch.stack(out_pose, 1) if out_pose else None)


def generate(model: TENSFormer, tokenizer: object, hist_occ_BHL: Tensor, hist_pose_BH3: Tensor, steps: int,
             sampling: SamplingConfig | None = None, force_pose_BF3: Tensor | None = None,
             keep: int | None = None, use_cache: bool = True, prior_fn: PriorFn | None = None) -> Generation:
    """Forecast ``steps`` frames; with ``force_pose_BF3`` (motion bins) the pose tokens are the
    commanded ones (pose control), else they are drawn like every other token (planning reads them).
    """
    sampling = sampling or SamplingConfig()
    sampling.validate()
    if force_pose_BF3 is not None and not model.P:
        raise ValueError("this world model has no pose token: it cannot be steered by a trajectory")
    if force_pose_BF3 is not None and tuple(force_pose_BF3.shape) != (hist_occ_BHL.shape[0], steps, 3):
        raise ValueError(f"forced pose bins of shape {tuple(force_pose_BF3.shape)}, expected "
                         f"{(hist_occ_BHL.shape[0], steps, 3)}")
    gen = torch.Generator(device=hist_occ_BHL.device)
    gen.manual_seed(int(sampling.seed))

    def choose(kind: str, logits: Tensor | Sequence[Tensor], frame: int, start: int) -> Tensor:
        if kind == "pose":
            if force_pose_BF3 is not None:
                return force_pose_BF3[:, frame].long()
            return torch.stack([sample_logits(lg, sampling, gen) for lg in logits], dim=-1)
        return sample_logits(logits, sampling, gen)  # type: ignore[arg-type]

    return run_generation(model, tokenizer, hist_occ_BHL, hist_pose_BH3, steps, choose, keep, use_cache, prior_fn)
