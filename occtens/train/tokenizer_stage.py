"""Stage 1: train the scene tokenizer (and fit the motion tokenizer) on single occupancy frames.

:class:`TokenizerStage` plugs the tokenizer area's pieces into the shared :class:`Trainer`:
``SceneTokenizer`` + ``TokenizerLoss`` on ``OccFrames`` (contracts 4, 7, 10). Per step it logs
the loss terms, voxel accuracy (all voxels and occupied voxels only, as sums / counts) and the
fraction of the codebook each scale uses. How it trains is the :class:`TokenizerRecipe` (loss
weights, restarts, warm-up, augmentation), apart from the network's :class:`TokenizerConfig`:
every ``restart_every`` steps it calls the quantizer's dead-code restart (identical on every rank)
with a generator seeded from (seed, step), so a resumed run restarts the same codes as an
uninterrupted one; with ``quantizer_warmup`` the decoder's input moves from F to f_hat over the
first steps, a function of the step alone.
Validation reports reconstruction mIoU / IoU on the val split with the evaluation area's
``SemanticIoU`` (OccWorld protocol, free excluded) and codebook usage / perplexity with
``CodebookUsage``, counts summed over ranks.

Run folder (what ``occtens train tokenizer --out RUN_DIR`` leaves; its paths:
:class:`occtens.runs.TokenizerRun`)::

    RUN_DIR/config.json + model.safetensors   the trained SceneTokenizer (load_tokenizer(RUN_DIR))
    RUN_DIR/tokenizer_recipe.json             the TokenizerRecipe it was trained with (fitted class weights included)
    RUN_DIR/motion_tokenizer.json             MotionTokenizer fitted on the train split's relative motions
    RUN_DIR/motion_tokenizer_report.json      its round-trip error and planning-L2 floor on the train split
    RUN_DIR/run.json                          the full preset + data arguments this run was started with,
                                              the data's checksums (occtens.train.inputs)
    RUN_DIR/train_config.json, metrics.csv, tb/, checkpoints/   (the trainer's)
    RUN_DIR/train.lock                        held while a trainer runs (occtens.train.lock)
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import torch
from torch import nn

from occtens.config import from_dict, to_dict
from occtens.data.check import check_split_headers
from occtens.data.index import SceneIndex
from occtens.data.windows import OccFrames, collate_frames
from occtens.distributed import DistEnv
from occtens.eval.metrics import CodebookUsage, SemanticIoU
from occtens.io import atomic_write_json, read_json
from occtens.pretrained import CheckpointError
from occtens.runs import MOTION_FILE, MOTION_REPORT_FILE, RECIPE_FILE, TokenizerRun  # the run's file names
from occtens.tokenizer.config import MotionTokenizerConfig, TokenizerConfig, TokenizerRecipe
from occtens.tokenizer.losses import TokenizerLoss, class_balanced_weights
from occtens.tokenizer.motion import MotionTokenizer, MotionTokenizerError, split_motions
from occtens.tokenizer.scene import SceneTokenizer, save_tokenizer
from occtens.train.logging import MetricWindow
from occtens.train.trainer import TrainStage

__all__ = ["TokenizerStage", "quantizer_warmup_mix", "random_bev_symmetry", "class_counts",
           "MOTION_FILE", "MOTION_REPORT_FILE", "RECIPE_FILE", "load_recipe"]



def load_recipe(run_dir: str | Path) -> TokenizerRecipe:
    """The :class:`TokenizerRecipe` a tokenizer run in ``run_dir`` trained with."""
    path = TokenizerRun(run_dir).recipe
    d = read_json(path, "tokenizer recipe", CheckpointError)
    try:
        return from_dict(TokenizerRecipe, d)
    except ValueError as e:
        raise CheckpointError(f"{path}: {e}") from None


def class_counts(frames: OccFrames, num_classes: int, max_frames: int = 64) -> np.ndarray:
    """(K,) voxel counts per class over up to ``max_frames`` frames spread evenly over ``frames``.

    Deterministic (no RNG), so every DDP rank and every resume counts the same frames.
    """
    n = len(frames)
    if n == 0:
        raise ValueError("no frames to count classes on (empty split)")
    pick = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))
    counts = np.zeros(num_classes, dtype=np.int64)
    for i in pick:
        counts += np.bincount(np.asarray(frames[int(i)]["labels"]).reshape(-1), minlength=num_classes)[:num_classes]
    return counts


def random_bev_symmetry(labels_BXYZ: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Each frame under one of the 8 symmetries of the square BEV plane, drawn uniformly.

    Draws from ``generator`` (default: the global torch RNG, whose state the trainer checkpoints,
    so a resumed run draws what an uninterrupted one would).
    """
    B, X, Y, _ = labels_BXYZ.shape
    flips = torch.randint(0, 2, (B, 3), generator=generator).tolist()
    out = []
    for b, (fx, fy, swap) in enumerate(flips):
        v = labels_BXYZ[b]
        dims = [d for d, f in ((0, fx), (1, fy)) if f]
        if dims:
            v = torch.flip(v, dims)
        if swap and X == Y:
            v = v.transpose(0, 1)
        out.append(v)
    return torch.stack(out).contiguous()


def quantizer_warmup_mix(step: int, warmup: int) -> float:
    """How far the decoder's input is from F towards f_hat in the training step after ``step`` updates.

    Linear: (step + 1) / warmup, so the first step already quantizes a little and step
    ``warmup - 1`` (the warmup-th update) is fully quantized; 1 with no warm-up.
    """
    return 1.0 if warmup <= 0 else min(1.0, (step + 1) / warmup)


class TokenizerStage(TrainStage):
    """Scene-tokenizer training on ``OccFrames`` of ``index``'s ``train_split`` (val on ``val_split``)."""

    name = "tokenizer"

    def __init__(
        self,
        cfg: TokenizerConfig,
        index: SceneIndex,
        *,
        recipe: TokenizerRecipe | None = None,
        motion_cfg: MotionTokenizerConfig | None = None,
        index_path: str | Path | None = None,
        train_split: str | None = "train",
        val_split: str | None = "val",
        seed: int = 0,
        cache: bool | int = False,
    ) -> None:
        where = str(index_path) if index_path is not None else "the scene index"
        cfg.grid_spec().check_fits(index.grid, where, "the tokenizer",
                                   "; pick a preset for this dataset or set tokenizer.grid / tokenizer.grid_shape")
        for split in (train_split, val_split):
            if split is not None and split not in index.splits:
                raise ValueError(f"{where}: has no split {split!r}; splits: {sorted(index.splits)}")
            if split is not None:
                check_split_headers(index, split, where)  # a bad label file fails now, not mid-run
        recipe = recipe if recipe is not None else TokenizerRecipe()
        recipe.validate()
        recipe.check_fits(cfg)
        self.cfg, self.index, self.where = cfg, index, where
        self.motion_cfg = motion_cfg
        self.train_split, self.val_split = train_split, val_split
        self.seed = seed
        self.cache = cache
        if recipe.loss.class_balance > 0 and recipe.loss.class_weights is None and train_split is not None:
            # fitted before training starts, so the saved recipe carries the weights used
            counts = class_counts(OccFrames(index, train_split), cfg.num_classes)
            weights = class_balanced_weights(counts, recipe.loss.class_balance)
            recipe = dataclasses.replace(recipe, loss=dataclasses.replace(recipe.loss, class_weights=weights))
        self.recipe = recipe
        self.loss_fn = TokenizerLoss(recipe.loss, cfg.free_index)
        self.model: SceneTokenizer | None = None

    # ------------------------------------------------------------------ what the trainer asks
    def build_model(self) -> nn.Module:
        self.model = SceneTokenizer(self.cfg, restart_bank_size=self.recipe.restart_bank_size)
        return self.model

    @property
    def find_unused_parameters(self) -> bool:  # type: ignore[override]
        """True when some shared Phi conv serves no scale (e.g. 2 scales, 4 Phis): DDP must know."""
        if self.model is None:
            return False
        q = self.model.quantizer
        return len({q.phi_index(k) for k in range(len(q.scales))}) < len(q.phis)

    def model_config(self) -> TokenizerConfig:
        return self.cfg

    def train_dataset(self) -> OccFrames:
        return OccFrames(self.index, self.train_split, cache=self.cache)

    def val_dataset(self) -> OccFrames | None:
        if self.val_split is None:
            return None
        return OccFrames(self.index, self.val_split, cache=self.cache)

    def data_description(self) -> str:
        return f"split {self.train_split!r} of {self.where}"

    def collate(self, items: list[Any]) -> Any:
        return collate_frames(items)

    # ------------------------------------------------------------------ steps
    def training_step(self, model: nn.Module, batch: Mapping[str, Any],
                      step: int) -> tuple[torch.Tensor, dict[str, Any]]:
        labels_BXYZ = batch["labels"]
        if self.recipe.augment:
            labels_BXYZ = random_bev_symmetry(labels_BXYZ)
        mix = quantizer_warmup_mix(step, self.recipe.quantizer_warmup)
        out = model(labels_BXYZ, quantizer_mix=mix)
        loss, parts = self.loss_fn(out, labels_BXYZ)
        metrics: dict[str, Any] = dict(parts)
        if self.recipe.quantizer_warmup:
            metrics["quantizer_mix"] = mix
        with torch.no_grad():
            gt = out.flat_labels(labels_BXYZ)
            hit = out.logits_flat.argmax(1).eq(gt)
            occ = gt != self.cfg.free_index
            metrics["acc"] = hit.float().mean()  # voxel accuracy (equal voxels per sample: a batch mean)
            metrics["acc_occupied"] = ((hit & occ).sum().float(), occ.sum().float())  # on non-free voxels
            for k, u in enumerate(out.usage):
                metrics[f"usage_s{k}"] = (u > 0).float().mean()  # fraction of codes this rank's batch used
        return loss, metrics

    def on_step_end(self, model: nn.Module, step: int, env: DistEnv) -> Mapping[str, Any] | None:
        every = self.recipe.restart_every
        if not every or step % every != 0:
            return None
        g = torch.Generator()
        g.manual_seed(self.seed * 1_000_003 + step)
        n = model.quantizer.restart_dead_codes(self.recipe.restart_min_count, generator=g)
        # the same number on every rank: log it as a plain scalar (a rank-mean of equal values)
        return {"codes_restarted": float(n)}

    def validate(self, model: nn.Module, batches: Iterable[Any], env: DistEnv) -> dict[str, float]:
        grid = self.cfg.grid_spec()
        iou = SemanticIoU(grid.num_classes, grid.free_index, steps=1, class_names=list(grid.class_names))
        usage = CodebookUsage(self.cfg.codebook_size, len(self.cfg.scales))
        window = MetricWindow()
        for batch in batches:
            labels = batch["labels"]
            out = model(labels)
            loss, parts = self.loss_fn(out, labels)
            window.add({"loss": loss, **{k: v for k, v in parts.items()}}, default_count=labels.shape[0])
            iou.update(out.predicted_labels(), labels)
            usage.update(out.indices)
        iou.all_reduce()
        usage.all_reduce()
        res: dict[str, float] = window.reduce(env.device)
        r = iou.compute()
        res["miou"], res["iou"], res["miou_present"] = r["miou"][0], r["iou"][0], r["miou_present"][0]
        for name, v in r["per_class_iou"].items():
            res[f"iou_{name}"] = v[0]
        u = usage.compute()
        res["codebook_usage"] = u["usage_all"]
        res["codebook_perplexity"] = u["perplexity_all"]
        for k, v in enumerate(u["usage"]):
            res[f"codebook_usage_s{k}"] = v
        return res

    # ------------------------------------------------------------------ start / end
    def on_fit_start(self, model: nn.Module, run_dir: Path, env: DistEnv, resumed: bool) -> None:
        """Saves the recipe (a resume must train with the one saved); rank 0 fits the motion tokenizer."""
        self._save_recipe(run_dir, env, resumed)
        if self.motion_cfg is None or not env.is_main:
            return
        per_scene = split_motions(self.index, self.train_split)
        motions = np.concatenate(per_scene, 0) if per_scene else np.zeros((0, 3))
        tok = MotionTokenizer(self.motion_cfg)
        try:
            tok.fit(motions)
        except MotionTokenizerError as e:
            if not tok.fitted:
                warnings.warn(f"{self.where}: motion tokenizer not fitted ({e})", stacklevel=2)
                return
        run = TokenizerRun(run_dir)
        tok.save(run.motion_tokenizer)
        if per_scene:
            # round trip over whole scenes (windows never straddle two scenes)
            report = tok.round_trip_error(per_scene)
            atomic_write_json(run.motion_report, {
                "split": self.train_split, "fit_motions": int(motions.shape[0]), "sequences": len(per_scene),
                "range_min": tok.range_min.tolist(), "range_max": tok.range_max.tolist(),
                "zero_bin": tok.zero_bin.tolist(), **report})

    def _save_recipe(self, run_dir: Path, env: DistEnv, resumed: bool) -> None:
        """Rank 0 writes RECIPE_FILE; on resume every rank first refuses a recipe other than the saved one."""
        path = TokenizerRun(run_dir).recipe
        now = to_dict(self.recipe)
        if resumed and path.is_file():
            saved = to_dict(load_recipe(run_dir))
            if saved != now:
                diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
                raise CheckpointError(f"{path}: cannot resume under a different tokenizer recipe (differs in {diff})")
        if env.is_main:
            atomic_write_json(path, now)

    def export(self, model: nn.Module, run_dir: Path) -> None:
        save_tokenizer(run_dir, model)

    # dead-code tracking lives outside the model's state_dict; it must survive a resume
    def state_dict(self) -> dict[str, Any]:
        return {} if self.model is None else {"quantizer": self.model.quantizer.tracking_state()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if self.model is not None and state.get("quantizer"):
            self.model.quantizer.load_tracking_state(state["quantizer"])
