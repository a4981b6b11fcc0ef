"""The shared trainer (DDP, checkpoints, bit-exact resume, logs) and the training stages.

- :mod:`occtens.train.config`: ``TrainConfig`` (how to train: global batch, AdamW, schedule, limits).
- :mod:`occtens.train.trainer`: ``Trainer`` + the ``TrainStage`` a stage implements.
- :mod:`occtens.train.tokenizer_stage`: stage 1, the scene tokenizer (``occtens train tokenizer``).
- :mod:`occtens.train.world_stage`: stage 2, the TENSFormer (``occtens train world``).
- :mod:`occtens.train.checkpoint`, :mod:`~occtens.train.schedule`, :mod:`~occtens.train.logging`: the
  pieces the trainer is made of (the process group lives in :mod:`occtens.distributed`).

Nothing is imported here, so ``occtens.train.config`` (which the presets use) loads without the trainer.
"""
