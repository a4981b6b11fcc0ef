"""One generation loop for forecasting, pose control and planning (DESIGN 3.4).

Per future frame: stack 3 runs block by block with a KV cache (pose token first, then scale 1,
..., scale K, each scale's next-scale input built by the frozen tokenizer from the tokens just
drawn); the finished frame is appended to stack 1's KV cache and stack 2 turns it into the
guidance for the next frame. History frames are prefilled once. When stack 1's window is full
(``context_frames``), it slides: the last ``keep`` frames' tokens are prefilled again at time
indices 0.. (no tokenizer work: the frames are kept as tokens), so a rollout can run any length.

What is drawn at each point is decided by a *chooser*, ``choose(kind, logits, frame, scale)``
(``kind`` is "pose" with a list of three (B, V_c) logits, or "occ" with (B, s_k^2, V) logits),
which returns the tokens. :func:`generate` uses the sampling chooser (greedy / temperature /
top-k / top-p from a seeded generator), with the pose tokens forced to commanded bins for pose
control; a test drives the same loop with a chooser that returns known tokens to check the
cached logits against the teacher-forced pass.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor

from occtens.world.config import SamplingConfig
from occtens.world.model import TENSFormer

__all__ = ["Generation", "sample_logits", "generate", "run_generation", "Chooser"]

Chooser = Callable[[str, "Tensor | list[Tensor]", int, int], Tensor]


@dataclass
class Generation:
    """The tokens of the generated frames: scene tokens (B, F, L) and pose bins (B, F, 3)."""

    occ_idx: Tensor
    pose_bins: Tensor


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
        cum = torch.softmax(sorted_l, dim=-1).cumsum(-1)
        drop_sorted = cum - torch.softmax(sorted_l, dim=-1) >= cfg.top_p  # keep the smallest set reaching top_p
        drop = torch.zeros_like(drop_sorted).scatter(-1, order, drop_sorted)
        logits = logits.masked_fill(drop, float("-inf"))
    probs = torch.softmax(logits, dim=-1).reshape(-1, V)
    return torch.multinomial(probs, 1, generator=generator).reshape(logits.shape[:-1])


@torch.no_grad()
def run_generation(model: TENSFormer, tokenizer: object, hist_occ_BHL: Tensor, hist_pose_BH3: Tensor, steps: int,
                   choose: Chooser, keep: int | None = None) -> Generation:
    """The loop itself (module docstring): ``steps`` frames after the given history.

    ``tokenizer`` supplies ``next_scale_input`` (the frozen scene tokenizer). ``keep``: frames
    kept when stack 1's window slides (default: the model's history length).
    """
    cfg = model.cfg
    B, H, L = hist_occ_BHL.shape
    N, K = model.N, cfg.num_scales
    if L != N - 1:
        raise ValueError(f"history has {L} scene tokens per frame, the model needs {N - 1}")
    if not 1 <= H <= cfg.context_frames - 1:
        raise ValueError(f"history of {H} frames: the model's window holds 1..{cfg.context_frames - 1} given frames")
    keep = cfg.history if keep is None else keep
    keep = max(1, min(keep, cfg.context_frames - 1))
    dev = hist_occ_BHL.device
    dtype = next(model.parameters()).dtype
    tcache = model.new_temporal_caches(B, dtype, dev)
    gcache = model.new_generation_caches(B, dtype, dev)
    ends = cfg.frame_block_ends

    occ_hist = [hist_occ_BHL[:, i] for i in range(H)]
    pose_hist = [hist_pose_BH3[:, i] for i in range(H)]
    h1 = model.temporal_step(model.embed_frames(hist_occ_BHL, hist_pose_BH3, 0), tcache, 0)
    ctx = model.guidance(h1[:, -1:])[:, 0]
    n = H  # frames in stack 1's window
    out_occ, out_pose = [], []
    for f in range(steps):
        if n == cfg.context_frames:  # slide: re-prefill the last `keep` frames at times 0..keep-1
            occ_w = torch.stack(occ_hist[-keep:], 1)
            pose_w = torch.stack(pose_hist[-keep:], 1)
            model.temporal_step(model.embed_frames(occ_w, pose_w, 0), tcache, 0)
            n = keep
        t = n
        model.generation_prefill(ctx, gcache)
        h = model.generation_step(model.embed_generation_block(model.start_block(B), 0, t), gcache, 0)
        pose_bins = choose("pose", model.pose_logits(h[:, 0]), f, -1).to(dev)  # (B, 3)
        x = model.embed_pose(pose_bins)[:, None]
        h = model.generation_step(model.embed_generation_block(x, 1, t), gcache, 1)
        f_hat = None
        scale_tokens = []
        for k in range(K):
            s = cfg.scales[k]
            idx_k = choose("occ", model.occ_logits(h), f, k).to(dev)  # (B, s_k^2)
            scale_tokens.append(idx_k)
            if k == K - 1:
                break
            f_hat, nxt_BMC = tokenizer.next_scale_input(k, f_hat, idx_k.reshape(B, s, s))
            start = ends[k + 1]
            x = model.next_in(nxt_BMC.to(dtype))
            h = model.generation_step(model.embed_generation_block(x, start, t), gcache, start)
        occ = torch.cat(scale_tokens, dim=1)  # (B, L)
        out_occ.append(occ)
        out_pose.append(pose_bins)
        occ_hist.append(occ)
        pose_hist.append(pose_bins)
        h1 = model.temporal_step(model.embed_frames(occ[:, None], pose_bins[:, None], t), tcache, t)
        ctx = model.guidance(h1)[:, 0]
        n += 1
    return Generation(occ_idx=torch.stack(out_occ, 1), pose_bins=torch.stack(out_pose, 1))


def generate(model: TENSFormer, tokenizer: object, hist_occ_BHL: Tensor, hist_pose_BH3: Tensor, steps: int,
             sampling: SamplingConfig | None = None, force_pose_BF3: Tensor | None = None,
             keep: int | None = None) -> Generation:
    """Forecast ``steps`` frames; with ``force_pose_BF3`` (motion bins) the pose tokens are the
    commanded ones (pose control), else they are drawn like every other token (planning reads them).
    """
    sampling = sampling or SamplingConfig()
    sampling.validate()
    if force_pose_BF3 is not None and tuple(force_pose_BF3.shape) != (hist_occ_BHL.shape[0], steps, 3):
        raise ValueError(f"forced pose bins of shape {tuple(force_pose_BF3.shape)}, expected "
                         f"{(hist_occ_BHL.shape[0], steps, 3)}")
    gen = torch.Generator(device=hist_occ_BHL.device)
    gen.manual_seed(int(sampling.seed))

    def choose(kind: str, logits: Tensor | Sequence[Tensor], frame: int, scale: int) -> Tensor:
        if kind == "pose":
            if force_pose_BF3 is not None:
                return force_pose_BF3[:, frame].long()
            return torch.stack([sample_logits(lg, sampling, gen) for lg in logits], dim=-1)
        return sample_logits(logits, sampling, gen)  # type: ignore[arg-type]

    return run_generation(model, tokenizer, hist_occ_BHL, hist_pose_BH3, steps, choose, keep)
