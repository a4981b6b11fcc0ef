"""The TENSFormer world model: config, network, generation loop, data, predictor.

(docs/architecture.md: The TENSFormer, Generation)

- :mod:`occtens.world.config`: ``WorldConfig`` (the network), ``WorldRecipe`` (its training), ``SamplingConfig``.
- :mod:`occtens.world.model`: ``TENSFormer``, the three stacks (pure module).
- :mod:`occtens.world.generate`: the one generation loop (forecast, pose control, planning) with KV caches.
- :mod:`occtens.world.data`: training windows over a token cache.
- :mod:`occtens.world.predictor`: the trained model as an evaluation Predictor (``load_predictor``).
"""

from occtens.world.predictor import WorldPredictor, load_predictor, load_world

__all__ = ["WorldPredictor", "load_predictor", "load_world"]
