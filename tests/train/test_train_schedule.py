"""Warmup + cosine against a hand computation, and as applied to a real optimizer by LambdaLR."""

from __future__ import annotations

import math

import pytest
import torch

from occtens.train.config import TrainConfig
from occtens.train.schedule import build_scheduler, lr_at, lr_factor


def test_warmup_cosine_hand_values():
    # lr 1, warmup 3, 10 steps, floor 0.1: warmup 1/3, 2/3, 1; cosine over steps 3..9 (7 steps)
    cfg = TrainConfig(lr=1.0, warmup_steps=3, max_steps=10, min_lr_ratio=0.1)
    want = [1 / 3, 2 / 3, 1.0]
    for s in range(3, 10):
        p = (s - 3) / 7
        want.append(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * p)))
    got = [lr_at(cfg, s) for s in range(10)]
    assert got == pytest.approx(want, abs=1e-12)
    assert got[3] == pytest.approx(1.0)  # peak right after warmup
    assert got[9] == pytest.approx(0.1 + 0.45 * (1 + math.cos(math.pi * 6 / 7)))
    assert lr_at(cfg, 10) == pytest.approx(0.1) and lr_at(cfg, 50) == pytest.approx(0.1)


def test_no_warmup_and_all_warmup():
    def factors(warmup, steps, min_ratio=0.0):
        cfg = TrainConfig(warmup_steps=warmup, max_steps=steps, min_lr_ratio=min_ratio)
        return [lr_factor(cfg, s) for s in range(steps + 1)]

    assert factors(0, 4) == pytest.approx([1.0, 0.5 * (1 + math.cos(math.pi / 4)), 0.5,
                                           0.5 * (1 + math.cos(3 * math.pi / 4)), 0.0])
    assert factors(4, 4, 0.2) == pytest.approx([0.25, 0.5, 0.75, 1.0, 0.2])
    assert factors(10, 3) == pytest.approx([0.1, 0.2, 0.3, 0.0])  # a run shorter than its warmup ends on the ramp


def test_scheduler_drives_optimizer_lr():
    cfg = TrainConfig(lr=0.5, warmup_steps=2, max_steps=6, min_lr_ratio=0.0)
    p = torch.nn.Parameter(torch.zeros(2))
    opt = torch.optim.AdamW([p], lr=cfg.lr)
    sched = build_scheduler(opt, cfg)
    seen = []
    for _ in range(6):
        seen.append(opt.param_groups[0]["lr"])  # the rate the next update uses
        p.grad = torch.ones(2)
        opt.step()
        sched.step()
    assert seen == pytest.approx([0.5 * lr_at(cfg, s) / cfg.lr for s in range(6)])
    assert seen == pytest.approx([0.25, 0.5, 0.5, 0.25 * (1 + math.cos(math.pi / 4)), 0.25,
                                  0.25 * (1 + math.cos(3 * math.pi / 4))])


def test_scheduler_built_at_a_step_continues_the_schedule_under_the_new_config():
    """A resume rebuilds the scheduler at the checkpoint's step from the (possibly extended) config.

    Run 3 updates of a 6-step schedule, then rebuild at step 3 for max_steps 10 from the optimizer's
    state_dict (which carries ``initial_lr``): the next rates are lr_at(10-step config, 3, 4, ...).
    """
    short, long = TrainConfig(lr=0.5, warmup_steps=2, max_steps=6), TrainConfig(lr=0.5, warmup_steps=2, max_steps=10)
    p = torch.nn.Parameter(torch.zeros(2))
    opt = torch.optim.AdamW([p], lr=short.lr)
    sched = build_scheduler(opt, short)
    for _ in range(3):
        p.grad = torch.ones(2)
        opt.step()
        sched.step()
    q = torch.nn.Parameter(torch.zeros(2))
    opt2 = torch.optim.AdamW([q], lr=long.lr)
    opt2.load_state_dict(opt.state_dict())
    sched2 = build_scheduler(opt2, long, step=3)
    seen = []
    for _ in range(4):
        seen.append(opt2.param_groups[0]["lr"])
        q.grad = torch.ones(2)
        opt2.step()
        sched2.step()
    assert seen == [lr_at(long, s) for s in range(3, 7)]  # exactly: the same product initial_lr * factor
    assert seen[0] != lr_at(short, 3)  # (the extension moved the cosine: a stale schedule would show)
    with pytest.raises(KeyError, match="initial_lr"):
        build_scheduler(torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=0.5), long, step=3)
