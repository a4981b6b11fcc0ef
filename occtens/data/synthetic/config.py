"""Typed configuration of the synthetic driving world (docs/architecture.md: The synthetic world).

One dataclass holds every knob the ``occtens synth`` command exposes, so the CLI, the Python API
and the benchmark build the same thing from the same numbers.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["STYLES", "SynthConfig"]

STYLES = ("lidar", "clean")


@dataclass
class SynthConfig:
    """What to generate. Every world (scene) is a fresh procedural map drawn from ``seed``.

    ``train_scenes`` / ``val_scenes``: scene counts per split; val scenes are drawn from a
    different branch of the seed tree, so they are different maps, never copies of train ones
    (the val worlds do not depend on ``train_scenes``). The default is 40 train worlds: a scene
    tokenizer fit on 10 memorised them (train-split recon mIoU 60 against val 38), and 40 cost
    under a minute to write on two cores.
    ``frames``: keyframes per scene at ``frame_interval_us`` (2 Hz = 500000 us, as nuScenes).
    A scene is a function of (seed, split, scene index, frames, frame interval): the traffic
    around the ego is spawned along the route it can reach in the scene's duration (at least 20 s:
    the lidar sweeps a whole nuScenes-length sequence, generate.SEQUENCE_FRAMES, whatever the
    frames written), and the ego's drive over the written frames is drawn inside the real motion
    range (traffic.EGO_BAND), so a longer scene is another world, not an extension of the shorter one.
    ``style``: ``"lidar"`` labels what a simulated 32-beam lidar hit over the scene's sweeps,
    as Occ3D does (sparse, fragmented, the default); ``"clean"`` labels the whole world (every
    surface, also what no sensor could see), the older look. ``lidar_sweeps``: lidar sweeps per
    keyframe interval (the keyframe's own included; nuScenes records 10 at 20 Hz; 3 keep generation
    fast and, accumulated over a 40-frame sequence, already give real frames' statistics).
    ``perception_noise``: also write a noised copy of the labels under ``<out>/perception/``.
    ``compress_level``: zlib level of the npz files (1 is ~3x faster than numpy's 6, files
    ~1.6x larger). ``workers``: processes generating scenes in parallel (output is identical
    for any value).
    ``unseen``: write val scenes only, drawn from the "unseen" branch of the seed tree
    (``SeedSequence([seed, 3, scene])``, named ``synth-s<seed>-unseen-<i>``), which no train split of
    any seed ever uses: training draws ``[seed, 1, scene]`` and the ordinary val split ``[seed, 2,
    scene]`` (generate.SPLITS), so no training set can hold one of these worlds. The standard
    "unseen-worlds" benchmark is ``occtens synth --unseen --val-scenes 12`` (configs/unseen_worlds.yaml).
    """

    train_scenes: int = 40
    val_scenes: int = 4
    frames: int = 40
    seed: int = 0
    frame_interval_us: int = 500_000
    style: str = "lidar"
    lidar_sweeps: int = 3
    perception_noise: bool = False
    compress_level: int = 1
    workers: int = 1
    unseen: bool = False

    def validate(self) -> "SynthConfig":
        for name in ("train_scenes", "val_scenes"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"SynthConfig.{name} must be an int >= 0, got {v!r}")
        if self.train_scenes + self.val_scenes == 0:
            raise ValueError("SynthConfig.train_scenes + val_scenes must be > 0 (nothing to generate)")
        if not isinstance(self.frames, int) or self.frames < 1:
            raise ValueError(f"SynthConfig.frames must be an int >= 1, got {self.frames!r}")
        if self.frames > 400:
            # one world and one traffic simulation per scene; beyond ~200 s the region the ego
            # covers (and the traffic in it) makes a scene slow to simulate
            raise ValueError(f"SynthConfig.frames must be <= 400 (200 s at 2 Hz), got {self.frames}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"SynthConfig.seed must be an int >= 0, got {self.seed!r}")
        if not isinstance(self.frame_interval_us, int) or not 50_000 <= self.frame_interval_us <= 5_000_000:
            raise ValueError(
                f"SynthConfig.frame_interval_us must be an int in [50000, 5000000], got {self.frame_interval_us!r}"
            )
        if not isinstance(self.compress_level, int) or not 0 <= self.compress_level <= 9:
            raise ValueError(f"SynthConfig.compress_level must be an int in [0, 9], got {self.compress_level!r}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"SynthConfig.workers must be an int >= 1, got {self.workers!r}")
        if self.style not in STYLES:
            raise ValueError(f"SynthConfig.style must be one of {STYLES}, got {self.style!r}")
        if not isinstance(self.lidar_sweeps, int) or not 1 <= self.lidar_sweeps <= 10:
            raise ValueError(f"SynthConfig.lidar_sweeps must be an int in [1, 10], got {self.lidar_sweeps!r}")
        if not isinstance(self.unseen, bool):
            raise ValueError(f"SynthConfig.unseen must be a bool, got {self.unseen!r}")
        if self.unseen and self.train_scenes:
            raise ValueError(f"SynthConfig.unseen writes val scenes only (worlds no training set holds), "
                             f"got train_scenes={self.train_scenes}")
        if not isinstance(self.perception_noise, bool):
            raise ValueError(f"SynthConfig.perception_noise must be a bool, got {self.perception_noise!r}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
