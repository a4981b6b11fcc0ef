"""Scene tokenizer (multi-scale residual VQ autoencoder) and motion tokenizer (DESIGN 3.1, 3.2)."""

from occtens.tokenizer.config import MotionTokenizerConfig, TokenizerConfig, TokenizerLossConfig
from occtens.tokenizer.losses import TokenizerLoss
from occtens.tokenizer.quantizer import MultiScaleQuantizer
from occtens.tokenizer.scene import (
    LabelRangeError,
    SceneTokenizer,
    TokenizerOutput,
    load_tokenizer,
    save_tokenizer,
)

__all__ = [
    "TokenizerConfig",
    "TokenizerLossConfig",
    "MotionTokenizerConfig",
    "SceneTokenizer",
    "TokenizerOutput",
    "TokenizerLoss",
    "MultiScaleQuantizer",
    "LabelRangeError",
    "load_tokenizer",
    "save_tokenizer",
]
