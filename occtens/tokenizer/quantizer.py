"""Multi-scale residual vector quantizer (VAR-style), with methods named by use site.

(docs/architecture.md: The scene tokenizer)

The latent F (B, C, S, S) is explained coarse-to-fine: at scale k the residual still unexplained,
area-downsampled to s_k x s_k, is quantized against one shared codebook (L2 nearest code); the
chosen codes are bicubic-upsampled back to S x S, refined by a shared Phi convolution and added to
the running reconstruction f_hat. Because every scale's contribution lives at full latent
resolution, the world model can predict scale k from f_hat of the coarser scales alone
(:meth:`teacher_forcing_inputs` in training, :meth:`next_scale_input` at inference).

Use sites:
- training: :meth:`quantize` (f_hat with straight-through gradient, VQ loss, usage) +
  :meth:`restart_dead_codes`;
- tokenizing a dataset: :meth:`encode`;
- the world model: :meth:`indices_to_fhat`, :meth:`teacher_forcing_inputs`, :meth:`next_scale_input`.

Every one of them runs in float32 with autocast off (:func:`float32`), as VAR's quantizer does: the
nearest-code choice is an argmin over distances that differ in the third or fourth digit, so
under bf16 autocast a few percent of the codes change, and the tokens a world model trains on
under autocast would not be the ones the float32 token cache holds.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable, TypeVar

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Phi", "MultiScaleQuantizer", "QuantizerOutput", "float32"]

M = TypeVar("M", bound=Callable)


def float32(method: M) -> M:
    """Run a module's method with autocast off on the device of its first parameter.

    The method itself casts its tensor inputs with ``.float()``; the parameters are float32.
    """

    @functools.wraps(method)
    def run(self: nn.Module, *args, **kwargs):
        device_type = next(self.parameters()).device.type
        with torch.autocast(device_type=device_type, enabled=False):
            return method(self, *args, **kwargs)

    return run  # type: ignore[return-value]


class Phi(nn.Module):
    """h -> (1 - a) h + a conv3x3(h): a light refinement that keeps most of the code's value."""

    def __init__(self, dim: int, ratio: float) -> None:
        super().__init__()
        self.ratio = float(ratio)
        self.conv = nn.Conv2d(dim, dim, kernel_size=3, padding=1)

    def forward(self, h_BCSS: Tensor) -> Tensor:
        return h_BCSS.mul(1.0 - self.ratio) + self.conv(h_BCSS).mul(self.ratio)


@dataclass
class QuantizerOutput:
    f_hat: Tensor  # (B, C, S, S): the quantized latent sum_k h_k, detached (what indices_to_fhat gives)
    f_hat_st: Tensor  # (B, C, S, S): f_hat's values with F's gradient (straight-through): the decoder input
    vq_loss: Tensor  # scalar
    indices: list[Tensor]  # per scale (B, s_k, s_k) long
    usage: list[Tensor]  # per scale (V,) long: how often each code was picked in this batch


class MultiScaleQuantizer(nn.Module):
    """Residual quantizer over ``scales`` (s_1 < ... < s_K = S) with one codebook of ``V`` codes."""

    def __init__(self, codebook_size: int, code_dim: int, scales: tuple[int, ...], phi_count: int = 4,
                 phi_ratio: float = 0.5, beta: float = 0.25, restart_bank_size: int = 4096) -> None:
        super().__init__()
        self.codebook_size = int(codebook_size)
        self.code_dim = int(code_dim)
        self.scales = tuple(int(s) for s in scales)
        self.beta = float(beta)
        self.codebook = nn.Embedding(self.codebook_size, self.code_dim)
        # small codes at first, like VAR; dead-code restarts move unused ones onto real residuals
        nn.init.uniform_(self.codebook.weight, -1.0 / self.codebook_size, 1.0 / self.codebook_size)
        self.phis = nn.ModuleList(Phi(self.code_dim, phi_ratio) for _ in range(phi_count))
        n = len(self.phis)
        # tick i sits at the centre third of its share of [0, 1]; scale k uses the tick nearest k/(K-1)
        ticks = torch.linspace(1.0 / (3 * n), 1.0 - 1.0 / (3 * n), n)
        K = len(self.scales)
        self._phi_of_scale = [
            int(torch.argmin((ticks - (k / (K - 1) if K > 1 else 0.0)).abs()).item()) for k in range(K)
        ]
        # dead-code tracking: plain attributes on purpose (not buffers), so neither state_dict nor
        # DDP's buffer broadcast touches them; each rank counts its own batches, the restart
        # all-reduces the counts.
        self.restart_bank_size = int(restart_bank_size)
        self._counts_since_restart: Tensor | None = None
        self._bank: list[Tensor] = []

    # ------------------------------------------------------------------ shared pieces
    @property
    def latent_size(self) -> int:
        return self.scales[-1]

    def phi_index(self, k: int) -> int:
        """Which shared Phi conv scale k (0-based) uses."""
        return self._phi_of_scale[k]

    def nearest_code(self, r_NC: Tensor) -> Tensor:
        """(N, C) -> (N,) long: index of the L2-nearest code (ties to the lowest index)."""
        E_VC = self.codebook.weight
        r = r_NC.float()
        E = E_VC.float()
        d_NV = r.pow(2).sum(1, keepdim=True) - 2.0 * r @ E.t() + E.pow(2).sum(1)[None, :]
        return d_NV.argmin(dim=1)

    @float32
    def scale_contribution(self, k: int, idx_Bss: Tensor) -> Tensor:
        """h_k = Phi(upsample(E[idx_k], S)) (B, C, S, S): what scale k adds to f_hat."""
        S = self.latent_size
        B, s, s2 = idx_Bss.shape
        if s != self.scales[k] or s2 != self.scales[k]:
            raise ValueError(f"scale {k}: indices of shape {tuple(idx_Bss.shape[1:])}, expected {self.scales[k]}x{self.scales[k]}")
        h = self.codebook(idx_Bss).permute(0, 3, 1, 2)  # (B, C, s, s)
        if s != S:
            h = F.interpolate(h, size=(S, S), mode="bicubic", align_corners=False)
        return self.phis[self._phi_of_scale[k]](h)

    def _downsample(self, f_BCSS: Tensor, s: int) -> Tensor:
        return f_BCSS if s == f_BCSS.shape[-1] else F.interpolate(f_BCSS, size=(s, s), mode="area")

    def _check_latent(self, f_BCSS: Tensor) -> None:
        S = self.latent_size
        if f_BCSS.ndim != 4 or f_BCSS.shape[1] != self.code_dim or f_BCSS.shape[2:] != (S, S):
            raise ValueError(f"latent must be (B, {self.code_dim}, {S}, {S}), got {tuple(f_BCSS.shape)}")

    # ------------------------------------------------------------------ training
    @float32
    def quantize(self, f_BCSS: Tensor, quantizer_mix: float = 1.0) -> QuantizerOutput:
        """Training pass: f_hat (straight-through), VQ loss, indices and per-scale usage.

        The loss follows VAR: at every scale, on the cumulative f_hat so far,
        ``beta * ||sg(f_hat) - F||^2`` (commitment: pulls the encoder towards the codes) plus
        ``||f_hat - sg(F)||^2`` (pulls codes and Phi towards the encoder; the codebook is learnt by
        gradient), averaged over scales. ``f_hat_st`` carries f_hat's values and F's gradient.
        ``quantizer_mix`` = a < 1 (the quantizer warm-up, TokenizerRecipe.quantizer_warmup) gives
        ``f_hat_st`` the values ``(1 - a) F + a f_hat`` instead, still with F's gradient; the loss, indices
        and usage do not depend on it.
        """
        self._check_latent(f_BCSS)
        if not 0.0 <= quantizer_mix <= 1.0:
            raise ValueError(f"quantizer_mix must be in [0, 1], got {quantizer_mix}")
        f_BCSS = f_BCSS.float()
        f_nograd = f_BCSS.detach()
        f_rest = f_nograd.clone()
        f_hat = torch.zeros_like(f_nograd)
        vq_loss = f_BCSS.new_zeros(())
        indices: list[Tensor] = []
        usage: list[Tensor] = []
        K = len(self.scales)
        for k, s in enumerate(self.scales):
            r_BCss = self._downsample(f_rest, s)
            r_NC = r_BCss.permute(0, 2, 3, 1).reshape(-1, self.code_dim)
            idx_N = self.nearest_code(r_NC)
            idx_Bss = idx_N.view(-1, s, s)
            h = self.scale_contribution(k, idx_Bss)
            f_hat = f_hat + h
            f_rest = f_rest - h.detach()
            vq_loss = vq_loss + self.beta * F.mse_loss(f_hat.detach(), f_BCSS) + F.mse_loss(f_hat, f_nograd)
            indices.append(idx_Bss)
            counts = torch.bincount(idx_N, minlength=self.codebook_size)
            usage.append(counts)
            if self.training:
                self._track(counts, r_NC.detach())
        # straight-through: F's gradient, the values of F moved ``quantizer_mix`` of the way to f_hat
        # (all of it at 1: exactly f_hat's values, since F + (f_hat - F) == (f_hat - F) + F in floating point)
        f_st = f_BCSS + quantizer_mix * (f_hat.detach() - f_nograd)
        return QuantizerOutput(f_hat=f_hat.detach(), f_hat_st=f_st, vq_loss=vq_loss / K, indices=indices, usage=usage)

    # ------------------------------------------------------------------ dead codes
    def _track(self, counts_V: Tensor, r_NC: Tensor) -> None:
        if self._counts_since_restart is None or self._counts_since_restart.device != counts_V.device:
            self._counts_since_restart = torch.zeros_like(counts_V)
        self._counts_since_restart += counts_V
        # keep a bounded bank of recent residual vectors (the vectors codes must explain)
        take = min(r_NC.shape[0], max(1, self.restart_bank_size // max(1, len(self.scales))))
        if take < r_NC.shape[0]:
            # evenly spaced rows: deterministic, and no draw from the global RNG (which would shift
            # every later random number of the run)
            sel = torch.linspace(0, r_NC.shape[0] - 1, take, device=r_NC.device).round().long()
            r_NC = r_NC[sel]
        self._bank.append(r_NC.float())
        total = sum(b.shape[0] for b in self._bank)
        while self._bank and total - self._bank[0].shape[0] >= self.restart_bank_size:
            total -= self._bank.pop(0).shape[0]

    def tracking_state(self) -> dict:
        """The dead-code tracking (counts, residual bank) as CPU tensors, for exact resume from a checkpoint."""
        c = self._counts_since_restart
        return {"counts": None if c is None else c.detach().cpu(), "bank": [b.detach().cpu() for b in self._bank]}

    def load_tracking_state(self, state: dict) -> None:
        dev = self.codebook.weight.device
        c = state.get("counts")
        self._counts_since_restart = None if c is None else c.to(dev)
        self._bank = [b.to(dev) for b in state.get("bank", [])]

    def usage_since_restart(self) -> Tensor | None:
        """(V,) picks per code since the last restart on this rank (None before any training pass)."""
        return self._counts_since_restart

    @torch.no_grad()
    def restart_dead_codes(self, min_count: int = 1, generator: torch.Generator | None = None) -> int:
        """Move codes picked fewer than ``min_count`` times since the last restart onto recent residuals.

        Identical on every DDP rank: the counts are all-reduced (so all ranks agree which codes are
        dead), rank 0 draws the replacements from its bank, and the whole codebook is broadcast from
        rank 0. Returns the number of codes restarted (the same on every rank) and resets tracking.
        Note the optimizer's moments for the moved rows are left as they are.
        """
        W = self.codebook.weight
        counts = self._counts_since_restart
        counts = torch.zeros(self.codebook_size, dtype=torch.long, device=W.device) if counts is None else counts.to(W.device).clone()
        distributed = dist.is_available() and dist.is_initialized()
        if distributed:
            dist.all_reduce(counts, op=dist.ReduceOp.SUM)
        dead = (counts < min_count).nonzero().flatten()
        n_dead = int(dead.numel())
        bank = torch.cat(self._bank, 0).to(W.device) if self._bank else None
        if n_dead and bank is not None and bank.shape[0] > 0:
            if not distributed or dist.get_rank() == 0:
                gen_device = generator.device if generator is not None else torch.device("cpu")
                pick = torch.randint(0, bank.shape[0], (n_dead,), generator=generator, device=gen_device)
                W[dead] = bank[pick.to(W.device)].to(W.dtype)
        elif n_dead:
            n_dead = 0  # nothing to draw from yet (no training pass on this rank)
        if distributed:
            flag = torch.tensor([n_dead], device=W.device)
            dist.broadcast(flag, src=0)
            n_dead = int(flag.item())
            dist.broadcast(W.data, src=0)
        self._counts_since_restart = None
        self._bank = []
        return n_dead

    # ------------------------------------------------------------------ inference / world model
    @torch.no_grad()
    @float32
    def encode(self, f_BCSS: Tensor) -> list[Tensor]:
        """Latent -> indices per scale, each (B, s_k, s_k) long (the same choices as :meth:`quantize`)."""
        self._check_latent(f_BCSS)
        f_rest = f_BCSS.float().clone()
        out: list[Tensor] = []
        for k, s in enumerate(self.scales):
            r_BCss = self._downsample(f_rest, s)
            idx_Bss = self.nearest_code(r_BCss.permute(0, 2, 3, 1).reshape(-1, self.code_dim)).view(-1, s, s)
            f_rest = f_rest - self.scale_contribution(k, idx_Bss)
            out.append(idx_Bss)
        return out

    def _check_indices(self, idx_list: list[Tensor]) -> None:
        if len(idx_list) != len(self.scales):
            raise ValueError(f"expected indices for {len(self.scales)} scales, got {len(idx_list)}")

    @float32
    def indices_to_fhat(self, idx_list: list[Tensor]) -> Tensor:
        """Indices per scale -> f_hat (B, C, S, S) = sum_k h_k."""
        self._check_indices(idx_list)
        f_hat = None
        for k, idx in enumerate(idx_list):
            h = self.scale_contribution(k, idx)
            f_hat = h if f_hat is None else f_hat + h
        return f_hat  # type: ignore[return-value]

    @float32
    def teacher_forcing_inputs(self, idx_list: list[Tensor]) -> Tensor:
        """The world model's next-scale inputs (B, sum_{k>=2} s_k^2, C).

        Block k (1-based, k = 2..K) is f_hat accumulated over scales < k, area-downsampled to
        s_k x s_k, flattened row-major over (row, col): what is known when scale k is predicted.
        """
        self._check_indices(idx_list)
        B = idx_list[0].shape[0]
        f_hat = idx_list[0].new_zeros(())  # placeholder, replaced at k = 0
        blocks: list[Tensor] = []
        for k in range(len(self.scales) - 1):
            h = self.scale_contribution(k, idx_list[k])
            f_hat = h if k == 0 else f_hat + h
            nxt = self._downsample(f_hat, self.scales[k + 1])
            blocks.append(nxt.flatten(2).transpose(1, 2))
        if not blocks:
            return self.codebook.weight.new_zeros(B, 0, self.code_dim)
        return torch.cat(blocks, dim=1)

    @float32
    def next_scale_input(self, k: int, f_hat_BCSS: Tensor | None, idx_k: Tensor) -> tuple[Tensor, Tensor | None]:
        """One inference step: add scale ``k`` (0-based) to f_hat, return the input for scale k + 1.

        ``f_hat_BCSS`` is f_hat over scales < k (None or zeros at k = 0), ``idx_k`` (B, s_k, s_k).
        Returns ``(f_hat over scales <= k, x_next (B, s_{k+1}^2, C))``; at the last scale x_next is None.
        The blocks equal :meth:`teacher_forcing_inputs` scale by scale.
        """
        if not 0 <= k < len(self.scales):
            raise ValueError(f"scale index k={k} outside 0..{len(self.scales) - 1}")
        h = self.scale_contribution(k, idx_k)
        f_hat = h if f_hat_BCSS is None or k == 0 else f_hat_BCSS.float() + h
        if k == len(self.scales) - 1:
            return f_hat, None
        nxt = self._downsample(f_hat, self.scales[k + 1])
        return f_hat, nxt.flatten(2).transpose(1, 2)
