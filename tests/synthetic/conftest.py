"""A tiny synthetic dataset shared by the synthetic-world tests (generated once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from occtens.data.synthetic import SynthConfig, generate_dataset

TINY = SynthConfig(train_scenes=1, val_scenes=1, frames=5, seed=3, perception_noise=True)


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    """(root, summary) of a 1 train + 1 val scene, 5-frame dataset with the perception copy."""
    root = tmp_path_factory.mktemp("synth") / "tiny"
    summary = generate_dataset(root, TINY)
    return root, summary
