"""``occtens demo``: the whole pipeline end to end on the built-in synthetic driving world.

The demo is a script of ordinary ``occtens`` commands, printed as it runs them, so that what a
user sees here is exactly what they would type for their own data:

    synth -> index -> check-data -> render -> train tokenizer -> eval recon
          -> eval forecast (baselines) -> eval planning -> report.html

Everything lands under ``--out`` (default ``demo_out/``); ``report.html`` there is the page to
open. ``--quick`` shrinks every stage (3 scenes of 12 frames, 4 tokenizer steps of the ``cpu``
preset) for a smoke run.
"""

from __future__ import annotations

import argparse
import json
import shlex
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DemoSettings", "run_demo", "register"]

BASELINES = ("copy-last", "ego-warp-cv", "ego-warp-gt")
PLANNERS = ("cv-planner",)


@dataclass(frozen=True)
class DemoSettings:
    """Sizes of one demo run. The defaults are the full demo; :meth:`quick` is the smoke run."""

    train_scenes: int = 40
    val_scenes: int = 4
    frames: int = 40
    seed: int = 0
    preset: str = "cpu"
    train_steps: int | None = None  # None: the preset's own schedule length
    train_minutes: float = 15.0
    workers: int = 2

    @classmethod
    def quick(cls, seed: int = 0) -> "DemoSettings":
        return cls(train_scenes=2, val_scenes=1, frames=12, seed=seed, preset="cpu", train_steps=4, train_minutes=2.0)


class DemoError(RuntimeError):
    """A stage of the demo failed; the message names the stage and its command."""


def _run(argv: list[str], log: list[dict[str, Any]]) -> float:
    """Run one ``occtens`` command in-process, print it first, record its wall time."""
    from occtens.cli import main

    line = "occtens " + " ".join(shlex.quote(a) for a in argv)
    print(f"\n$ {line}", flush=True)
    t0 = time.perf_counter()
    rc = main(argv)
    dt = time.perf_counter() - t0
    log.append({"command": line, "seconds": round(dt, 1), "exit": rc})
    if rc != 0:
        raise DemoError(f"demo stage failed (exit {rc}): {line}")
    return dt


def _read_json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def _forecast_rows(reports: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for name, r in reports.items():
        row: dict[str, Any] = {"method": name, "windows": r["num_windows"]}
        for key in ("miou", "iou", "miou_present"):
            for s in ("1s", "2s", "3s", "avg"):
                row[f"{key} {s}"] = r.get(f"{key}_{s}")
        rows.append(row)
    return rows


def _planning_rows(reports: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for name, r in reports.items():
        row: dict[str, Any] = {"planner": name}
        for key in ("l2_at", "l2_mean_upto", "collision_box"):
            for s in ("1s", "2s", "3s", "avg"):
                v = r.get(f"{key}_{s}")
                if v is not None:
                    row[f"{key} {s}"] = v
        rows.append(row)
    return rows


def _example_forecast(index_path: Path, out_dir: Path, predictor_name: str) -> Path:
    """Forecast one val window with a baseline and save it as a forecast file for the report."""
    import torch

    from occtens.data.index import SceneIndex
    from occtens.data.windows import OccWindows, collate_windows
    from occtens.eval.batch import predictor_view
    from occtens.eval.predictors import make_baseline
    from occtens.data.forecast_file import save_forecast

    index = SceneIndex.load(index_path)
    ds = OccWindows(index, "val", history=4, future=6, starts="first")
    item = ds[0]
    batch = collate_windows([item])
    predictor = make_baseline(predictor_name, index.grid)
    with torch.no_grad():
        out = predictor.predict(predictor_view(batch, predictor))
    path = out_dir / f"forecast_{predictor_name}.npz"
    return save_forecast(
        path,
        pred=out["occ"][0],
        gt=item["labels"][4:],
        history=item["labels"][:4],
        grid=index.grid,
        traj_pred=out["traj"][0] if "traj" in out else None,
        traj_gt=item["traj"],
        meta={"model": predictor_name, "scene": item["scene"], "start": int(item["start"]), "dt": 0.5},
    )


def _recon_panel(tokenizer_dir: Path, index_path: Path):
    """GT vs tokenizer reconstruction of the middle val frame (iso + BEV each), as one image."""
    import torch

    from occtens.data.index import SceneIndex
    from occtens.data.windows import OccFrames
    from occtens.tokenizer import load_tokenizer
    from occtens.viz.panels import compose_grid, render_view

    index = SceneIndex.load(index_path)
    frames = OccFrames(index, "val")
    labels = frames[len(frames) // 2]["labels"]
    tok = load_tokenizer(tokenizer_dir)
    with torch.no_grad():
        idx = tok.encode(torch.as_tensor(labels)[None].long())
        recon = tok.decode_labels(tok.indices_to_fhat(idx))[0]
    recon = np.asarray(recon, dtype=np.uint8)
    labels = np.asarray(labels, dtype=np.uint8)
    return compose_grid(
        [[render_view(labels, index.grid, "both"), render_view(recon, index.grid, "both")]],
        titles=[["ground truth x", "decode(encode(x))"]],
        header=f"tokenizer reconstruction, val frame {len(frames) // 2}",
        legend=index.grid,
    )


def run_demo(out: str | Path, settings: DemoSettings = DemoSettings()) -> Path:
    """Run every stage into ``out``; returns the path of ``report.html``."""
    from occtens.viz.report import Report

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = settings
    log: list[dict[str, Any]] = []
    data, index = out / "data", out / "index.json"
    figs, evals = out / "figures", out / "eval"
    figs.mkdir(exist_ok=True)
    evals.mkdir(exist_ok=True)
    t_start = time.perf_counter()

    # 1. data: the synthetic world, written in the Occ3D-nuScenes layout, read back like the release
    _run(["synth", "--out", str(data), "--train-scenes", str(s.train_scenes), "--val-scenes", str(s.val_scenes),
          "--frames", str(s.frames), "--seed", str(s.seed), "--workers", str(s.workers), "--quiet", "--force"], log)
    _run(["index", "--source", "occ3d", "--root", str(data), "--out", str(index)], log)
    _run(["check-data", str(index), "--quiet"], log)
    idx = _read_json(index)
    val_scene = idx["splits"]["val"][0]
    _run(["render", str(index), "--scene", val_scene, "--out", str(figs / "val_scene.gif"), "--view", "both"], log)
    _run(["render", str(index), "--scene", val_scene, "--frames", "0", "--out", str(figs / "val_frame0.png"),
          "--view", "both"], log)

    # 2. the scene tokenizer (first stage) and its reconstruction quality on val
    run_dir = out / "runs" / "tokenizer"
    train = ["train", "tokenizer", "--preset", s.preset, "--data", str(index), "--out", str(run_dir),
             "--max-minutes", str(s.train_minutes), "--resume", "--no-progress"]
    if s.train_steps is not None:
        train += ["--max-steps", str(s.train_steps)]
    _run(train, log)
    _run(["eval", "recon", "--checkpoint", str(run_dir), "--data", str(index), "--split", "val",
          "--out", str(evals / "recon.json"), "--no-progress"], log)

    # 3. forecasting and planning baselines under the OccWorld protocol
    forecast: dict[str, dict[str, Any]] = {}
    for name in BASELINES:
        path = evals / f"forecast_{name}.json"
        _run(["eval", "forecast", "--data", str(index), "--split", "val", "--predictor", name, "--out", str(path),
              "--no-progress"], log)
        forecast[name] = _read_json(path)
    planning: dict[str, dict[str, Any]] = {}
    for name in PLANNERS:
        path = evals / f"planning_{name}.json"
        _run(["eval", "planning", "--data", str(index), "--split", "val", "--predictor", name, "--out", str(path),
              "--no-progress"], log)
        planning[name] = _read_json(path)
    fc_path = _example_forecast(index, figs, "ego-warp-gt")
    _run(["render", str(fc_path), "--out", str(figs / "forecast_ego-warp-gt.png")], log)

    # 4. the report
    recon = _read_json(evals / "recon.json")
    rep = Report("OccTENS demo", subtitle=f"synthetic world, seed {s.seed}, preset {s.preset}")
    sec = rep.section("Data")
    sec.text(f"{s.train_scenes} train + {s.val_scenes} val scenes of {s.frames} frames at 2 Hz, written in the "
             f"Occ3D-nuScenes layout under {data.name}/ and indexed to {index.name}. Val scenes are other worlds.")
    sec.image(figs / "val_frame0.png", caption=f"{val_scene}, frame 0 (iso and BEV)")
    sec.image(figs / "val_scene.gif", caption=f"{val_scene}, the whole scene")
    sec = rep.section("Scene tokenizer: reconstruction on val")
    usage = recon.get("codebook_usage")
    sec.table([{"mIoU": recon["miou"], "mIoU (present classes)": recon.get("miou_present"), "IoU": recon["iou"],
                "codebook usage": json.dumps(usage) if isinstance(usage, (dict, list)) else usage}],
              caption="decode(encode(x)) vs x, val split (%)")
    sec.image(_recon_panel(run_dir, index), caption="ground truth vs reconstruction")
    sec = rep.section("Forecasting baselines (OccWorld protocol, 4 history -> 6 future frames)")
    sec.table(_forecast_rows(forecast), caption="mIoU / IoU (%) at 1 s, 2 s, 3 s")
    sec.image(figs / "forecast_ego-warp-gt.png", caption="ego-warp-gt on the first val window")
    sec = rep.section("Planning baselines")
    sec.table(_planning_rows(planning), caption="L2 (m) and collision rate (%)")
    sec = rep.section("Commands run")
    sec.table(log, caption=f"total {time.perf_counter() - t_start:.0f} s")
    path = rep.save(out / "report.html")
    print(f"\ndemo finished in {time.perf_counter() - t_start:.0f} s: open {path}")
    return path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the pipeline end to end on a synthetic driving world",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--quick", action="store_true", help="small sizes: a smoke run of every stage")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-minutes", type=float, default=None, help="wall-clock cap of tokenizer training")
    p.add_argument("--train-steps", type=int, default=None, help="tokenizer optimizer steps (default: the preset's)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    s = DemoSettings.quick(args.seed) if args.quick else DemoSettings(seed=args.seed)
    changes: dict[str, Any] = {}
    if args.train_minutes is not None:
        changes["train_minutes"] = args.train_minutes
    if args.train_steps is not None:
        changes["train_steps"] = args.train_steps
    if changes:
        from dataclasses import replace

        s = replace(s, **changes)
    try:
        run_demo(args.out, s)
    except DemoError as e:
        from occtens.cli import CLIError

        raise CLIError(str(e)) from None
    return 0
