"""Run folders: every file of a run, named in one place.

A saved model is a folder of ``config.json`` + ``model.safetensors`` (:mod:`occtens.pretrained`);
the training stages and the export add their own files around it::

    TokenizerRun (``occtens train tokenizer --out RUN``, occtens.train.tokenizer_stage)
        config.json + model.safetensors      the SceneTokenizer
        tokenizer_recipe.json                the TokenizerRecipe it was trained with
        motion_tokenizer.json                the motion tokenizer fitted on the train split
        motion_tokenizer_report.json         its round-trip error on the train split
        run.json, train_config.json, metrics.csv, tb/, checkpoints/, train.lock   (every run's)

    WorldRun (``occtens train world --out RUN``, occtens.train.world_stage; a shipped export too)
        config.json + model.safetensors      the TENSFormer
        tokenizer/                           a copy of its tokenizer (config.json + model.safetensors)
        motion_tokenizer.json                the motion tokenizer of its pose tokens
        tokens/<split>/                      the token caches it trained on (TokenCache)
        run.json, train_config.json, metrics.csv, tb/, checkpoints/, train.lock
        MANIFEST.json                        only in a shipped-weights export (occtens.shipped)

    TokenCache (``occtens tokenize --out OUT``, occtens.tokenizer.cache)
        manifest.json, motion_tokenizer.json, scenes/<scene>.npz

Each type is a frozen dataclass over the folder's path with a property per file, ``verify()``
(the checks a load runs first: the MANIFEST.json covering the folder, file by file) and ``load()``
(the existing loaders of :mod:`occtens.pretrained` and the areas, imported when called: this module
imports :mod:`occtens.io` only, so the command-line modules name a run's files without loading
torch). A run object is path-like: ``Path(run)`` and ``open``-style calls take it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Sequence

from occtens.io import safe_component

__all__ = [
    "ModelFolder", "TrainRun", "TokenizerRun", "WorldRun", "TokenCache",
    "CONFIG_FILE", "WEIGHTS_FILE", "MANIFEST_FILE", "MOTION_FILE", "MOTION_REPORT_FILE", "RECIPE_FILE",
    "RUN_RECORD", "TRAIN_CONFIG_FILE", "METRICS_CSV", "TB_DIR", "CKPT_DIR", "LOCK_FILE", "TOKENIZER_DIR",
    "TOKENS_DIR", "CACHE_MANIFEST", "SCENES_DIR",
]

# a saved model's (occtens.pretrained reads and writes them)
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
MANIFEST_FILE = "MANIFEST.json"  # a shipped-weights export's record (occtens.shipped writes it)
# a tokenizer run's own files
MOTION_FILE = "motion_tokenizer.json"  # also a world run's and a token cache's copy
MOTION_REPORT_FILE = "motion_tokenizer_report.json"
RECIPE_FILE = "tokenizer_recipe.json"
# every training run's (the trainer, occtens.train.trainer / lock / inputs, spells the same names;
# tests/test_runs.py holds them equal)
RUN_RECORD = "run.json"
TRAIN_CONFIG_FILE = "train_config.json"
METRICS_CSV = "metrics.csv"
TB_DIR = "tb"
CKPT_DIR = "checkpoints"
LOCK_FILE = "train.lock"
# a world run's
TOKENIZER_DIR = "tokenizer"  # its copy of the tokenizer it was trained on
TOKENS_DIR = "tokens"  # tokens/<split>/: its token caches
# a token cache's
CACHE_MANIFEST = "manifest.json"
SCENES_DIR = "scenes"


@dataclass(frozen=True)
class ModelFolder:
    """A saved model: ``config.json`` + ``model.safetensors`` (:func:`occtens.pretrained.save_pretrained`)."""

    path: Path

    MODEL_FILES: ClassVar[tuple[str, ...]] = (CONFIG_FILE, WEIGHTS_FILE)

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    def __fspath__(self) -> str:
        return os.fspath(self.path)

    def __str__(self) -> str:
        return str(self.path)

    @property
    def config(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def weights(self) -> Path:
        return self.path / WEIGHTS_FILE

    @property
    def manifest(self) -> Path:
        """``MANIFEST.json``: present in a shipped-weights export only."""
        return self.path / MANIFEST_FILE

    def file(self, name: str) -> Path:
        """The path of one of the folder's files, by its relative name (e.g. an entry of a file list)."""
        return self.path / name

    def missing(self, names: Sequence[str] | None = None) -> list[str]:
        """The relative names of ``names`` (default: the model files) that are not files here."""
        return [n for n in (self.MODEL_FILES if names is None else names) if not (self.path / n).is_file()]

    def covering_manifest(self) -> Path | None:
        """The folder whose MANIFEST.json vouches for this one (itself, or the export it sits in), or None."""
        from occtens.pretrained import covering_manifest

        return covering_manifest(self.path)

    def read_manifest(self) -> dict[str, Any] | None:
        """This folder's own MANIFEST.json (structure checked, files not: :meth:`verify`), or None."""
        from occtens.pretrained import read_manifest

        return read_manifest(self.path) if self.manifest.exists() else None

    def verify(self, manifest_required: bool = False) -> dict[str, Any] | None:
        """What every weights load checks before reading a file: the MANIFEST.json that covers this
        folder, file by file (:func:`occtens.pretrained.verify_manifest`); returns it, or None for a
        plain run folder (``manifest_required``: refused, ShippedWeightsError naming the file)."""
        from occtens.pretrained import verify_manifest

        folder = self.path if manifest_required else self.covering_manifest()
        return None if folder is None else verify_manifest(folder)


@dataclass(frozen=True)
class TrainRun(ModelFolder):
    """A model folder written by the trainer (:class:`occtens.train.trainer.Trainer`)."""

    @property
    def run_record(self) -> Path:
        """``run.json``: the preset, data and argv the run was started with (occtens.train.inputs)."""
        return self.path / RUN_RECORD

    @property
    def train_config(self) -> Path:
        return self.path / TRAIN_CONFIG_FILE

    @property
    def metrics_csv(self) -> Path:
        return self.path / METRICS_CSV

    @property
    def tensorboard(self) -> Path:
        return self.path / TB_DIR

    @property
    def checkpoints(self) -> Path:
        return self.path / CKPT_DIR

    @property
    def lock(self) -> Path:
        """``train.lock``: held while a trainer runs (occtens.train.lock)."""
        return self.path / LOCK_FILE


@dataclass(frozen=True)
class TokenizerRun(TrainRun):
    """A scene-tokenizer run (``occtens train tokenizer``), or the tokenizer copy inside a world run."""

    @property
    def recipe(self) -> Path:
        return self.path / RECIPE_FILE

    @property
    def motion_tokenizer(self) -> Path:
        return self.path / MOTION_FILE

    @property
    def motion_report(self) -> Path:
        return self.path / MOTION_REPORT_FILE

    def load(self, map_location: Any = "cpu", frozen: bool = False) -> Any:
        """The SceneTokenizer (eval mode; ``frozen``: no gradients, the world model's dependency),
        verified as every weights load is (:func:`occtens.pretrained.load_pretrained_state`)."""
        from occtens.tokenizer.scene import load_frozen_tokenizer, load_tokenizer

        return (load_frozen_tokenizer if frozen else load_tokenizer)(self.path, map_location=map_location)


@dataclass(frozen=True)
class WorldRun(TrainRun):
    """A world-model run (``occtens train world``) or its shipped-weights export."""

    # what load_predictor reads
    PREDICTOR_FILES: ClassVar[tuple[str, ...]] = (
        CONFIG_FILE, WEIGHTS_FILE, MOTION_FILE, f"{TOKENIZER_DIR}/{CONFIG_FILE}", f"{TOKENIZER_DIR}/{WEIGHTS_FILE}")
    # what an export copies: those plus the run's own record (in this order)
    EXPORT_FILES: ClassVar[tuple[str, ...]] = (*PREDICTOR_FILES[:3], RUN_RECORD, *PREDICTOR_FILES[3:])
    # the small files that identify the weights (config.json records its weights' checksum)
    FINGERPRINT_FILES: ClassVar[tuple[str, ...]] = (CONFIG_FILE, MOTION_FILE, f"{TOKENIZER_DIR}/{CONFIG_FILE}",
                                                    MANIFEST_FILE)

    @property
    def tokenizer(self) -> TokenizerRun:
        """The copy of the tokenizer the model was trained on."""
        return TokenizerRun(self.path / TOKENIZER_DIR)

    @property
    def motion_tokenizer(self) -> Path:
        return self.path / MOTION_FILE

    @property
    def tokens(self) -> Path:
        return self.path / TOKENS_DIR

    def token_cache(self, split: str) -> "TokenCache":
        """``tokens/<split>/``: the token cache of one split."""
        return TokenCache(self.path / TOKENS_DIR / split)

    def tokenizer_record(self) -> dict[str, Any]:
        """The tokenizer the model records it was trained on ({"source", "weights_sha256", ...})."""
        from occtens.pretrained import load_pretrained_extra

        return load_pretrained_extra(self.path, "WorldConfig").get("tokenizer") or {}

    def load(self, map_location: Any = "cpu", tokenizer_dir: str | Path | None = None) -> tuple[Any, Any, Any]:
        """(TENSFormer, SceneTokenizer, MotionTokenizer), in eval mode (:func:`occtens.world.predictor.load_world`)."""
        from occtens.world.predictor import load_world

        return load_world(self.path, map_location, tokenizer_dir)

    def predictor(self, grid: Any, **kwargs: Any) -> Any:
        """The model as an evaluation Predictor (:func:`occtens.world.predictor.load_predictor`)."""
        from occtens.world.predictor import load_predictor

        return load_predictor(self.path, grid, **kwargs)


@dataclass(frozen=True)
class TokenCache:
    """A split tokenized once (``occtens tokenize``, :mod:`occtens.tokenizer.cache`)."""

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    def __fspath__(self) -> str:
        return os.fspath(self.path)

    def __str__(self) -> str:
        return str(self.path)

    @property
    def manifest(self) -> Path:
        """``manifest.json``, written last."""
        return self.path / CACHE_MANIFEST

    @property
    def motion_tokenizer(self) -> Path:
        return self.path / MOTION_FILE

    @staticmethod
    def scene_relpath(scene: str) -> str:
        """The relative file name of a scene's tokens, as the manifest records it."""
        return f"{SCENES_DIR}/{safe_component(scene)}.npz"

    def scene_file(self, scene: str) -> Path:
        return self.path / self.scene_relpath(scene)

    def load(self, model: Any = None, data_sha256: str | None = None) -> dict[str, Any]:
        """The checked manifest (:func:`occtens.tokenizer.cache.load_token_cache`)."""
        from occtens.tokenizer.cache import load_token_cache

        return load_token_cache(self.path, model, data_sha256)

    def verify(self, model: Any = None, data_sha256: str | None = None) -> dict[str, Any]:
        """The same checks as :meth:`load`: a complete cache, of ``model`` and of the data when given."""
        return self.load(model, data_sha256)
