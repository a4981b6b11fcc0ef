"""Scene tokenizer (multi-scale residual VQ autoencoder) and motion tokenizer.

(docs/architecture.md: The scene tokenizer, The motion tokenizer)

Public API (contracts 7 and 10)::

    cfg = presets.get_preset("cpu").tokenizer            # TokenizerConfig
    tok = SceneTokenizer(cfg)                           # or load_tokenizer(RUN_DIR) (eval mode)
    tok = load_frozen_tokenizer(RUN_DIR)                 # the world model's: eval, no gradients
    idx = tok.encode(labels_BXYZ)                        # [ (B, s_k, s_k) long ] per scale
    f_hat = tok.indices_to_fhat(idx)                     # (B, C, S, S)
    x_tf = tok.teacher_forcing_inputs(idx)               # (B, sum_{k>=2} s_k^2, C): world-model inputs
    f_hat, x_next = tok.next_scale_input(k, f_hat, idx_k)  # the same, one scale at a time (k 0-based)
                                                         # (token paths: float32, autocast off)
    logits = tok.decode(f_hat)                           # (B, num_classes, X, Y, Z)
    labels = tok.decode_labels(f_hat)                    # uint8 (B, X, Y, Z)
    recipe = presets.get_preset("cpu").tokenizer_recipe  # TokenizerRecipe: how it is trained
    out = tok(labels_BXYZ)                               # training pass -> TokenizerOutput
    loss, parts = TokenizerLoss(recipe.loss, cfg.free_index)(out, labels_BXYZ)
    tok.quantizer.restart_dead_codes(recipe.restart_min_count, generator=g)   # every recipe.restart_every steps

    mt = MotionTokenizer(MotionTokenizerConfig()).fit(train_motions_N3)
    tokens = mt.encode(motions_..3); motions = mt.decode(tokens); mt.round_trip_error(seqs)
    bins = mt.split_tokens(tokens); tokens = mt.join_bins(bins); motions = mt.decode_bins(bins)  # (..., 3)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from occtens.lazy import lazy_exports

if TYPE_CHECKING:
    from occtens.tokenizer.config import TokenizerConfig, TokenizerLossConfig, TokenizerRecipe, MotionTokenizerConfig
    from occtens.tokenizer.scene import SceneTokenizer, TokenizerOutput, LabelRangeError, load_tokenizer, load_frozen_tokenizer, save_tokenizer
    from occtens.tokenizer.losses import TokenizerLoss
    from occtens.tokenizer.quantizer import MultiScaleQuantizer
    from occtens.tokenizer.motion import MotionTokenizer

# public name -> its module, imported on first use (importing one module of the package loads no other)
_EXPORTS = {
    "TokenizerConfig": "occtens.tokenizer.config",
    "TokenizerLossConfig": "occtens.tokenizer.config",
    "TokenizerRecipe": "occtens.tokenizer.config",
    "MotionTokenizerConfig": "occtens.tokenizer.config",
    "SceneTokenizer": "occtens.tokenizer.scene",
    "TokenizerOutput": "occtens.tokenizer.scene",
    "TokenizerLoss": "occtens.tokenizer.losses",
    "MultiScaleQuantizer": "occtens.tokenizer.quantizer",
    "MotionTokenizer": "occtens.tokenizer.motion",
    "LabelRangeError": "occtens.tokenizer.scene",
    "load_tokenizer": "occtens.tokenizer.scene",
    "load_frozen_tokenizer": "occtens.tokenizer.scene",
    "save_tokenizer": "occtens.tokenizer.scene",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
