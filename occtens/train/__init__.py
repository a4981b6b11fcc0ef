"""The shared trainer (DDP, checkpoints, bit-exact resume, logs) and the training stages.

- :mod:`occtens.train.config`: ``TrainConfig`` (how to train: global batch, AdamW, schedule, limits).
- :mod:`occtens.train.trainer`: ``Trainer`` + the ``TrainTask`` a stage implements.
- :mod:`occtens.train.tokenizer_stage`: stage 1, the scene tokenizer (``occtens train tokenizer``).
- :mod:`occtens.train.checkpoint`, :mod:`~occtens.train.schedule`, :mod:`~occtens.train.logging`:
  the pieces the trainer is made of (process group and samplers: :mod:`occtens.distributed`).
"""

from occtens.train.config import TrainConfig
from occtens.train.trainer import NonFiniteError, Trainer, TrainResult, TrainTask

__all__ = ["TrainConfig", "Trainer", "TrainTask", "TrainResult", "NonFiniteError"]
