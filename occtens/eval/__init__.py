"""occtens.eval: metrics, baselines and the evaluations (docs/evaluation.md), each a function over a Predictor.

- ``metrics``: streaming int64 accumulators (SemanticIoU per future step, CodebookUsage), all-reduced;
- ``batch``: what a predictor sees of a window (the history; the future poses only when it declares
  ``poses = "ground-truth"``);
- ``predictors``: the Predictor interface (contract 5), ``load_predictor`` (baseline name or run folder);
- ``baselines``: copy-last, ego-warp-gt, ego-warp-cv, cv-planner, gt-traj (oracle), the one name table;
- ``warp``: batched SE(2) grid resampling used by the baselines and the controllability metric;
- ``forecast`` / ``planning`` / ``controllability`` / ``longterm``: the evaluations;
- ``loop``: window sets per protocol (occworld, dome), rank sharding, the batch loop;
- ``latency``: per-stage median timings with CUDA sync;
- ``tables``: paper-style Markdown; ``cli``: ``occtens eval ...``; ``recon``: tokenizer reconstruction.
"""
