"""Run by ``torchrun`` from test_train_ddp.py: train the toy stage, write the final weights.

Usage: torchrun --nproc_per_node W train_ddp_worker.py RUN_DIR STEPS GLOBAL_BATCH [--stop-at N] [--grad-accum A]
"""

from __future__ import annotations

import argparse
import gc
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_toy_stage import ToyStage  # noqa: E402

from occtens.train.config import TrainConfig  # noqa: E402
from occtens.distributed import shutdown_distributed  # noqa: E402
from occtens.train.trainer import Trainer  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("run_dir")
    p.add_argument("steps", type=int)
    p.add_argument("batch", type=int)
    p.add_argument("--stop-at", type=int)
    p.add_argument("--grad-accum", type=int, default=1)
    a = p.parse_args()
    cfg = TrainConfig(batch_size=a.batch, grad_accum=a.grad_accum, lr=1e-2, warmup_steps=1, max_steps=a.steps,
                      log_every=1, val_every=0, ckpt_every=1000, num_workers=0, grad_clip=1.0, device="cpu")
    trainer = Trainer(ToyStage(n_train=20, n_val=7), cfg, a.run_dir, progress=False, tensorboard=False)
    trainer.fit(stop_at_step=a.stop_at)
    # free the DDP wrapper (its reducer holds the process group) before the group: a gloo group
    # still referenced at interpreter exit can abort the process, as occtens.train.cli explains
    del trainer
    gc.collect()
    shutdown_distributed()


if __name__ == "__main__":
    main()
