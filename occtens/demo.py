"""``occtens demo``: the shipped world model against the baselines on the built-in synthetic world.

The demo is a script of ordinary ``occtens`` commands, printed as it runs them, so that what a
user sees here is exactly what they would type for their own data:

    synth -> index + check-data -> render -> eval recon (the world model's tokenizer)
          -> eval forecast / planning / control (baselines, then the world model)
          -> forecast GIFs (own poses, a commanded turn and lane change) -> report.html

The world model comes from ``--weights DIR`` (default: the repository's ``weights/cpu``, a
world-model run export with its tokenizer and, optionally, a ``MANIFEST.json`` whose recorded
figures and provenance the report shows). ``--from-scratch`` trains the tokenizer
(``configs/cpu_long.yaml``) and the world model (``--preset cpu``) instead and says up front how
long that takes; ``--quick`` is a smoke run (3 small scenes, tiny models trained in seconds).

Every stage records what it ran in ``OUT/stages/<stage>.json``. A stage is reused when its
outputs exist and its record says it finished with the same inputs (its commands, the
fingerprint of the weights, and the records of the stages it reads from), so a re-run after an
interruption, or with only a later stage changed, starts where it matters.

Which windows: the world model costs about 3.5 s per window and command on two cores, so by
default every method is evaluated on the DOME protocol (one window per val scene, from its first
frame: 4 windows of the default synthetic val split, 4 history + 6 future frames);
``--protocol occworld`` evaluates every stride-1 window instead (124 windows: about 50 minutes
more for the world model: one forecast, one planning and five controlled rollouts per window).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import shutil
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

# the report's table rows are built once, in occtens.eval.tables (rendered as HTML by occtens.viz.report)
from occtens.eval.tables import (control_rows, forecast_rows, method_label, per_class_rows, planning_rows, recon_row,
                                 value_text)

from occtens.runs import TokenizerRun, WorldRun

__all__ = ["DemoSettings", "Stage", "StageRunner", "DemoError", "run_demo", "register", "DEFAULT_WEIGHTS"]

REPO = Path(__file__).resolve().parents[1]
DEFAULT_WEIGHTS = REPO / "weights" / "cpu"
LONG_TOKENIZER_CONFIG = REPO / "configs" / "cpu_long.yaml"
BASELINES = ("copy-last", "ego-warp-cv", "ego-warp-gt")
PLANNERS = ("cv-planner",)
CONTROL_BASELINES = ("copy-last", "ego-warp-cv")  # ignores the command / obeys it perfectly (static world)
STEERED = ("turn-left", "lane-change-left")  # commanded manoeuvres rendered as forecasts
WORLD_FILES = WorldRun.PREDICTOR_FILES  # what a --weights folder must hold

# --quick: tiny models of the cpu preset's recipes, trained for a few steps (seconds on two cores)
QUICK_TOKENIZER = ("--preset", "cpu", "--max-steps", "4", "--set", "tokenizer.channels=[16,16]",
                   "--set", "tokenizer.codebook_size=64", "--set", "tokenizer_recipe.restart_bank_size=64",
                   "--set", "tokenizer_train.val_every=4", "--set", "tokenizer_train.val_batches=1")
QUICK_WORLD = ("--preset", "cpu", "--max-steps", "2", "--set", "world.width=32", "--set", "world.heads=2",
               "--set", "world.temporal_layers=1", "--set", "world.spatial_layers=1",
               "--set", "world.generation_layers=1",
               "--set", "world_train.val_every=2", "--set", "world_train.val_batches=1")


class DemoError(RuntimeError):
    """A stage of the demo failed or cannot start; the message names the stage, the command or the file."""


@dataclass(frozen=True)
class DemoSettings:
    """What one demo run does. The defaults are the full demo from the shipped weights."""

    weights: str = str(DEFAULT_WEIGHTS)  # a world-model run folder; unused when models are trained
    from_scratch: bool = False
    quick: bool = False
    seed: int = 0
    protocol: str = "dome"  # the eval windows of every method (module docstring)
    render_scenes: int = 2  # val scenes forecast as GIFs with the model's own poses

    def validate(self) -> "DemoSettings":
        if self.protocol not in ("dome", "occworld"):
            raise ValueError(f"DemoSettings.protocol must be 'dome' or 'occworld', got {self.protocol!r}")
        if self.render_scenes < 1:
            raise ValueError(f"DemoSettings.render_scenes must be >= 1, got {self.render_scenes}")
        return self

    @property
    def trains(self) -> bool:
        """Whether the models are trained here (``--from-scratch``, or the tiny ones of ``--quick``)."""
        return self.from_scratch or self.quick

    def synth_args(self) -> list[str]:
        """``occtens synth`` sizes: its own defaults (40 train + 4 val scenes of 40 frames), or 3 tiny scenes."""
        sizes = ["--train-scenes", "2", "--val-scenes", "1", "--frames", "12"] if self.quick else []
        return sizes + ["--seed", str(self.seed)]

    def tokenizer_args(self) -> list[str]:
        if self.quick:
            return list(QUICK_TOKENIZER)
        return ["--preset", "cpu", "--config", str(LONG_TOKENIZER_CONFIG)]

    def world_args(self) -> list[str]:
        return list(QUICK_WORLD) if self.quick else ["--preset", "cpu"]


def training_minutes(settings: DemoSettings) -> tuple[float, float]:
    """The wall-clock caps (minutes) of the tokenizer and world-model recipes ``--from-scratch`` runs."""
    from occtens.presets import get_preset

    if not LONG_TOKENIZER_CONFIG.is_file():
        raise DemoError(f"{LONG_TOKENIZER_CONFIG}: the tokenizer recipe of --from-scratch is missing "
                        f"(run the demo from a clone of the repository)")
    tok = get_preset("cpu", config_file=LONG_TOKENIZER_CONFIG).tokenizer_train.max_minutes
    world = get_preset("cpu").world_train.max_minutes
    return float(tok), float(world)


# ---------------------------------------------------------------------------------------------
# stages


@dataclass
class Stage:
    """One step of the demo: what it runs, what it writes, what its result depends on."""

    name: str
    run: Callable[["StageRunner"], None]
    outputs: tuple[Path, ...]
    inputs: dict[str, Any] = field(default_factory=dict)
    after: tuple[str, ...] = ()  # stages whose outputs this one reads (their keys enter this key)
    fresh: bool = True  # False: keep partial outputs when re-running (training resumes its checkpoints)


@dataclass
class StageResult:
    name: str
    key: str
    seconds: float
    reused: bool
    commands: list[str]


def _stage_key(name: str, inputs: dict[str, Any], after: dict[str, str]) -> str:
    blob = json.dumps({"stage": name, "inputs": inputs, "after": after}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


class StageRunner:
    """Runs stages in order into ``out``, reusing the finished ones (module docstring).

    ``occtens(argv)`` runs one command of the CLI in this process (the same ``main`` a shell
    runs), printed first; a non-zero exit stops the demo with a :class:`DemoError`.
    """

    def __init__(self, out: Path, total: int):
        self.out = Path(out)
        self.records = self.out / "stages"
        self.total = total
        self.results: dict[str, StageResult] = {}
        self._commands: list[str] = []

    def occtens(self, argv: Sequence[str]) -> None:
        from occtens.cli import main

        argv = [str(a) for a in argv]
        line = "occtens " + " ".join(shlex.quote(a) for a in argv)
        print(f"$ {line}", flush=True)
        self._commands.append(line)
        rc = main(argv)
        if rc != 0:
            raise DemoError(f"demo stage failed (exit {rc}): {line}")

    def note(self, what: str) -> None:
        """Record a step that is a call of the project's functions rather than a command."""
        self._commands.append(what)

    def _record(self, name: str) -> dict[str, Any] | None:
        path = self.records / f"{name}.json"
        if not path.is_file():
            return None
        try:
            rec = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            print(f"  {path}: unreadable stage record ({e}); the stage runs again", flush=True)
            return None
        return rec if isinstance(rec, dict) else None

    def run(self, stage: Stage) -> StageResult:
        from occtens.io import atomic_write_json

        n = len(self.results) + 1
        after = {a: self.results[a].key for a in stage.after}
        key = _stage_key(stage.name, stage.inputs, after)
        rec = self._record(stage.name)
        head = f"[{n}/{self.total}] {stage.name}"
        if rec is not None and rec.get("key") == key and all(p.exists() for p in stage.outputs):
            res = StageResult(stage.name, key, float(rec.get("seconds", 0.0)), True, list(rec.get("commands", [])))
            print(f"{head}: reused (finished {rec.get('finished', '?')} in {res.seconds:.1f} s)", flush=True)
            self.results[stage.name] = res
            return res
        print(f"{head} ...", flush=True)
        _remove(self.records / f"{stage.name}.json")
        if stage.fresh:
            for p in stage.outputs:
                _remove(p)
        self._commands = []
        t0 = time.perf_counter()
        stage.run(self)
        dt = time.perf_counter() - t0
        missing = [str(p) for p in stage.outputs if not p.exists()]
        if missing:
            raise DemoError(f"demo stage {stage.name} finished without writing {', '.join(missing)}")
        res = StageResult(stage.name, key, dt, False, list(self._commands))
        atomic_write_json(self.records / f"{stage.name}.json", {
            "stage": stage.name, "key": key, "inputs": stage.inputs, "after": after, "seconds": round(dt, 2),
            "finished": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"), "commands": res.commands})
        print(f"{head}: done in {dt:.1f} s", flush=True)
        self.results[stage.name] = res
        return res


def weights_fingerprint(run_dir: Path) -> str:
    """sha256 over a world run's configs and manifest (config.json records its weights' sha256)."""
    h = hashlib.sha256()
    run = WorldRun(run_dir)
    for rel in run.FINGERPRINT_FILES:
        p = run.file(rel)
        h.update(rel.encode() + b"\0" + (p.read_bytes() if p.is_file() else b"-") + b"\0")
    return h.hexdigest()


def check_weights(run_dir: Path) -> dict[str, Any] | None:
    """Refuse a weights folder that is not a world-model run export (naming what is missing) or
    that fails the checks of every weights load (:func:`occtens.world.predictor.load_world`: its
    MANIFEST.json file by file, the config checksums, finite tensors, tensor shapes), before any
    stage runs; returns the verified MANIFEST.json (recorded figures and provenance the report
    shows), or None when the folder has none."""
    from occtens.pretrained import CheckpointError

    run = WorldRun(run_dir)
    if not run_dir.is_dir():
        raise DemoError(f"--weights {run_dir}: folder not found (the shipped weights live in the repository's "
                        f"weights/cpu; --from-scratch trains the models instead)")
    missing = run.missing(WORLD_FILES)
    if missing:
        raise DemoError(f"--weights {run_dir}: not a world-model run export, missing {', '.join(missing)}")
    try:
        run.load()  # verifies the manifest (when there is one) before reading any weights
        return run.read_manifest()
    except CheckpointError as e:  # names the file and what is wrong with it
        raise DemoError(f"--weights: {e}") from None


def steering_commands(index_path: Path, scene: str, protocol_history: int = 4,
                      future: int = 6) -> dict[str, np.ndarray]:
    """(F, 3) commanded motions of :data:`STEERED` on ``scene``'s first window (the controllability commands)."""
    from occtens.data.index import SceneIndex
    from occtens.eval.controllability import COMMANDS
    from occtens.eval.loop import EvalConfig, PoseWindows, collate_pose_windows

    index = SceneIndex.load(index_path)
    ds = PoseWindows(index, "val", EvalConfig(protocol="dome", history=protocol_history, future=future))
    for i in range(len(ds)):
        item = ds[i]
        if item["scene"] == scene:
            batch = collate_pose_windows([item])
            return {name: COMMANDS[name](batch)[0].numpy() for name in STEERED}
    raise DemoError(f"{index_path}: val scene {scene!r} has no window of {protocol_history}+{future} frames")


def _commands(*argvs: list[Any]) -> Callable[[StageRunner], None]:
    """A stage body that runs these occtens commands in order."""
    def run(r: StageRunner) -> None:
        for a in argvs:
            r.occtens(a)
    return run


def _plan(out: Path, s: DemoSettings, world_dir: Path, val_scenes: list[str] | None) -> list[Stage]:
    """The demo's stages in order. ``val_scenes`` is None until the index exists (the stages that
    name scenes are then planned by :func:`_scene_stages`)."""
    data, index, evals = out / "data", out / "index.json", out / "eval"
    P = ["--protocol", s.protocol]
    cmds = _commands
    synth = ["synth", "--out", data, *s.synth_args(), "--workers", "2", "--force"]
    idx = ["index", "--source", "occ3d", "--root", data, "--out", index]
    check = ["check-data", index, "--quiet"]
    stages = [
        Stage("synth", cmds(synth), (data / "annotations.json",), {"argv": [str(a) for a in synth]}),
        Stage("index", cmds(idx, check), (index,), {"argv": [str(a) for a in idx + check]}, after=("synth",)),
    ]
    world_after: tuple[str, ...]
    if s.trains:
        tok_dir = out / "runs" / "tokenizer"
        tok = ["train", "tokenizer", *s.tokenizer_args(), "--data", index, "--out", tok_dir, "--resume",
               "--no-tensorboard"]
        wm = ["train", "world", *s.world_args(), "--data", index, "--tokenizer", tok_dir, "--out", world_dir,
              "--resume", "--no-tensorboard"]
        stages += [
            Stage("train-tokenizer", cmds(tok), (TokenizerRun(tok_dir).weights,), {"argv": [str(a) for a in tok]},
                  after=("index",), fresh=False),
            Stage("train-world", cmds(wm), (WorldRun(world_dir).weights,), {"argv": [str(a) for a in wm]},
                  after=("index", "train-tokenizer"), fresh=False),
        ]
        world_after = ("index", "train-world")
    else:
        world_after = ("index",)
    wfp = {"weights": str(world_dir), "fingerprint": weights_fingerprint(world_dir) if not s.trains else "trained"}

    recon = ["eval", "recon", "--checkpoint", world_dir / "tokenizer", "--data", index, "--out", evals / "recon.json"]
    stages.append(Stage("eval-recon", cmds(recon), (evals / "recon.json",), {"argv": [str(a) for a in recon], **wfp},
                        after=world_after))
    base_fc = [["eval", "forecast", "--data", index, "--predictor", b, *P, "--out", evals / f"forecast_{b}.json"]
               for b in BASELINES]
    base_pl = [["eval", "planning", "--data", index, "--predictor", b, *P, "--out", evals / f"planning_{b}.json"]
               for b in PLANNERS]
    base_ct = [["eval", "control", "--data", index, "--predictor", b, *P, "--out", evals / f"control_{b}.json"]
               for b in CONTROL_BASELINES]
    base = base_fc + base_pl + base_ct
    stages.append(Stage("eval-baselines", cmds(*base), tuple(Path(a[-1]) for a in base),
                        {"argv": [[str(x) for x in a] for a in base]}, after=("index",)))
    for kind in ("forecast", "planning", "control"):
        argv = ["eval", kind, "--data", index, "--predictor", world_dir, *P, "--out", evals / f"{kind}_world.json"]
        stages.append(Stage(f"eval-world-{kind}", cmds(argv), (evals / f"{kind}_world.json",),
                            {"argv": [str(a) for a in argv], **wfp}, after=world_after))
    if val_scenes is not None:
        stages += _scene_stages(out, s, world_dir, val_scenes, wfp, world_after)
    return stages


def _scene_stages(out: Path, s: DemoSettings, world_dir: Path, val_scenes: list[str], wfp: dict[str, Any],
                  world_after: tuple[str, ...]) -> list[Stage]:
    """The stages that name val scenes: data pictures and the forecast animations."""
    index, figs = out / "index.json", out / "figures"
    scene0 = val_scenes[0]
    gif, png = figs / "val_scene.gif", figs / "val_frame0.png"
    render = [["render", index, "--scene", scene0, "--out", gif, "--view", "both"],
              ["render", index, "--scene", scene0, "--frames", "0", "--out", png, "--view", "both"]]

    shown = val_scenes[: s.render_scenes]
    fc = [["forecast", "--checkpoint", world_dir, "--data", index, "--scene", sc, "--start", "0", "--steps", "6",
           "--out", figs / f"forecast_{sc}"] for sc in shown]

    def run_animations(r: StageRunner) -> None:
        for a in fc:
            r.occtens(a)
        from occtens.io import atomic_write_json

        commands = steering_commands(index, scene0)
        r.note(f"trajectories: occtens.eval.controllability.COMMANDS[{', '.join(STEERED)}] on {scene0}'s first "
               f"window -> {figs}/steer_<command>.json")
        for name, motion in commands.items():
            traj = atomic_write_json(figs / f"steer_{name}.json", {"motion": motion.tolist(), "command": name,
                                                                  "scene": scene0})
            # the commands are the ground truth's motion turned or shifted (as eval control makes them),
            # which can leave the motion tokenizer's range: clipped as eval control does, and said so
            r.occtens(["forecast", "--checkpoint", world_dir, "--data", index, "--scene", scene0, "--start", "0",
                       "--steps", "6", "--trajectory", traj, "--clip-commands", "--out", figs / f"steer_{name}"])

    anim_out = tuple(figs / f"forecast_{sc}" / "forecast.gif" for sc in shown) + tuple(
        figs / f"steer_{name}" / "forecast.gif" for name in STEERED)
    return [
        Stage("render-data", _commands(*render), (gif, png), {"argv": [[str(x) for x in a] for a in render]},
              after=("index",)),
        Stage("animations", run_animations, anim_out, {"argv": [[str(x) for x in a] for a in fc],
                                                       "steered": list(STEERED), **wfp}, after=world_after),
    ]


def run_demo(out: str | Path, settings: DemoSettings = DemoSettings()) -> Path:
    """Run (or reuse) every stage into ``out`` and write ``report.html``; returns its path."""
    s = settings.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    world_dir = (out / "runs" / "world") if s.trains else Path(s.weights)
    if s.from_scratch and not s.quick:
        tok_min, world_min = training_minutes(s)
        print(f"demo --from-scratch: trains the tokenizer ({LONG_TOKENIZER_CONFIG.name}, up to {tok_min:.0f} min) "
              f"and the world model (preset cpu, up to {world_min:.0f} min) before the evaluation: about "
              f"{(tok_min + world_min) / 60:.1f} h on two cores (resumable: re-run the same command)", flush=True)
    elif s.quick:
        print("demo --quick: a smoke run (3 small scenes, tiny models trained for a few steps)", flush=True)
    manifest = None if s.trains else check_weights(world_dir)

    # the scene stages need the val split's names: plan the rest once the index stage has run
    head = _plan(out, s, world_dir, None)
    total = len(head) + 2 + 1  # + render-data, animations, report
    runner = StageRunner(out, total)
    for st in head[:2]:
        runner.run(st)
    val_scenes = json.loads((out / "index.json").read_text())["splits"]["val"]
    for st in _plan(out, s, world_dir, val_scenes)[2:]:
        runner.run(st)

    print(f"[{total}/{total}] report ...", flush=True)
    t0 = time.perf_counter()
    path = write_report(out, s, world_dir, val_scenes, runner.results, manifest, time.perf_counter() - t_start)
    print(f"[{total}/{total}] report: done in {time.perf_counter() - t0:.1f} s", flush=True)
    ran = sum(not r.reused for r in runner.results.values())
    print(f"\ndemo finished in {time.perf_counter() - t_start:.0f} s ({ran} stages run, "
          f"{len(runner.results) - ran} reused): open {path}", flush=True)
    return path


# ---------------------------------------------------------------------------------------------
# the report page


def _read(path: Path) -> dict[str, Any]:
    from occtens.io import read_json

    return read_json(path, "evaluation report", DemoError)


def _flatten(d: dict[str, Any], prefix: str = "", depth: int = 2) -> list[dict[str, Any]]:
    """Nested dict -> rows of {"field": dotted key, "value": leaf} (deeper levels stay as short text)."""
    rows = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and depth > 0 and v:
            rows += _flatten(v, key + ".", depth - 1)
        else:
            rows.append({"field": key, "value": v})
    return rows


def _horizon_chart(reports: Sequence[dict[str, Any]], key: str, title: str, ylabel: str) -> np.ndarray:
    from occtens.viz.plots import line_chart

    xs = reports[0]["step_seconds"]
    series = {method_label(r): [None if v is None else float(v) for v in r[key]] for r in reports}
    return line_chart(series, xs, title, "horizon (s)", ylabel)


def write_report(out: Path, s: DemoSettings, world_dir: Path, val_scenes: list[str],
                 results: dict[str, StageResult], manifest: dict[str, Any] | None, elapsed: float) -> Path:
    """``out/report.html`` from the stages' evaluation JSONs and figures (the answer first)."""
    from occtens.viz.report import Report

    evals = out / "eval"
    fc = [_read(evals / "forecast_world.json")] + [_read(evals / f"forecast_{b}.json") for b in BASELINES]
    pl = [_read(evals / "planning_world.json")] + [_read(evals / f"planning_{b}.json") for b in PLANNERS]
    ct = [_read(evals / "control_world.json")] + [_read(evals / f"control_{b}.json") for b in CONTROL_BASELINES]
    where = "the weights trained by this run" if s.trains else f"the weights in {world_dir}"
    protocol = ("DOME protocol: one window per val scene from its first frame" if s.protocol == "dome"
                else "OccWorld protocol: every stride-1 window")
    rep = Report("OccTENS demo: the world model against the baselines",
                 subtitle=f"synthetic driving world (seed {s.seed}), {fc[0]['num_windows']} val windows ({protocol}), "
                          f"{fc[0]['history']} history -> {fc[0]['future']} future frames at "
                          f"{fc[0]['step_seconds'][0]:g} s; {where}" + ("; --quick smoke run" if s.quick else ""),
                 cell=value_text)  # its cells read as the Markdown tables' (one formatter)
    _result_sections(rep, fc, pl, ct)
    _animation_section(rep, out / "figures", s, val_scenes, method_label(fc[0]))
    sec = rep.section("Scene tokenizer: reconstruction on val")
    sec.table([recon_row(_read(evals / "recon.json"))],
              caption=f"decode(encode(x)) vs x with {world_dir / 'tokenizer'} (%)")
    if manifest is not None:
        sec = rep.section("Shipped weights: recorded figures and provenance")
        sec.text(f"From {world_dir / 'MANIFEST.json'} (what the weights' producer measured and recorded).")
        sec.table(_flatten(manifest), columns=["field", "value"], floatfmt=".3g")
    _commands_section(rep, s, world_dir, results, elapsed)
    return rep.save(out / "report.html")


def _result_sections(rep: Any, fc: list[dict[str, Any]], pl: list[dict[str, Any]], ct: list[dict[str, Any]]) -> None:
    """The report's tables and charts: forecasting, planning and control reports, the world
    model's first, then the baselines'."""
    from occtens.viz.plots import line_chart

    wm = method_label(fc[0])
    sec = rep.section("Results")
    sec.text(f"{wm} forecasts the occupancy of the next 3 s from 4 past frames and predicts its own ego "
             f"poses. copy-last repeats the last frame; ego-warp-cv moves it by a constant-velocity ego "
             f"motion; ego-warp-gt moves it by the ground-truth future poses (it is given the future: an "
             f"upper bound of a static-world forecast, not a competitor).")
    n = fc[0].get("num_windows", "?")
    sec.text(f"{'This is' if n == 1 else 'These are'} {n} window{'' if n == 1 else 's'}, too few to tell methods "
             f"a few points apart, and the figures here carry no intervals: the measured comparison (every val "
             f"window of the default set and of 12 unseen worlds, 95 % scene-bootstrap intervals and paired "
             f"differences) is the results table of the project's README.")
    sec.table(forecast_rows(fc), caption="4D occupancy forecasting: mIoU / IoU (%) at 1 s, 2 s, 3 s")
    sec.table(planning_rows(pl), caption="Motion planning: L2 (m) and box-collision rate (%) at 1 s, 2 s, 3 s")
    sec.table(control_rows(ct), caption="Pose controllability: static-world mIoU (%) of each generated frame "
                                        "against the previous one moved by the commanded motion, per command")

    sec = rep.section("By horizon")
    ctl = ct[0]
    charts = [
        (_horizon_chart(fc, "miou", "Forecasting mIoU by horizon", "mIoU (%)"), "plot_miou.png", "forecasting mIoU"),
        (_horizon_chart(fc, "iou", "Forecasting IoU by horizon", "IoU (%)"), "plot_iou.png", "forecasting IoU"),
        (_horizon_chart(pl, "l2_at", "Planning L2 by horizon", "L2 (m)"), "plot_l2.png", "planning L2 at t"),
        (_horizon_chart(pl, "collision_box", "Planning collisions by horizon", "collision (%)"),
         "plot_collision.png", "planning box-collision rate at t"),
        (line_chart({k: e["static_miou"] for k, e in ctl["commands"].items()}, ctl["step_seconds"],
                    f"Controllability of {wm} by command", "horizon (s)", "static mIoU (%)"),
         "plot_control.png", f"static-world mIoU of {wm} under each command"),
    ]
    for img, name, caption in charts:
        sec.image(img, caption=caption, embed=False, name=f"figures/{name}")

    sec = rep.section("Per-class IoU")
    sec.table(per_class_rows(fc), caption="IoU (%) per class, mean over 1 s / 2 s / 3 s where the class occurs "
                                          "in the ground truth ('absent': never)")


def _animation_section(rep: Any, figs: Path, s: DemoSettings, val_scenes: list[str], wm: str) -> None:
    """The GIFs the render stages wrote: forecasts, steered forecasts, the whole val scene."""
    sec = rep.section("Animations")
    for sc in val_scenes[: s.render_scenes]:
        sec.image(figs / f"forecast_{sc}" / "forecast.gif", embed=False,
                  caption=f"{sc}: history, then the GT future beside {wm}'s forecast (its own poses, BEV)")
    for name in STEERED:
        sec.image(figs / f"steer_{name}" / "forecast.gif", embed=False,
                  caption=f"{val_scenes[0]} under a commanded {name.replace('-', ' ')} (pose control; the left "
                          f"column is what the car really did)")
    sec.image(figs / "val_scene.gif", embed=False, caption=f"{val_scenes[0]}, the whole val scene (iso and BEV)")


def _commands_section(rep: Any, s: DemoSettings, world_dir: Path, results: dict[str, StageResult],
                      elapsed: float) -> None:
    """How the report was made: the stages' commands and times, the world model's config, the settings."""
    sec = rep.section("Commands and configs")
    sec.text("Every stage is an ordinary occtens command (or, where noted, a call of the project's functions); "
             "a re-run reuses the stages whose inputs did not change.")
    rows = [{"stage": r.name, "wall time (s)": round(r.seconds, 1), "this run": "reused" if r.reused else "ran",
             "commands": "\n".join(r.commands)} for r in results.values()]
    sec.table(rows, caption=f"stages (total this run: {elapsed:.0f} s)", floatfmt=".1f")
    cfg = json.loads((world_dir / "config.json").read_text())
    sec.table(_flatten(cfg.get("config", {})), columns=["field", "value"],
              caption=f"world model config ({world_dir / 'config.json'})")
    settings = {k: v for k, v in asdict(s).items() if not (k == "weights" and s.trains)}
    sec.table(_flatten(settings), columns=["field", "value"], caption="demo settings")


# ---------------------------------------------------------------------------------------------
# CLI


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the shipped world model against the baselines on a synthetic driving world",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default=str(DEFAULT_WEIGHTS), metavar="DIR",
                   help="world-model run export to evaluate (default: the repository's weights/cpu)")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--quick", action="store_true", help="smoke run: 3 small scenes, tiny models trained in seconds")
    p.add_argument("--from-scratch", action="store_true",
                   help="train the tokenizer (configs/cpu_long.yaml) and the world model (preset cpu) instead of "
                        "loading --weights (hours on two cores; says how long up front)")
    p.add_argument("--protocol", default="dome", choices=("dome", "occworld"),
                   help="eval windows: dome = one per val scene (default, minutes), occworld = every stride-1 window")
    p.add_argument("--seed", type=int, default=0, help="synthetic world seed (default 0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    s = DemoSettings(weights=args.weights, from_scratch=args.from_scratch, quick=args.quick, seed=args.seed,
                     protocol=args.protocol)
    try:
        run_demo(args.out, s)
    except DemoError as e:
        from occtens.cli import CLIError

        raise CLIError(str(e)) from None
    return 0
