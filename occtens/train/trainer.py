"""The one trainer both stages use: a stage says *what* to learn, the Trainer says *how*.

A stage (:class:`TrainStage`) builds the model and its datasets and turns a batch into
``(loss, metrics)``; it knows nothing of devices, processes, precision or checkpoints. The
:class:`Trainer` applies everything else from outside the model, in the habits of torchtitan /
lerobot:

- ``torchrun`` DDP (gloo on CPU, NCCL on CUDA) or a plain single process, same code path; the
  global batch is fixed and the world size divides it (see :mod:`occtens.distributed` for
  why W processes then follow the single-process trajectory);
- gradient accumulation (``grad_accum`` micro-batches per step, each loss divided by
  ``grad_accum``, DDP's all-reduce in the last backward only), so a long-sequence model keeps
  its global batch on less memory: the micro-batches of a step are the same samples as one
  pass over the whole batch (the update is the same for losses that are means of per-sample
  terms; a batch-level statistic such as Lovasz becomes one per micro-batch, as under DDP);
- autocast (bf16 on CPU/CUDA, fp16 on CUDA with a GradScaler), AdamW, linear warmup + cosine,
  global-norm gradient clipping;
- stop by ``max_steps`` (the schedule's length), ``max_minutes`` (this invocation's wall clock),
  SIGTERM / SIGINT, or ``fit(stop_at_step=N)``: every such stop is a normal end that writes a
  final checkpoint and exports the model;
- periodic verified checkpoints (:mod:`occtens.train.checkpoint`) holding weights, optimizer,
  scaler, every rank's RNG states, the data position (epoch + micro-batches consumed in it), the
  partial metric window and the configs, so ``resume=True`` continues bit for bit (the learning
  rate is rebuilt from the step: :func:`occtens.train.schedule.lr_at`);
- a non-finite loss or gradient norm on any rank stops every rank before the optimizer step, with
  the step in the message, and writes no checkpoint;
- rank 0 logs to ``metrics.csv`` and TensorBoard (metrics reduced as sums / counts over ranks)
  and shows a tqdm bar.

Adding a training stage is a new stage module (see :mod:`occtens.train.tokenizer_stage`) plus a
CLI subcommand; the trainer does not change.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import random
import signal
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel as DDP
from torch.utils.data import DataLoader, Dataset, default_collate
from tqdm import tqdm

from occtens.config import save_config, to_dict
from occtens.distributed import (
    DistEnv,
    ResumableDistributedSampler,
    ShardSampler,
    all_gather_objects,
    all_reduce_sum,
    barrier,
    broadcast_object,
    decide_on_main,
    init_distributed,
)
from occtens.precision import bf16_slow_warning
from occtens.pretrained import CheckpointError, check_finite, save_pretrained, state_mismatch
from occtens.train.checkpoint import (
    capture_rng_state,
    latest_checkpoint,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from occtens.train.config import TrainConfig
from occtens.train.logging import CsvLog, MetricWindow, TensorBoardLog
from occtens.train.schedule import build_scheduler

__all__ = ["TrainStage", "Trainer", "TrainResult", "NonFiniteError", "RESUME_MUTABLE_FIELDS", "seed_everything",
           "holds_training_run", "check_fresh_run_dir"]

CKPT_DIR = "checkpoints"
METRICS_CSV = "metrics.csv"
TB_DIR = "tb"
TRAIN_CONFIG_FILE = "train_config.json"

# TrainConfig fields a resumed run may change: run control, not the optimisation it continues.
RESUME_MUTABLE_FIELDS = frozenset(
    {"max_steps", "max_minutes", "ckpt_every", "keep_checkpoints", "log_every", "val_every", "val_batches",
     "num_workers", "device", "deterministic", "detect_anomaly"}
)


def holds_training_run(run_dir: str | Path) -> bool:
    """True when ``run_dir`` has trained already (a checkpoint or a metrics log): a fresh start would
    overwrite it, a resume continues it."""
    run_dir = Path(run_dir)
    return latest_checkpoint(run_dir / CKPT_DIR) is not None or (run_dir / METRICS_CSV).exists()


def check_fresh_run_dir(run_dir: str | Path) -> None:
    """Refuse to start a fresh run in a folder that already holds one (ValueError naming the folder)."""
    if holds_training_run(run_dir):
        raise ValueError(f"{run_dir}: already holds a training run; pass --resume to continue it "
                         "or choose a new --out")


class NonFiniteError(FloatingPointError):
    """Training hit a NaN / inf loss or gradient; raised on every rank, before the poisoned update."""


class TrainStage:
    """What a training stage provides (subclass it): only what the two stages, tokenizer and world, differ in.

    Required: :meth:`build_model`, :meth:`train_dataset`, :meth:`training_step`.
    ``training_step`` receives the model *as wrapped by the trainer* (DDP in a multi-process run:
    call it, so gradients synchronise), one micro-batch (``grad_accum`` of them per optimizer
    step) and ``step``, the updates done so far (the stage's own schedules are pure functions of
    it, so a resumed run is exact without saved state). It returns ``(loss, metrics)``: ``loss`` a
    scalar mean over the micro-batch (all micro-batches have equal size, so the trainer's scaling
    makes the update the mean gradient of the global batch), ``metrics`` a dict of scalars (means
    over the micro-batch) or ``(sum, count)`` pairs.
    The other hooks receive the bare module.
    """

    name: str = "stage"
    find_unused_parameters: bool = False  # DDP option, for models whose forward skips parameters

    def build_model(self) -> nn.Module:
        raise NotImplementedError

    def model_config(self) -> Any | None:
        """The model's config dataclass: saved in checkpoints (a resume must match) and with the export."""
        return None

    def train_dataset(self) -> Dataset:
        raise NotImplementedError

    def val_dataset(self) -> Dataset | None:
        return None

    def data_description(self) -> str:
        """Names the data in error messages (e.g. "split 'train' of INDEX.json")."""
        return "the training dataset"

    def collate(self, items: list[Any]) -> Any:
        return default_collate(items)

    def training_step(self, model: nn.Module, batch: Any, step: int) -> tuple[torch.Tensor, Mapping[str, Any]]:
        raise NotImplementedError

    def validate(self, model: nn.Module, batches: Iterable[Any], env: DistEnv) -> dict[str, float]:
        """Validation over this rank's shard; must return metrics reduced over all ranks (e.g. with
        :meth:`MetricWindow.reduce`). Runs under ``torch.no_grad()``, autocast and ``model.eval()``
        (set by the trainer). Default: no validation."""
        return {}

    def on_fit_start(self, model: nn.Module, run_dir: Path, env: DistEnv, resumed: bool) -> None:
        """Once, after the model is built (and restored on resume), before the first step."""

    def on_step_end(self, model: nn.Module, step: int, env: DistEnv) -> Mapping[str, Any] | None:
        """After each optimizer update (``step`` = updates done). May return extra metrics to log."""
        return None

    def export(self, model: nn.Module, run_dir: Path) -> None:
        """Rank 0, at the end: the model for inference. Default: ``save_pretrained(run_dir, ...)``."""
        cfg = self.model_config()
        if cfg is not None:
            save_pretrained(run_dir, model, cfg)

    def state_dict(self) -> dict[str, Any]:
        """This rank's stage state that is not in the model's state_dict (saved per rank in checkpoints).

        Plain containers, numbers and CPU tensors only (checkpoints load with weights_only).
        ``load_state_dict`` gets ``{}`` when a run resumes with another world size.
        """
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        pass


@dataclass
class TrainResult:
    step: int
    stopped_by: str  # "max_steps" | "max_minutes" | "stop_at" | "signal"
    run_dir: Path
    checkpoint: Path | None
    last_train_metrics: dict[str, float] = field(default_factory=dict)
    last_val_metrics: dict[str, float] = field(default_factory=dict)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _worker_init(worker_id: int) -> None:
    """Forked workers inherit the parent's numpy / python RNG: reseed them from torch's per-worker seed.

    They also ignore SIGTERM and SIGINT. A stop signal sent to the whole process group (Ctrl-C in a
    terminal, Slurm's ``scancel``, ``kill -- -PGID``) reaches the workers too, and a worker that
    dies of it makes the main process raise "DataLoader worker ... is killed" instead of finishing
    its step and writing the final checkpoint. The main process stops them itself when it stops
    (and a worker exits when its parent is gone)."""
    s = torch.initial_seed() % (2**32)
    np.random.seed(s)
    random.seed(s)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_IGN)


def _adamw_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: weight decay on matrices / kernels (ndim >= 2) only, not on biases, norms, scalars."""
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": weight_decay}]
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0})
    return groups


def _to_device(x: Any, device: torch.device) -> Any:
    """A batch on ``device``: tensors, the dicts / lists / tuples holding them, and a batch type that
    moves itself (a ``to(device)`` method, as :class:`occtens.world.model.WorldBatch` has)."""
    if isinstance(x, torch.Tensor):
        return x.to(device, non_blocking=True)
    if dataclasses.is_dataclass(x) and callable(getattr(x, "to", None)):
        return x.to(device)
    if isinstance(x, dict):
        return {k: _to_device(v, device) for k, v in x.items()}
    if isinstance(x, list):
        return [_to_device(v, device) for v in x]
    if isinstance(x, tuple):
        return tuple(_to_device(v, device) for v in x)
    return x


def _stop_reason(time_up: bool, signalled: bool) -> str | None:
    """Why the loop ends after this step, short of its target; None: it goes on.

    Both are requests that some rank saw (agreed in :meth:`Trainer.train_step`); the budget names the
    stop when both arrive in the same step.
    """
    if time_up:
        return "max_minutes"
    if signalled:
        return "signal"
    return None


@dataclass
class _Loop:
    """What :meth:`Trainer.fit` carries from one step to the next."""

    target: int  # the step this fit ends at: max_steps, or an earlier stop_at_step
    deadline: float | None  # time.monotonic() at which max_minutes runs out
    stopped_by: str  # the reason so far; a time / signal stop replaces it
    last_saved_step: int | None  # the step of the newest checkpoint this run has (None: none yet)
    window_t0: float = field(default_factory=time.monotonic)
    window_steps: int = 0  # optimizer steps in the open metric window (for samples_per_s)
    last_train: dict[str, float] = field(default_factory=dict)
    last_val: dict[str, float] = field(default_factory=dict)


class Trainer:
    """Train ``stage`` under ``cfg`` into ``run_dir``. See the module docstring.

    ``resume=True`` continues from ``run_dir/checkpoints/latest`` (or ``resume_from``), and starts
    fresh if the run has no checkpoint yet (so a preemptible job can always pass it). Without it,
    a run folder that already holds checkpoints is refused.
    """

    def __init__(
        self,
        stage: TrainStage,
        cfg: TrainConfig,
        run_dir: str | Path,
        *,
        resume: bool = False,
        resume_from: str | Path | None = None,
        progress: bool = True,
        tensorboard: bool = True,
        env: DistEnv | None = None,
    ) -> None:
        cfg.validate()
        self.stage, self.cfg = stage, cfg
        self.run_dir = Path(run_dir)
        self.ckpt_root = self.run_dir / CKPT_DIR
        self.env = env or init_distributed(cfg.device)
        self.device = self.env.device
        self.progress = progress and self.env.is_main
        self.micro_batch = cfg.micro_batch(self.env.world_size)
        self._configure_device()
        ckpt_path = self._choose_checkpoint(resume, resume_from)
        ckpt = self._load_resumable(ckpt_path)
        self._build_model()
        self.window = MetricWindow()
        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0  # micro-batches this rank has taken from the current epoch
        self.resumed_from: Path | None = ckpt_path
        # per-rank training randomness (dropout, ...) differs between ranks but is reproducible
        seed_everything(cfg.seed + 1 + self.env.rank)
        if ckpt is not None:
            self._restore(ckpt, ckpt_path)
        self.scheduler = build_scheduler(self.optimizer, cfg, self.step)
        self._build_data()
        self.model = self._parallel_model()
        self._open_logs(resuming=ckpt_path is not None or resume, tensorboard=tensorboard)
        stage.on_fit_start(self.raw_model, self.run_dir, self.env, resumed=ckpt is not None)
        self._stop_signal = False

    # ------------------------------------------------------------------ set-up

    def _configure_device(self) -> None:
        if self.cfg.precision == "fp16" and self.device.type != "cuda":
            raise ValueError("precision 'fp16' needs CUDA (GradScaler); use 'bf16' or 'fp32' on CPU")
        slow = bf16_slow_warning(self.device, "precision 'bf16'") if self.cfg.precision == "bf16" else None
        if slow and self.env.is_main:
            warnings.warn(f"{slow} (`occtens train ... --precision fp32`)", RuntimeWarning, stacklevel=3)
        if self.device.type == "cuda":
            # fixed input shapes: let cuDNN pick the fastest kernels, unless bit-exact resume on GPU is asked
            torch.backends.cudnn.benchmark = not self.cfg.deterministic
            if self.cfg.deterministic:
                os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
                torch.use_deterministic_algorithms(True, warn_only=True)

    def _choose_checkpoint(self, resume: bool, resume_from: str | Path | None) -> Path | None:
        """The checkpoint to continue from (None: a fresh run), decided on rank 0 so that every rank agrees."""
        def decide() -> Path | None:
            if resume_from is not None:
                path = Path(resume_from)
            elif resume:
                path = latest_checkpoint(self.ckpt_root)
            else:
                check_fresh_run_dir(self.run_dir)
                path = None
            self.run_dir.mkdir(parents=True, exist_ok=True)
            return path

        return decide_on_main(decide, self.env.is_main)

    def _load_resumable(self, path: Path | None) -> dict[str, Any] | None:
        if path is None:
            return None
        ckpt = load_checkpoint(path)
        self._check_resumable(ckpt, path)
        return ckpt

    def _build_model(self) -> None:
        """The stage's model on the device, its AdamW and GradScaler; seeded identically on every rank."""
        seed_everything(self.cfg.seed)
        raw = self.stage.build_model()
        if not isinstance(raw, nn.Module):
            raise TypeError(f"{type(self.stage).__name__}.build_model() must return an nn.Module, got {type(raw).__name__}")
        self.raw_model = raw.to(self.device)
        self._params = [p for p in self.raw_model.parameters() if p.requires_grad]
        cfg = self.cfg
        self.optimizer = torch.optim.AdamW(
            _adamw_groups(self.raw_model, cfg.weight_decay), lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps
        )
        self.scaler = torch.amp.GradScaler("cuda", enabled=(cfg.precision == "fp16"))

    def _build_data(self) -> None:
        """The training set (at least one global batch), its resumable sampler, and the val set."""
        self.train_data = self.stage.train_dataset()
        n = len(self.train_data)  # type: ignore[arg-type]
        if n == 0:
            raise ValueError(f"{self.stage.data_description()} is empty: nothing to train on")
        if n < self.cfg.batch_size:
            raise ValueError(
                f"{self.stage.data_description()} has {n} sample(s), fewer than one global batch of "
                f"{self.cfg.batch_size}; lower batch_size or add data"
            )
        self.sampler = ResumableDistributedSampler(
            self.train_data, num_replicas=self.env.world_size, rank=self.env.rank, seed=self.cfg.seed, shuffle=True
        )
        self.batches_per_epoch = (n // self.env.world_size) // self.micro_batch  # micro-batches per rank
        self.val_data = self.stage.val_dataset()

    def _parallel_model(self) -> nn.Module:
        """The model the training step calls: DDP around the bare module in a multi-process run."""
        if not self.env.distributed:
            return self.raw_model
        return DDP(
            self.raw_model,
            device_ids=[self.device.index] if self.device.type == "cuda" else None,
            find_unused_parameters=self.stage.find_unused_parameters,
        )

    def _open_logs(self, resuming: bool, tensorboard: bool) -> None:
        """Rank 0: metrics.csv, TensorBoard (both cut back to the resumed step) and the training config."""
        self.csv: CsvLog | None = None
        self.tb: TensorBoardLog | None = None
        if not self.env.is_main:
            return
        resume_step = self.step if resuming else None
        self.csv = CsvLog(self.run_dir / METRICS_CSV, resume_step=resume_step)
        if tensorboard:
            self.tb = TensorBoardLog(self.run_dir / TB_DIR, resume_step=resume_step)
        save_config(self.cfg, self.run_dir / TRAIN_CONFIG_FILE)

    # ------------------------------------------------------------------ checkpoint state

    def _check_resumable(self, ckpt: Mapping[str, Any], path: Path) -> None:
        # a field the checkpoint predates takes its default (the behaviour the run was trained with)
        saved = {**to_dict(TrainConfig()), **ckpt.get("train_config", {})}
        now = to_dict(self.cfg)
        diff = sorted(k for k in set(saved) | set(now) if k not in RESUME_MUTABLE_FIELDS and saved.get(k) != now.get(k))
        if diff:
            detail = ", ".join(f"{k}: {saved.get(k)!r} -> {now.get(k)!r}" for k in diff)
            raise CheckpointError(f"{path}: cannot resume under a different training config ({detail})")
        mc = self.stage.model_config()
        if mc is not None and ckpt.get("model_config") is not None and ckpt["model_config"] != to_dict(mc):
            s, m = ckpt["model_config"], to_dict(mc)
            keys = sorted(k for k in set(s) | set(m) if s.get(k) != m.get(k))
            raise CheckpointError(f"{path}: the checkpoint's model config differs from this run's in {keys}")
        saved = ckpt.get("stage")
        if saved != self.stage.name:
            raise CheckpointError(f"{path}: is a {saved!r} checkpoint, not {self.stage.name!r}")

    def _state(self) -> dict[str, Any] | None:
        """The checkpoint dict on rank 0 (None elsewhere); every rank must call it (it gathers)."""
        per_rank = all_gather_objects({"rng": capture_rng_state(self.device), "window": self.window.state_dict(),
                                       "stage": self.stage.state_dict()})
        if not self.env.is_main:
            return None
        mc = self.stage.model_config()
        return {
            "stage": self.stage.name,
            "world_size": self.env.world_size,
            "epoch": self.epoch,
            "batch_in_epoch": self.batch_in_epoch,
            "train_config": to_dict(self.cfg),
            "model_config": to_dict(mc) if mc is not None else None,
            "model": {k: v.detach().cpu() for k, v in self.raw_model.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            # for inspection: a resume rebuilds the schedule from the step and the config (lr_at)
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
            "ranks": per_rank,  # per rank: RNG states, open metric window, stage state
        }

    def _restore(self, ckpt: Mapping[str, Any], path: Path) -> None:
        """Weights, optimizer (with each group's ``initial_lr``, the schedule's peak), scaler, position, rank state.

        The weights are checked as every other load checks them (occtens.pretrained): they fit the
        model (a one-line summary when not) and are finite (a NaN saved by a diverged run would
        otherwise train on, every loss NaN, until the first step's finite check)."""
        mismatch = state_mismatch(ckpt["model"], self.raw_model)
        if mismatch is not None:
            raise CheckpointError(f"{path}: the checkpoint's weights do not fit the model: {mismatch}")
        check_finite(ckpt["model"], path, self.raw_model)
        self.raw_model.load_state_dict(ckpt["model"], strict=True)
        self.optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler") is not None and self.scaler.is_enabled():
            self.scaler.load_state_dict(ckpt["scaler"])
        self.step = int(ckpt["step"])
        self.epoch = int(ckpt["epoch"])
        self.batch_in_epoch = int(ckpt["batch_in_epoch"])
        self._restore_rank_state(ckpt)

    def _restore_rank_state(self, ckpt: Mapping[str, Any]) -> None:
        """This rank's RNG streams, open metric window and stage state, when the world size is the same."""
        if int(ckpt["world_size"]) == self.env.world_size:
            mine = ckpt["ranks"][self.env.rank]
            restore_rng_state(mine["rng"], self.device)
            self.window.load_state_dict(mine["window"], self.device)
            self.stage.load_state_dict(mine["stage"])
            return
        warnings.warn(
            f"resuming a {ckpt['world_size']}-process checkpoint with {self.env.world_size} processes: "
            "data order and weights continue exactly, per-rank RNG streams are re-seeded",
            stacklevel=3,
        )
        seed_everything(self.cfg.seed + 1 + self.env.rank + 7919 * self.step)
        self.stage.load_state_dict({})  # per-rank stage state does not map onto another world size

    def save(self) -> Path | None:
        """Write a checkpoint of the current state (all ranks call; rank 0 writes)."""
        state = self._state()
        path = None
        if self.env.is_main:
            assert state is not None
            path = save_checkpoint(self.ckpt_root, self.step, state, keep=self.cfg.keep_checkpoints)
        barrier()
        return broadcast_object(path)

    # ------------------------------------------------------------------ data

    def _loader(self, dataset: Dataset, sampler: Any, generator_seed: int) -> DataLoader:
        g = torch.Generator()
        g.manual_seed(generator_seed)
        nw = self.cfg.num_workers
        return DataLoader(
            dataset,
            batch_size=self.micro_batch,
            sampler=sampler,
            drop_last=isinstance(sampler, ResumableDistributedSampler),
            num_workers=nw,
            collate_fn=self.stage.collate,
            pin_memory=self.device.type == "cuda",
            worker_init_fn=_worker_init if nw > 0 else None,
            generator=g,  # worker seeds come from here, not from the global RNG (which resume restores)
            persistent_workers=False,
        )

    def _train_batches(self) -> Iterator[Any]:
        """Endless micro-batches; ``epoch`` / ``batch_in_epoch`` always count the micro-batches handed out.

        The position counts micro-batches, not steps, so an epoch may end inside a step; every
        checkpoint is taken between steps, where it holds ``grad_accum`` x steps micro-batches.
        """
        while True:
            self.sampler.set_position(self.epoch, self.batch_in_epoch, self.micro_batch)
            seed = (self.cfg.seed * 1_000_003 + self.epoch * 7_919 + self.env.rank) % (2**63)
            loader = self._loader(self.train_data, self.sampler, seed)
            got = False
            for batch in loader:
                got = True
                self.batch_in_epoch += 1
                yield batch
            if not got and self.batch_in_epoch == 0:  # pragma: no cover - ruled out by the size check
                raise ValueError(f"{self.stage.data_description()} yields no full batch")
            self.epoch += 1
            self.batch_in_epoch = 0

    # ------------------------------------------------------------------ loop

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.cfg.precision == "fp32":
            return contextlib.nullcontext()
        dtype = torch.bfloat16 if self.cfg.precision == "bf16" else torch.float16
        return torch.autocast(device_type=self.device.type, dtype=dtype)

    def _install_signal_handlers(self) -> list[tuple[int, Any]]:
        if threading.current_thread() is not threading.main_thread():
            return []
        old = []

        def handler(signum: int, frame: Any) -> None:  # noqa: ARG001
            if self._stop_signal:  # a second signal: stop at once (no final checkpoint)
                raise KeyboardInterrupt
            self._stop_signal = True  # the first: finish this step, checkpoint, export

        for s in (signal.SIGTERM, signal.SIGINT):
            old.append((s, signal.signal(s, handler)))
        return old

    def _progress_bar(self) -> Any:
        if not self.progress:
            return None

        return tqdm(total=self.cfg.max_steps, initial=self.step, desc=f"train {self.stage.name}", dynamic_ncols=True,
                    file=sys.stderr)

    def fit(self, stop_at_step: int | None = None) -> TrainResult:
        """Train until ``max_steps`` (or an earlier stop); write the final checkpoint and the export.

        Between steps: a train log line every ``log_every`` steps, validation every ``val_every``,
        a checkpoint every ``ckpt_every``. The last step of a fit (its target or a stop request)
        logs here; its validation and checkpoint are the end's (:meth:`_finish`), written once.
        """
        cfg = self.cfg
        target = cfg.max_steps if stop_at_step is None else min(cfg.max_steps, stop_at_step)
        loop = _Loop(target=target,
                     deadline=time.monotonic() + cfg.max_minutes * 60.0 if cfg.max_minutes else None,
                     stopped_by="stop_at" if target < cfg.max_steps else "max_steps",
                     last_saved_step=self.step if self.resumed_from is not None else None)
        pbar = self._progress_bar()
        old_handlers = self._install_signal_handlers()
        anomaly = torch.autograd.set_detect_anomaly(True) if cfg.detect_anomaly else contextlib.nullcontext()
        batches = self._train_batches()
        self.model.train()
        try:
            with anomaly:
                while self.step < loop.target:
                    loss, lr, stop = self.train_step(batches, loop.deadline)
                    loop.window_steps += 1
                    if pbar is not None:
                        pbar.set_postfix(loss=f"{loss:.4g}", lr=f"{lr:.3g}", refresh=False)
                        pbar.update(1)
                    at_end = stop is not None or self.step == loop.target
                    if self.step % cfg.log_every == 0 or at_end:
                        self._log_train(loop, lr)
                    if at_end:
                        loop.stopped_by = stop or loop.stopped_by
                        break
                    if cfg.val_every and self.step % cfg.val_every == 0:
                        loop.last_val = self.validate()
                    if self.step % cfg.ckpt_every == 0:
                        self.save()
                        loop.last_saved_step = self.step
        except BaseException:
            self.close()
            raise
        finally:
            batches.close()  # releases the DataLoader iterator (and its worker processes)
            for s, h in old_handlers:
                signal.signal(s, h)
            if pbar is not None:
                pbar.close()
        return self._finish(loop)

    def train_step(self, batches: Iterator[Any], deadline: float | None = None) -> tuple[float, float, str | None]:
        """One optimizer update over ``grad_accum`` micro-batches taken from ``batches``.

        Returns the step's loss (its mean over micro-batches and ranks), the learning rate the
        update used and the stop every rank agreed on (:func:`_stop_reason`; None: go on).
        Each micro-batch loss is a mean over its samples: divided by ``grad_accum``, the summed
        gradients are the mean over this rank's share of the global batch, and DDP's average over
        ranks the mean over all of it (DDP all-reduces once, in the last micro-batch's backward).
        """
        accum, fp16 = self.cfg.grad_accum, self.scaler.is_enabled()
        loss_sum = torch.zeros((), device=self.device)
        for i in range(accum):
            batch = _to_device(next(batches), self.device)
            no_sync = isinstance(self.model, DDP) and i < accum - 1
            with self.model.no_sync() if no_sync else contextlib.nullcontext():
                with self._autocast():  # forward and loss
                    loss, metrics = self.stage.training_step(self.model, batch, self.step)
                if not isinstance(loss, torch.Tensor) or loss.numel() != 1:
                    raise TypeError(f"{type(self.stage).__name__}.training_step must return a scalar loss tensor")
                loss = loss.float().reshape(())
                (self.scaler.scale(loss / accum) if fp16 else loss / accum).backward()
            self.window.add({**metrics, "loss": loss.detach()}, default_count=self.micro_batch)
            loss_sum = loss_sum + loss.detach()
        if fp16:
            self.scaler.unscale_(self.optimizer)
        gnorm = torch.nn.utils.clip_grad_norm_(self._params, self.cfg.grad_clip or math.inf)

        # one collective: every rank's loss, non-finite flags and stop requests, so that every rank
        # takes the same decision (a rank that stopped alone would hang the others)
        loss_mean = loss_sum / accum
        time_up = deadline is not None and time.monotonic() >= deadline
        flags = torch.stack([loss_mean, (~torch.isfinite(loss_mean)).float(),
                             (~torch.isfinite(gnorm.detach().float())).float(),
                             torch.tensor(float(time_up), device=self.device),
                             torch.tensor(float(self._stop_signal), device=self.device)])
        loss_ranks, bad_loss, bad_grad, any_time_up, any_signal = all_reduce_sum(flags).tolist()
        if bad_loss or (bad_grad and not fp16):  # fp16: the scaler skips overflowing steps itself
            what = (f"the loss is not finite (NaN/inf) on {int(bad_loss)} rank(s)" if bad_loss
                    else "the gradient norm is not finite (NaN/inf)")
            raise NonFiniteError(f"step {self.step + 1}: {what}; stopped before the update, no checkpoint "
                                 "written from this state" + self._last_ckpt_note())

        lr = self.optimizer.param_groups[0]["lr"]  # the rate this update uses
        if fp16:  # overflowing gradients make the scaler skip the step
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        extra = self.stage.on_step_end(self.raw_model, self.step, self.env)
        # per-step values count for the rank's whole share of the global batch, like the micro-batch means
        self.window.add({"grad_norm": gnorm.detach().float(), **(extra or {})}, default_count=self.micro_batch * accum)
        return loss_ranks / self.env.world_size, lr, _stop_reason(any_time_up > 0, any_signal > 0)

    def _log_train(self, loop: _Loop, lr: float) -> None:
        """Reduce the metric window into one train log line.

        A stop short of max_steps off the ``log_every`` grid leaves the window open: it travels in
        the checkpoint, so the resumed run logs the same values as an uninterrupted one.
        """
        elapsed = max(time.monotonic() - loop.window_t0, 1e-9)
        keep_open = self.step % self.cfg.log_every != 0 and self.step < self.cfg.max_steps
        metrics = self.window.reduce(self.device, clear=not keep_open)
        metrics["lr"] = lr  # the rate of the update just made
        metrics["epoch"] = self.epoch + self.batch_in_epoch / max(1, self.batches_per_epoch)
        metrics["samples_per_s"] = loop.window_steps * self.cfg.batch_size / elapsed
        self._log("train", metrics)
        loop.last_train = metrics
        if not keep_open:
            loop.window_t0, loop.window_steps = time.monotonic(), 0

    def _finish(self, loop: _Loop) -> TrainResult:
        """Every normal end: a final validation, a checkpoint (unless this step has one), the export."""
        last_val = self.validate() or loop.last_val
        if loop.last_saved_step != self.step:
            ckpt = self.save()
        else:
            ckpt = latest_checkpoint(self.ckpt_root) if self.env.is_main else None
        if self.env.is_main:
            self.stage.export(self.raw_model, self.run_dir)
        barrier()
        self.close()
        return TrainResult(step=self.step, stopped_by=loop.stopped_by, run_dir=self.run_dir, checkpoint=ckpt,
                           last_train_metrics=loop.last_train, last_val_metrics=last_val)

    def _last_ckpt_note(self) -> str:
        try:
            p = latest_checkpoint(self.ckpt_root) if self.env.is_main else None
        except CheckpointError:
            p = None
        return f" (last good checkpoint: {p})" if p is not None else ""

    def _log(self, split: str, metrics: Mapping[str, float]) -> None:
        if self.csv is not None:
            self.csv.log(self.step, split, metrics)
        if self.tb is not None:
            self.tb.log(self.step, split, metrics)

    def validate(self) -> dict[str, float]:
        """Run the stage's validation on the val split (each rank its shard, in micro-batches); log on rank 0."""
        if self.val_data is None:
            return {}
        n = len(self.val_data)  # type: ignore[arg-type]
        if n == 0:
            if self.env.is_main:
                warnings.warn("the validation dataset is empty; skipping validation", stacklevel=2)
            return {}
        sampler = ShardSampler(n, self.env.world_size, self.env.rank)
        loader = self._loader(self.val_data, sampler, generator_seed=self.cfg.seed)
        # val_batches counts global batches: grad_accum micro-batches each
        cap = None if self.cfg.val_batches is None else self.cfg.val_batches * self.cfg.grad_accum

        def batches() -> Iterator[Any]:
            for i, b in enumerate(loader):
                if cap is not None and i >= cap:
                    break
                yield _to_device(b, self.device)

        self.raw_model.eval()
        # validation must not move the training RNG streams (resume equality holds either way)
        rng = capture_rng_state(self.device)
        try:
            with torch.no_grad(), self._autocast():
                metrics = dict(self.stage.validate(self.raw_model, batches(), self.env))
        finally:
            restore_rng_state(rng, self.device)
            self.raw_model.train()
        if metrics:
            self._log("val", metrics)
        return metrics

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
            self.tb = None
