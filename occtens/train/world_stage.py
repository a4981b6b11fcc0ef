"""Stage 2: train the TENSFormer world model on token windows of a frozen tokenizer.

:class:`WorldStage` plugs the world area into the shared :class:`Trainer`: ``TENSFormer`` on
:class:`~occtens.world.data.TokenWindows` of a token cache. Per step: the frozen scene tokenizer
builds the next-scale inputs of every frame (float32, no gradient), the model gives the
teacher-forced logits of the whole window in one pass, and the loss is
``occ_weight * CE(scene tokens) + pose_weight * CE(pose tokens)`` (the pose CE is the sum of its
three factorised components, i.e. the joint token's negative log-likelihood, averaged over all
frames; frames with no previous frame add nothing). Logged: per-scale token accuracy, pose
accuracy (all three bins right) and per component.

Run folder (``occtens train world --tokenizer TOK_RUN --out RUN_DIR``; its paths:
:class:`occtens.runs.WorldRun`)::

    RUN_DIR/config.json + model.safetensors   the TENSFormer (WorldConfig); extra.tokenizer names
                                              the tokenizer (its source path and weights checksum)
    RUN_DIR/tokenizer/                        a copy of that tokenizer (config.json + weights)
    RUN_DIR/motion_tokenizer.json             the motion tokenizer the pose tokens come from
    RUN_DIR/tokens/{train,val}/               the token caches the run trained on (each records the
                                              checksum of the data it was made from)
    RUN_DIR/run.json, train_config.json, metrics.csv, tb/, checkpoints/
    RUN_DIR/train.lock                        held while a trainer runs (occtens.train.lock)
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path
from typing import Any, Iterable

import torch
import torch.nn.functional as F
from torch import nn

from occtens.data.fingerprint import split_sha256
from occtens.distributed import DistEnv
from occtens.pretrained import CheckpointError, save_pretrained
from occtens.runs import TokenizerRun, WorldRun  # the run folders' layout
from occtens.tokenizer.cache import (
    StaleTokenCacheError,
    TokenCacheError,
    load_token_cache,
    tokenize_split,
    weights_sha256,
)
from occtens.tokenizer.motion import MotionTokenizer
from occtens.tokenizer.scene import SceneTokenizer, load_frozen_tokenizer, load_tokenizer
from occtens.train.logging import MetricWindow
from occtens.train.trainer import TrainStage
from occtens.world.config import WorldConfig, WorldRecipe
from occtens.world.data import TokenWindows, collate_token_windows
from occtens.world.model import TENSFormer, WorldBatch, unflatten_scales
from occtens.world.prior import fit_pose_autoregression

__all__ = ["WorldStage", "world_loss", "progressive_scales", "prepare_world_run", "teacher_forced_logits"]


def progressive_scales(step: int, num_scales: int, progressive_steps: int) -> int:
    """How many scales (coarse first) the occupancy loss covers in the step after ``step`` updates."""
    if progressive_steps <= 0:
        return num_scales
    return max(1, min(num_scales, math.ceil(num_scales * (step + 1) / progressive_steps)))


def world_loss(logits: Any, batch: WorldBatch, cfg: WorldConfig, recipe: WorldRecipe,
               scales_in_loss: int | None = None) -> tuple[torch.Tensor, dict[str, Any]]:
    """(loss, metrics) of one teacher-forced pass (module docstring); metrics as (sum, count) pairs."""
    occ, pose, valid = batch.occ, batch.pose, batch.pose_valid
    K = cfg.num_scales
    kmax = K if scales_in_loss is None else scales_in_loss
    L_loss = sum(cfg.scale_lengths[:kmax])
    occ_logits = logits.occ.float()
    ce = F.cross_entropy(occ_logits[:, :, :L_loss].reshape(-1, cfg.codebook_size), occ[:, :, :L_loss].reshape(-1))
    metrics: dict[str, Any] = {"loss_occ": ce.detach()}
    loss = recipe.occ_weight * ce
    if logits.pose is not None:
        pose_ce_BT = sum(F.cross_entropy(lg.float().flatten(0, 1), pose[..., i].flatten(), reduction="none")
                         for i, lg in enumerate(logits.pose)).reshape(valid.shape)
        # a mean over every frame (frames with no previous frame add 0), not over the valid ones: a
        # per-sample mean, so W ranks of B / W windows average to exactly the loss of one process on B
        pose_loss = (pose_ce_BT * valid).sum() / valid.numel()
        loss = loss + recipe.pose_weight * pose_loss
        metrics["loss_pose"] = ((pose_ce_BT * valid).sum().detach(), valid.sum())
    with torch.no_grad():
        hit = occ_logits.argmax(-1).eq(occ)  # (B, T, L)
        start = 0
        for k, n in enumerate(cfg.scale_lengths):
            metrics[f"acc_s{k + 1}"] = hit[:, :, start:start + n].float().mean()
            start += n
        if logits.pose is not None:
            comp = torch.stack([lg.argmax(-1).eq(pose[..., i]) for i, lg in enumerate(logits.pose)], -1)  # (B, T, 3)
            v = valid.float()
            metrics["acc_pose"] = ((comp.all(-1).float() * v).sum(), v.sum())
            for i, name in enumerate(("dx", "dy", "dtheta")):
                metrics[f"acc_pose_{name}"] = ((comp[..., i].float() * v).sum(), v.sum())
    return loss, metrics


@torch.no_grad()
def next_scale_inputs(tokenizer: SceneTokenizer, cfg: WorldConfig, occ_BTL: torch.Tensor) -> torch.Tensor | None:
    """(B, T, L) scene tokens -> (B, T, M, C) teacher-forcing inputs from the frozen tokenizer,
    float32 (None for NTP, whose inputs are the tokens themselves)."""
    if cfg.variant == "ntp":
        return None
    B, T, L = occ_BTL.shape
    nxt = tokenizer.teacher_forcing_inputs(unflatten_scales(occ_BTL.reshape(B * T, L), cfg.scales))
    return nxt.reshape(B, T, -1, cfg.code_dim)


def teacher_forced_logits(model: nn.Module, tokenizer: SceneTokenizer, cfg: WorldConfig, batch: WorldBatch) -> Any:
    """The teacher-forced pass of one batch of token windows (:mod:`occtens.world.data`): the
    next-scale inputs from the frozen ``tokenizer``, then ``model`` on the batch."""
    return model(dataclasses.replace(batch, next_in=next_scale_inputs(tokenizer, cfg, batch.occ)))


def tokenizer_source(path: str | Path) -> tuple[Path, Path]:
    """``--tokenizer``: (the scene tokenizer's folder, the motion tokenizer's file). A tokenizer run
    holds both; a world run or shipped weights (``weights/cpu``) hold a copy of the tokenizer they
    were trained on in ``tokenizer/`` and its motion tokenizer beside it, so a new world model can be
    trained on the shipped tokenizer by naming the shipped folder."""
    src = Path(path)
    nested = WorldRun(src)
    if nested.tokenizer.config.is_file() and nested.motion_tokenizer.is_file():
        return nested.tokenizer.path, nested.motion_tokenizer
    return src, TokenizerRun(src).motion_tokenizer


def prepare_world_run(tokenizer_dir: str | Path, index: Any, index_path: str | Path, out_dir: str | Path,
                      splits: Iterable[str | None], device: str = "cpu", progress: bool = False,
                      priors: bool = False, retokenize: bool = False) -> dict[str, Any]:
    """Rank 0, before training: copy the tokenizer and its motion tokenizer into ``out_dir`` and
    tokenize each split into ``out_dir/tokens/<split>`` (kept when already made by this tokenizer
    from this data: the cache's ``data_sha256`` equals the split's :func:`split_sha256`).

    Refuses an existing run folder whose tokenizer copy differs from ``tokenizer_dir``'s, and a
    cache made from other data (or before caches recorded their data) unless ``retokenize``
    (``--retokenize``, or a run folder that has not trained yet), which makes it again and says so.
    ``priors``: the caches also hold the warp priors (a world model with ``ego_priors.warp_prior``,
    not in the paper); a cache without them is made again.
    Returns the tokenizer record saved with the world model.
    """
    src, motion_path = tokenizer_source(tokenizer_dir)
    out = Path(out_dir)
    run = WorldRun(out)
    tok = load_tokenizer(src)
    if not motion_path.is_file():
        raise CheckpointError(f"{motion_path}: not found; the world model needs the motion tokenizer the "
                              "tokenizer run fitted (occtens train tokenizer writes it)")
    motion = MotionTokenizer.load(motion_path)
    sha = weights_sha256(tok)
    dst = run.tokenizer.path
    if run.tokenizer.config.is_file():
        have = weights_sha256(load_tokenizer(dst))
        if have != sha:
            raise CheckpointError(f"{dst}: this run was started with another tokenizer (weights checksum "
                                  f"{have[:12]}, --tokenizer {src} has {sha[:12]})")
    else:
        dst.mkdir(parents=True, exist_ok=True)
        for name in TokenizerRun.MODEL_FILES:
            shutil.copyfile(src / name, dst / name)
    if not run.motion_tokenizer.is_file():
        motion.save(run.motion_tokenizer)
    for split in splits:
        if split is None:
            continue
        cache = run.token_cache(split).path
        try:
            if load_token_cache(cache, tok, data_sha256=split_sha256(index, split)).get("priors", False) or not priors:
                continue
        except StaleTokenCacheError as e:
            if not retokenize:
                raise TokenCacheError(f"{e}; pass --retokenize to tokenize {index_path} again (the run then "
                                      "continues on the new tokens)") from None
            print(f"[world] {e}: re-tokenizing split {split!r} of {index_path}", flush=True)
        except TokenCacheError:
            pass
        tokenize_split(tok, index, split, cache, motion, device=device, progress=progress,
                       source={"checkpoint": str(src), "data": str(index_path)}, priors=priors)
    return {"source": str(src.resolve()), "weights_sha256": sha, "motion_vocab_size": motion.vocab_size}


class WorldStage(TrainStage):
    """World-model training on the token caches of ``run_dir`` (made by :func:`prepare_world_run`)."""

    name = "world"

    def __init__(self, cfg: WorldConfig, recipe: WorldRecipe, run_dir: str | Path, tokenizer_record: dict[str, Any],
                 train_split: str = "train", val_split: str | None = "val") -> None:
        recipe.validate()
        self.run_dir = Path(run_dir)
        run = WorldRun(self.run_dir)
        self.tokenizer: SceneTokenizer = load_frozen_tokenizer(run.tokenizer.path)
        motion = MotionTokenizer.load(run.motion_tokenizer)
        self.cfg = cfg.for_tokenizers(self.tokenizer.cfg, motion.cfg.num_bins)
        self.cfg.validate()
        if recipe.window > self.cfg.context_frames:
            raise ValueError(f"world_recipe.window ({recipe.window}) exceeds world.context_frames "
                             f"({self.cfg.context_frames})")
        self.recipe = recipe
        self.tokenizer_record = tokenizer_record
        self.train_split, self.val_split = train_split, val_split
        self._train_windows: TokenWindows | None = None

    def build_model(self) -> nn.Module:
        return TENSFormer(self.cfg)

    def model_config(self) -> WorldConfig:
        return self.cfg

    def _windows(self, split: str) -> TokenWindows:
        cache = WorldRun(self.run_dir).token_cache(split).path
        ds = TokenWindows(cache, self.recipe.window, self.recipe.window_stride,
                          tokenizer=self.tokenizer, lags=self.cfg.pose_lags)
        if self.cfg.reads_warp_prior and not ds.has_priors:
            raise TokenCacheError(f"{ds.cache_dir}: this token cache has no warp priors, which "
                                  "world.ego_priors.warp_prior needs (made by `occtens train world` for such a model)")
        return ds

    def train_dataset(self) -> TokenWindows:
        """Loaded once: the trainer's data and the pose prior's fit (:meth:`on_fit_start`) share it."""
        if self._train_windows is None:
            self._train_windows = self._windows(self.train_split)
        return self._train_windows

    def val_dataset(self) -> TokenWindows | None:
        return None if self.val_split is None else self._windows(self.val_split)

    def data_description(self) -> str:
        return f"the {self.train_split!r} token cache of {self.run_dir} (windows of {self.recipe.window} frames)"

    def collate(self, items: list[Any]) -> WorldBatch:
        return collate_token_windows(items)

    def on_fit_start(self, model: nn.Module, run_dir: Path, env: DistEnv, resumed: bool) -> None:
        self.tokenizer.to(env.device)
        K = self.cfg.pose_lags
        if K > 1 and not resumed:  # the pose autoregression (not in the paper); a resumed run restores it
            ar, report = fit_pose_autoregression(self.train_dataset().scene_motions(), K)
            model.pose_ar.copy_(torch.from_numpy(ar))
            if env.is_main:
                print(f"[world] pose prior: order-{K} autoregression fitted on "
                      f"{report['rows']} train frames; mean |error| in bins (dx, dy, dtheta) "
                      f"{report['mae']} against constant velocity's {report['mae_cv']}", flush=True)

    def training_step(self, model: nn.Module, batch: WorldBatch, step: int) -> tuple[torch.Tensor, dict[str, Any]]:
        scales_in_loss = progressive_scales(step, self.cfg.num_scales, self.recipe.progressive_steps)
        logits = teacher_forced_logits(model, self.tokenizer, self.cfg, batch)
        loss, metrics = world_loss(logits, batch, self.cfg, self.recipe, scales_in_loss)
        if self.recipe.progressive_steps:
            metrics["scales_in_loss"] = float(scales_in_loss)
        return loss, metrics

    def validate(self, model: nn.Module, batches: Iterable[Any], env: DistEnv) -> dict[str, float]:
        window = MetricWindow()
        for batch in batches:
            logits = teacher_forced_logits(model, self.tokenizer, self.cfg, batch)
            loss, metrics = world_loss(logits, batch, self.cfg, self.recipe)
            window.add({"loss": loss, **metrics}, default_count=batch.size)
        return window.reduce(env.device)

    def export(self, model: nn.Module, run_dir: Path) -> None:
        save_pretrained(run_dir, model, self.cfg, extra={"tokenizer": self.tokenizer_record})
