"""The README's headline reports: every predictor of the results table on one val set, with CIs.

    python scripts/measure_headline.py --data synth.json --out docs/results/headline/default
    python scripts/measure_headline.py --data unseen.json --out docs/results/headline/unseen

``synth.json`` indexes ``occtens synth`` with its defaults (the default val set, 4 scenes) and
``unseen.json`` ``occtens synth --unseen --val-scenes 12`` (configs/unseen_worlds.yaml). Writes, in
``--out``, ``forecast_NAME.json`` (+ ``.md``) for the shipped model with its own and with the
ground-truth poses, each with and without the exact-keep output (``--keep-exact``), with ``--paper RUN``
the paper-options-only model of that run folder (``forecast_paper*.json``, ``planning_paper.json``), the tokenized
warps and the exact baselines; ``planning_NAME.json`` for the model and the constant-velocity
planner; and ``compare_A_vs_B.json``, paired differences with their CIs (``occtens eval compare``; ``compare_dynamic_*``:
the model against ego-warp-cv over the dynamic classes alone, ``--classes``).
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
# the classes a static warp cannot move: the model against ego-warp-cv on these alone (compare_dynamic_*)
DYNAMIC = "car,bus,truck,pedestrian,bicycle,motorcycle"


def _run(argv: list[str]) -> None:
    print("occtens " + " ".join(argv), flush=True)
    t0 = time.perf_counter()
    if occtens(argv) != 0:
        raise SystemExit(f"failed: occtens {' '.join(argv)}")
    print(f"  {time.perf_counter() - t0:.0f} s", flush=True)


def _world(data: str, weights: str, out: Path, threads: int, poses: str, paper: bool) -> None:
    """One generation per window of a world model with ``poses``. The shipped model (``paper``
    False): with the exact-keep output and without it, ``forecast_{model,model-gt-poses}[-keep-exact].json``;
    the paper-options-only model (no warp prior, so no exact keep; its reports name it
    ``tensformer:paper``): ``forecast_paper[-gt-poses].json``. With its own poses also
    ``planning_{model,paper}.json``, from the same pass."""
    import torch

    from occtens.data.index import SceneIndex
    from occtens.eval.api import Replay, window_config
    from occtens.eval.cli import write_report
    from occtens.eval.forecast import evaluate_forecast
    from occtens.eval.loop import PoseWindows, collate_pose_windows, make_windows
    from occtens.eval.planning import evaluate_planning
    from occtens.eval.predictors import load_predictor
    from occtens.eval.tables import PAPER, forecast_markdown, planning_markdown

    torch.set_num_threads(threads)
    index = SceneIndex.load(data)
    predictor = load_predictor(weights, index.grid, poses=poses, keep_exact=not paper)
    if paper:
        if predictor.model.cfg.ego_priors is not None:
            raise SystemExit(f"--paper {weights}: world.ego_priors is {predictor.model.cfg.ego_priors}, "
                             "not the paper's model (null)")
        predictor.name = PAPER if poses == "predicted" else f"{PAPER}+gt-poses"
    cfg = window_config(predictor, index)  # the model's window, the index's step, as `occtens eval`
    ds = make_windows(index, "val", cfg)
    stem = "paper" if paper else "model"
    name = stem if poses == "predicted" else f"{stem}-gt-poses"
    print(f"{name}: load_predictor({weights!r}, poses={poses!r}, keep_exact={not paper}) on {data}, "
          f"{len(ds)} windows", flush=True)
    t0 = time.perf_counter()
    if paper:  # its plan given back from the forecast pass that made it (default: the trajectory)
        planner = Replay(predictor)
        reports = {f"forecast_{name}": evaluate_forecast(predictor, ds, index.grid, cfg, progress=False,
                                                         on_batch=planner.record)}
    else:
        # the plain model's forecast and plan, given back from the exact-keep pass that made them
        # (``occ_model`` is its decoded frame before the keep)
        planner = Replay(predictor, {"occ": "occ_model", "traj": "traj"},
                         name=predictor.name.replace("+keep-exact", ""), needs_occupancy=True)
        reports = {f"forecast_{name}-keep-exact": evaluate_forecast(predictor, ds, index.grid, cfg, progress=False,
                                                                    on_batch=planner.record)}
        reports[f"forecast_{name}"] = evaluate_forecast(planner, ds, index.grid, cfg, progress=False)
    print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
    if poses == "predicted":
        reports[f"planning_{stem}"] = evaluate_planning(planner, PoseWindows(index, "val", cfg), cfg,
                                                        collate_fn=collate_pose_windows, progress=False)
    for rel, rep in reports.items():
        rep = {**rep, "data": data, "split": "val", "input": "ground truth"}
        markdown = planning_markdown if rel.startswith("planning") else forecast_markdown
        write_report(out / f"{rel}.json", rep, markdown(rep))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="scene index of the val set")
    ap.add_argument("--out", required=True, help="folder of the reports (created)")
    ap.add_argument("--weights", default="weights/cpu", help="the world model (default: the shipped weights/cpu)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--paper", metavar="RUN", default=None,
                    help="also the paper-options-only world model of this run folder (world.ego_priors null)")
    ap.add_argument("--only-model", choices=("own", "gt"), default=None,
                    help="of each world model's two passes (own and GT poses) run only this one (two processes can "
                         "share the work)")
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
            _world(args.data, args.weights, out, args.threads, "predicted", paper=False)
    if args.only_model != "own":
        if any(todo(n) for n in ("forecast_model-gt-poses", "forecast_model-gt-poses-keep-exact")):
            _world(args.data, args.weights, out, args.threads, "ground-truth", paper=False)
    if args.paper and args.only_model != "gt" and any(todo(n) for n in ("forecast_paper", "planning_paper")):
        _world(args.data, args.paper, out, args.threads, "predicted", paper=True)
    if args.paper and args.only_model != "own" and todo("forecast_paper-gt-poses"):
        _world(args.data, args.paper, out, args.threads, "ground-truth", paper=True)
    pairs = [(f"model{k}", b) for k in ("", "-keep-exact") for b in COMPARED]
    pairs += [("paper", b) for b in COMPARED] + [("paper-gt-poses", "tokenized-ego-warp-gt")]
    pairs += [("model", "paper"), ("model-keep-exact", "paper"), ("model-gt-poses", "paper-gt-poses")]
    pairs += [(f"model-gt-poses{k}", b) for k in ("", "-keep-exact") for b in ("tokenized-ego-warp-gt", "ego-warp-gt")]
    pairs += [("model-keep-exact", "model")]
    def compare(name: str, a: str, b: str, *options: str) -> None:
        """``compare_{name}.json``: ``occtens eval compare`` of reports ``a`` and ``b`` once both exist."""
        if todo(f"compare_{name}") and not todo(a) and not todo(b):
            _run(["eval", "compare", str(out / f"{a}.json"), str(out / f"{b}.json"), *options,
                  "--out", str(out / f"compare_{name}.json")])

    for a, b in pairs:
        compare(f"{a}_vs_{b}", f"forecast_{a}", f"forecast_{b}")
    for a in ("model", "model-keep-exact"):
        compare(f"dynamic_{a}_vs_ego-warp-cv", f"forecast_{a}", "forecast_ego-warp-cv", "--classes", DYNAMIC)
    for a, b in (("model", "cv-planner"), ("paper", "cv-planner"), ("model", "paper")):
        compare(f"planning_{a}_vs_{b}", f"planning_{a}", f"planning_{b}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
