"""``TrainConfig``: the optimisation and run-control settings shared by both training stages.

The model's own config (``TokenizerConfig``, the world model's config) stays with the model; this
one says *how* to train it: the global batch, AdamW, warmup + cosine, clipping, precision, and
how often to log, validate and checkpoint. It is saved inside every checkpoint so that
``--resume`` can refuse to continue a run under different settings.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["TrainConfig"]

Precision = Literal["fp32", "bf16", "fp16"]


@dataclass
class TrainConfig:
    """How to train. ``batch_size`` is the *global* batch of one optimizer step.

    ``batch_size = world_size x grad_accum x micro-batch``: each of W ranks runs ``grad_accum``
    forward / backward passes of ``batch_size / (W * grad_accum)`` samples per step. Keeping the
    global batch fixed (not the per-rank one) is what makes a 2-process run, or a run that
    accumulates gradients over micro-batches, follow the same optimisation trajectory as one
    process on the whole batch, so the world size and the accumulation are deployment details
    (memory, speed), not hyperparameters.
    """

    batch_size: int = 8  # global, over all ranks and micro-batches; world size x grad_accum must divide it
    grad_accum: int = 1  # micro-batches per optimizer step on each rank (gradients summed, then one update)
    lr: float = 2e-4  # peak learning rate, reached at the end of warmup
    min_lr_ratio: float = 0.0  # cosine decays from lr to lr * min_lr_ratio at max_steps
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    warmup_steps: int = 100  # linear warmup to lr over this many steps (schedule.py); > max_steps = a truncated ramp
    max_steps: int = 10_000  # total optimiser steps; also the length of the cosine schedule
    max_minutes: float | None = None  # wall-clock budget for this invocation (None = no limit)
    grad_clip: float | None = 1.0  # max global grad-norm; None or 0 disables clipping
    precision: Precision = "fp32"  # autocast dtype: "bf16" (CPU/CUDA), "fp16" (CUDA, with GradScaler)
    ckpt_every: int = 1000  # steps between periodic checkpoints (a final one is always written)
    keep_checkpoints: int = 2  # complete checkpoints kept on disk (the newest ones)
    log_every: int = 10  # steps between metric log lines (CSV / TensorBoard)
    val_every: int = 1000  # steps between validations (0 = only at the end)
    val_batches: int | None = None  # cap, in global batches, per validation (None = the whole split)
    seed: int = 0
    num_workers: int = 2  # DataLoader workers per rank
    device: str = "auto"  # "auto" (cuda:LOCAL_RANK if CUDA is available, else cpu), "cpu", "cuda"
    deterministic: bool = False  # CUDA: deterministic kernels (bit-exact resume on GPU; slower). CPU always is.
    detect_anomaly: bool = False  # torch.autograd anomaly mode (slow; debugging only)

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.grad_accum < 1:
            raise ValueError(f"grad_accum must be >= 1, got {self.grad_accum}")
        if self.batch_size % self.grad_accum != 0:  # (the world size is checked by micro_batch, at run time)
            raise ValueError(f"grad_accum {self.grad_accum} does not divide batch_size {self.batch_size} (the global batch)")
        if not (self.lr > 0):
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not (0.0 <= self.min_lr_ratio <= 1.0):
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas}")
        if not (self.eps > 0):
            raise ValueError(f"eps must be > 0, got {self.eps}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.max_minutes is not None and not (self.max_minutes > 0):
            raise ValueError(f"max_minutes must be > 0 or null, got {self.max_minutes}")
        if self.grad_clip is not None and self.grad_clip < 0:
            raise ValueError(f"grad_clip must be >= 0 or null, got {self.grad_clip}")
        if self.precision not in ("fp32", "bf16", "fp16"):
            raise ValueError(f"precision must be 'fp32', 'bf16' or 'fp16', got {self.precision!r}")
        if self.ckpt_every < 1:
            raise ValueError(f"ckpt_every must be >= 1, got {self.ckpt_every}")
        if self.keep_checkpoints < 1:
            raise ValueError(f"keep_checkpoints must be >= 1, got {self.keep_checkpoints}")
        if self.log_every < 1:
            raise ValueError(f"log_every must be >= 1, got {self.log_every}")
        if self.val_every < 0:
            raise ValueError(f"val_every must be >= 0, got {self.val_every}")
        if self.val_batches is not None and self.val_batches < 1:
            raise ValueError(f"val_batches must be >= 1 or null, got {self.val_batches}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {self.device!r}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")

    def micro_batch(self, world_size: int) -> int:
        """The batch of one forward / backward pass on one rank: ``batch_size / (world_size * grad_accum)``.

        Refuses a global batch that the world size times ``grad_accum`` does not divide.
        """
        parts = world_size * self.grad_accum
        if self.batch_size % parts != 0:
            raise ValueError(
                f"batch_size {self.batch_size} (global) is not divisible by world size {world_size} x "
                f"grad_accum {self.grad_accum} = {parts}; choose a batch_size that is a multiple of {parts}"
            )
        return self.batch_size // parts
