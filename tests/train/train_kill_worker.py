"""Run as a subprocess by test_train_kill.py: the toy stage, slowed down so that it can be killed mid-run.

Usage: python train_kill_worker.py RUN_DIR MAX_STEPS [--resume] [--grad-accum A] [--workers W]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_toy_stage import ToyConfig, ToyStage  # noqa: E402

from occtens.train.config import TrainConfig  # noqa: E402
from occtens.train.trainer import Trainer  # noqa: E402


class SlowToy(ToyStage):
    def training_step(self, model, batch, step):
        time.sleep(0.01)  # wall time only: no effect on the numbers
        return super().training_step(model, batch, step)


def main() -> None:
    run_dir, steps = sys.argv[1], int(sys.argv[2])
    accum = int(sys.argv[sys.argv.index("--grad-accum") + 1]) if "--grad-accum" in sys.argv else 1
    workers = int(sys.argv[sys.argv.index("--workers") + 1]) if "--workers" in sys.argv else 0
    cfg = TrainConfig(batch_size=4, grad_accum=accum, lr=1e-2, warmup_steps=5, max_steps=steps, log_every=3, val_every=0,
                      ckpt_every=7, keep_checkpoints=2, num_workers=workers, device="cpu", seed=3)
    res = Trainer(SlowToy(cfg=ToyConfig(dropout=0.2)), cfg, run_dir, resume="--resume" in sys.argv,
                  progress=False, tensorboard=False).fit()
    print(f"STOPPED {res.stopped_by} {res.step}", flush=True)


if __name__ == "__main__":
    main()
