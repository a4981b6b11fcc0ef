"""Learning-rate schedule: linear warmup, then cosine decay to ``lr * min_lr_ratio``.

``lr_factor(cfg, step)`` is the multiplier of the peak ``lr`` used for the optimiser update that
follows ``step`` completed updates (step 0 = the first update), and ``lr_at(cfg, step)`` the rate
itself. Both are pure functions of the config and the step: a resumed run rebuilds its scheduler
at the checkpoint's step (:func:`build_scheduler`) and gets exactly the learning rates of an
uninterrupted one, under the resumed config (which may extend ``max_steps``).

- warmup (``step < warmup_steps``): ``(step + 1) / warmup_steps`` - the first update already
  moves (factor 1/W, not 0), the W-th update uses the peak (a run shorter than its warmup, e.g. a
  smoke test with ``--max-steps 2``, simply ends on the ramp);
- decay: with ``p = (step - warmup_steps) / (max_steps - warmup_steps)`` in [0, 1),
  ``min_ratio + (1 - min_ratio) * 0.5 * (1 + cos(pi * p))``; past ``max_steps`` it stays at
  ``min_ratio``.
"""

from __future__ import annotations

import functools
import math

import torch

from occtens.train.config import TrainConfig

__all__ = ["lr_factor", "lr_at", "build_scheduler"]


def lr_factor(cfg: TrainConfig, step: int) -> float:
    """The multiple of ``cfg.lr`` for the update after ``step`` completed updates."""
    if step >= cfg.max_steps:
        return cfg.min_lr_ratio
    if step < cfg.warmup_steps:  # (warmup_steps >= max_steps: the run ends on the ramp)
        return (step + 1) / cfg.warmup_steps
    p = (step - cfg.warmup_steps) / (cfg.max_steps - cfg.warmup_steps)
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * p))


def lr_at(cfg: TrainConfig, step: int) -> float:
    """The learning rate of the update after ``step`` completed updates."""
    return cfg.lr * lr_factor(cfg, step)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig,
                    step: int = 0) -> torch.optim.lr_scheduler.LambdaLR:
    """LambdaLR over every param group, positioned for the update after ``step`` completed updates.

    Each group's rate is its ``initial_lr`` (the peak, ``cfg.lr`` unless the stage's groups set
    their own) times :func:`lr_factor`, so the default group follows :func:`lr_at`. ``step > 0``
    (a resume) needs the optimizer's ``initial_lr`` entries, which its restored state_dict holds.
    """
    return torch.optim.lr_scheduler.LambdaLR(optimizer, functools.partial(lr_factor, cfg), last_epoch=step - 1)
