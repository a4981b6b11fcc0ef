"""The README's headline reports: every predictor of the results table on one val set, with CIs.

    python scripts/measure_headline.py --data synth.json --out docs/results/headline/default
    python scripts/measure_headline.py --data unseen.json --out docs/results/headline/unseen

``synth.json`` indexes ``occtens synth`` with its defaults (the default val set, 4 scenes) and
``unseen.json`` ``occtens synth --unseen --val-scenes 12`` (configs/unseen_worlds.yaml). Writes, in
``--out``, ``forecast_NAME.json`` (+ ``.md``) for the shipped model with its own and with the
ground-truth poses, each with and without the exact-keep output (``--keep-exact``), the tokenized
warps and the exact baselines; ``planning_NAME.json`` for the model and the constant-velocity
planner; and ``compare_A_vs_B.json``, paired differences with their CIs (``occtens eval compare``).
Reports already present are kept, so an interrupted run goes on where it stopped (delete one to
measure it again). The world model's figures come from one generation per window and pose kind
(the exact-keep pass records the decoded frames and trajectories before the keep, which the plain
reports score); every other report is the ``occtens eval`` command printed beside it. All use 1000
scene-bootstrap resamples, seed 0, so reports of one set are paired.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from occtens.cli import main as occtens

BASELINES = ("copy-last", "ego-warp-cv", "ego-warp-gt")
TOKENIZED = ("ego-warp-cv", "ego-warp-gt")
COMPARED = ("ego-warp-cv", "tokenized-ego-warp-cv", "copy-last")


def _run(argv: list[str]) -> None:
    print("occtens " + " ".join(argv), flush=True)
    t0 = time.perf_counter()
    if occtens(argv) != 0:
        raise SystemExit(f"failed: occtens {' '.join(argv)}")
    print(f"  {time.perf_counter() - t0:.0f} s", flush=True)


def _model(data: str, weights: str, out: Path, threads: int, poses: str) -> None:
    """The world model with the exact-keep output and without it, from one generation per window:
    ``forecast_{model,model-gt-poses}[-keep-exact].json`` and, with its own poses, ``planning_model.json``."""
    import torch

    from occtens.data.index import SceneIndex
    from occtens.eval.api import Replay, window_config
    from occtens.eval.cli import json_safe
    from occtens.eval.forecast import evaluate_forecast
    from occtens.eval.loop import PoseWindows, collate_pose_windows, make_windows
    from occtens.eval.planning import evaluate_planning
    from occtens.eval.predictors import load_predictor
    from occtens.eval.tables import forecast_markdown, planning_markdown
    from occtens.io import atomic_write_json, atomic_write_text

    torch.set_num_threads(threads)
    index = SceneIndex.load(data)
    predictor = load_predictor(weights, index.grid, poses=poses, keep_exact=True)
    cfg = window_config(predictor, index)  # the model's window, the index's step, as `occtens eval`
    ds = make_windows(index, "val", cfg)
    # the plain model's forecast and plan, given back from the exact-keep pass that made them
    # (``occ_model`` is its decoded frame before the keep)
    replay = Replay(predictor, {"occ": "occ_model", "traj": "traj"}, name=predictor.name.replace("+keep-exact", ""),
                    needs_occupancy=True)
    name = "model" if poses == "predicted" else "model-gt-poses"
    print(f"{name}: load_predictor({weights!r}, poses={poses!r}, keep_exact=True) on {data}, {len(ds)} windows",
          flush=True)
    t0 = time.perf_counter()
    reports = {f"forecast_{name}-keep-exact": evaluate_forecast(predictor, ds, index.grid, cfg, progress=False,
                                                                on_batch=replay.record)}
    print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
    reports[f"forecast_{name}"] = evaluate_forecast(replay, ds, index.grid, cfg, progress=False)
    if poses == "predicted":
        reports["planning_model"] = evaluate_planning(replay, PoseWindows(index, "val", cfg), cfg,
                                                      collate_fn=collate_pose_windows, progress=False)
    for stem, rep in reports.items():
        rep = {**rep, "data": data, "split": "val", "input": "ground truth"}
        markdown = planning_markdown if stem.startswith("planning") else forecast_markdown
        atomic_write_json(out / f"{stem}.json", json_safe(rep))
        atomic_write_text(out / f"{stem}.md", markdown(rep))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="scene index of the val set")
    ap.add_argument("--out", required=True, help="folder of the reports (created)")
    ap.add_argument("--weights", default="weights/cpu", help="the world model (default: the shipped weights/cpu)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--only-model", choices=("own", "gt"), default=None,
                    help="of the world model's two passes run only this one (two processes can share the work)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    common = ["--data", args.data, "--threads", str(args.threads), "--no-progress"]

    def todo(name: str) -> bool:
        return not (out / f"{name}.json").exists()

    for b in BASELINES:
        if todo(f"forecast_{b}"):
            _run(["eval", "forecast", *common, "--predictor", b, "--out", str(out / f"forecast_{b}.json")])
    if todo("planning_cv-planner"):
        _run(["eval", "planning", *common, "--predictor", "cv-planner", "--out", str(out / "planning_cv-planner.json")])
    for b in TOKENIZED:
        if todo(f"forecast_tokenized-{b}"):
            _run(["eval", "forecast", *common, "--predictor", f"tokenized:{b}", "--tokenizer", args.weights,
                  "--out", str(out / f"forecast_tokenized-{b}.json")])
    if args.only_model != "gt":
        if any(todo(n) for n in ("forecast_model", "forecast_model-keep-exact", "planning_model")):
            _model(args.data, args.weights, out, args.threads, "predicted")
    if args.only_model != "own":
        if any(todo(n) for n in ("forecast_model-gt-poses", "forecast_model-gt-poses-keep-exact")):
            _model(args.data, args.weights, out, args.threads, "ground-truth")
    pairs = [(f"model{k}", b) for k in ("", "-keep-exact") for b in COMPARED]
    pairs += [(f"model-gt-poses{k}", b) for k in ("", "-keep-exact") for b in ("tokenized-ego-warp-gt", "ego-warp-gt")]
    pairs += [("model-keep-exact", "model")]
    for a, b in pairs:
        if todo(f"compare_{a}_vs_{b}") and not todo(f"forecast_{a}") and not todo(f"forecast_{b}"):
            _run(["eval", "compare", str(out / f"forecast_{a}.json"), str(out / f"forecast_{b}.json"),
                  "--out", str(out / f"compare_{a}_vs_{b}.json")])
    if todo("compare_planning_model_vs_cv-planner") and not todo("planning_model"):
        _run(["eval", "compare", str(out / "planning_model.json"), str(out / "planning_cv-planner.json"),
              "--out", str(out / "compare_planning_model_vs_cv-planner.json")])
    return 0


if __name__ == "__main__":
    sys.exit(main())
