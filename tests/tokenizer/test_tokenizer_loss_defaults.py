"""The tokenizer loss weights are pinned: the defaults and what each preset trains with.

(docs/architecture.md: The scene tokenizer)
"""

from __future__ import annotations

import dataclasses

import pytest

from occtens.presets import PRESET_NAMES, get_preset
from occtens.tokenizer.config import TokenizerLossConfig

PAPER_WEIGHTS = {"ce": 10.0, "lovasz": 1.0, "geo_scal": 0.3, "sem_scal": 0.5, "vq": 1.0}
# every preset trains with the paper's weights (the cpu and shipped presets through the defaults)
PRESET_WEIGHTS = {"paper": PAPER_WEIGHTS, "cpu": PAPER_WEIGHTS, "shipped": PAPER_WEIGHTS, "tiny": PAPER_WEIGHTS,
                  **{f"cpu-scales{n}": PAPER_WEIGHTS for n in (2, 4, 6, 8)}}


def _weights(loss: TokenizerLossConfig) -> dict[str, float]:
    return {k: getattr(loss, k) for k in PAPER_WEIGHTS}


def _loss_of(obj) -> TokenizerLossConfig:
    """The preset's TokenizerLossConfig wherever the preset keeps it (a tokenizer or a training section)."""
    if isinstance(obj, TokenizerLossConfig):
        return obj
    found = [_loss_of(getattr(obj, f.name)) for f in dataclasses.fields(obj)
             if dataclasses.is_dataclass(getattr(obj, f.name))]
    found = [x for x in found if x is not None]
    return found[0] if found else None


def test_defaults_are_the_papers():
    assert _weights(TokenizerLossConfig()) == PAPER_WEIGHTS


def test_every_preset_is_pinned():
    assert set(PRESET_NAMES) == set(PRESET_WEIGHTS)


@pytest.mark.parametrize("name", sorted(PRESET_WEIGHTS))
def test_preset_loss_weights(name):
    loss = _loss_of(get_preset(name))
    assert loss is not None, f"preset {name} has no TokenizerLossConfig"
    assert _weights(loss) == PRESET_WEIGHTS[name]
