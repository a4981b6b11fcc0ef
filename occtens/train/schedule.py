"""Learning-rate schedule: linear warmup, then cosine decay to ``lr * min_lr_ratio``.

``lr_factor(step)`` is the multiplier of the peak ``lr`` used for the optimiser update that
follows ``step`` completed updates (step 0 = the first update). It is a pure function of the
step, so a resumed run gets exactly the learning rates of an uninterrupted one.

- warmup (``step < warmup_steps``): ``(step + 1) / warmup_steps`` - the first update already
  moves (factor 1/W, not 0), the W-th update uses the peak (a run shorter than its warmup, e.g. a
  smoke test with ``--max-steps 2``, simply ends on the ramp);
- decay: with ``p = (step - warmup_steps) / (max_steps - warmup_steps)`` in [0, 1),
  ``min_ratio + (1 - min_ratio) * 0.5 * (1 + cos(pi * p))``; past ``max_steps`` it stays at
  ``min_ratio``.
"""

from __future__ import annotations

import math

import torch

from occtens.train.config import TrainConfig

__all__ = ["WarmupCosine", "lr_at", "build_scheduler"]


class WarmupCosine:
    """Callable step -> lr factor for ``torch.optim.lr_scheduler.LambdaLR``.

    A class (not a closure) so that LambdaLR's ``state_dict`` stores its plain-number fields.
    """

    def __init__(self, warmup_steps: int, max_steps: int, min_ratio: float = 0.0) -> None:
        if warmup_steps < 0 or max_steps < 1:
            raise ValueError(f"bad schedule: warmup_steps={warmup_steps}, max_steps={max_steps}")
        self.warmup_steps = int(warmup_steps)
        self.max_steps = int(max_steps)
        self.min_ratio = float(min_ratio)

    def __call__(self, step: int) -> float:
        if step >= self.max_steps:
            return self.min_ratio
        if step < self.warmup_steps:  # (warmup_steps >= max_steps: the run ends on the ramp)
            return (step + 1) / self.warmup_steps
        p = (step - self.warmup_steps) / (self.max_steps - self.warmup_steps)
        return self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (1.0 + math.cos(math.pi * p))


def lr_at(cfg: TrainConfig, step: int) -> float:
    """The learning rate of the update after ``step`` completed updates."""
    return cfg.lr * WarmupCosine(cfg.warmup_steps, cfg.max_steps, cfg.min_lr_ratio)(step)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """LambdaLR over every param group (each group's ``initial_lr`` is the peak lr)."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, WarmupCosine(cfg.warmup_steps, cfg.max_steps, cfg.min_lr_ratio))
