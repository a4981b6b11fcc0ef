"""The TENSFormer world model: config, network, generation loop, data, predictor.

(docs/architecture.md: The TENSFormer, Generation)

- :mod:`occtens.world.config`: ``WorldConfig`` (the network), ``WorldRecipe`` (its training), ``SamplingConfig``.
- :mod:`occtens.world.model`: ``TENSFormer``, the three stacks (pure module), and ``WorldBatch``, its training input.
- :mod:`occtens.world.prior` (and :mod:`occtens.world.pose`'s ordinal head): the ego priors,
  ``WorldConfig.ego_priors``, which are not in the paper.
- :mod:`occtens.world.generate`: the one generation loop (forecast, pose control, planning) with KV caches.
- :mod:`occtens.world.data`: training windows over a token cache.
- :mod:`occtens.world.predictor`: the trained model as an evaluation Predictor (``load_predictor``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from occtens.lazy import lazy_exports

if TYPE_CHECKING:
    from occtens.world.predictor import WorldPredictor, load_predictor, load_world

# public name -> its module, imported on first use (importing one module of the package loads no other)
_EXPORTS = {
    "WorldPredictor": "occtens.world.predictor",
    "load_predictor": "occtens.world.predictor",
    "load_world": "occtens.world.predictor",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
