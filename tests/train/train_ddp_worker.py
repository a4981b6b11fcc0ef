"""Run by ``torchrun`` from test_train_ddp.py: train the toy task, write the final weights.

Usage: torchrun --nproc_per_node W train_ddp_worker.py RUN_DIR STEPS GLOBAL_BATCH [STOP_AT]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_toy_task import ToyTask  # noqa: E402

from occtens.train.config import TrainConfig  # noqa: E402
from occtens.distributed import shutdown_distributed  # noqa: E402
from occtens.train.trainer import Trainer  # noqa: E402


def main() -> None:
    run_dir, steps, batch = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    cfg = TrainConfig(batch_size=batch, lr=1e-2, warmup_steps=1, max_steps=steps, log_every=1, val_every=0,
                      ckpt_every=1000, num_workers=0, grad_clip=1.0, device="cpu")
    trainer = Trainer(ToyTask(n_train=20, n_val=7), cfg, run_dir, progress=False, tensorboard=False)
    trainer.fit(stop_at_step=int(sys.argv[4]) if len(sys.argv) > 4 else None)
    shutdown_distributed()


if __name__ == "__main__":
    main()
