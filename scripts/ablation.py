"""The paper's ablation table at one budget: every row trained the same way and measured on every val set.

    python scripts/ablation.py --data synth_index.json --val default=synth.json --val unseen=unseen.json \\
        --runs /work/runs/ablation --out docs/results/ablation_cpu/budget \\
        --tokenizer-steps 2000 --world-steps 300 --max-minutes 100

Rows (:data:`ROWS`): TENS (the preset's recipe as it is: the shipped model's), NTP, the
non-decomposed layout, no pose aggregation (:meth:`occtens.world.config.WorldConfig.without_pose`),
and 2 / 4 / 8 scales (the TENS row is the 6-scale one). Each scale list gets its own scene
tokenizer, trained ``--tokenizer-steps`` on ``--data`` (``RUNS/tok_sN``); each row's world model is
trained ``--world-steps`` on its tokenizer (``RUNS/world_ROW``): one budget for every row, recorded
in ``OUT/budget.json``, and a second invocation with another budget is refused (one table, one
budget). Then, per val set ``NAME=INDEX``: ``OUT/NAME/forecast_ROW.json`` and ``planning_ROW.json``
(one generation per window, :func:`occtens.eval.api.evaluate`; the no-pose row forecasts only),
their paired differences against TENS (``compare_ROW_vs_tens.json``, ``occtens eval compare``), the
latency of every row in one pass on this machine (``OUT/latency/ROW.json``, ``occtens bench
latency`` at the rows' sizes: random weights, so it is measured before any training, while this
script is the one job running) and ``OUT/table.md`` (``occtens eval table --ablation OUT``).
``--shipped weights/cpu`` adds the shipped model (trained elsewhere, at a larger budget) measured on the
same windows: a separate line below the rows (``NAME/forecast_shipped.json`` ...), with its paired
difference against TENS; ``--baselines`` adds copy-last and constant velocity (``ego-warp-cv`` forecasts,
``cv-planner`` plans: :data:`occtens.eval.ablation.BASELINE_LINES`) on the same windows, the physics a row must beat.

Resumable in chunks: each invocation does what is not done yet, one tokenizer at a time (the TENS
row's first, then each of its rows trained and measured before the next tokenizer begins, the cheapest
to measure first: :data:`MEASURE_ORDER`), and stops
starting new work once ``--max-minutes`` are spent (a training stage gets the minutes left and
resumes from its checkpoint next time); run the same command again until it prints "all done". A
row whose reports are all in ``--out`` is not trained again: keep ``--out`` in the repository and
the finished rows survive the loss of ``--runs``; ``--tokenizers DIR`` (in the repository:
``weights/ablation``) does the same for the tokenizers: each finished one is copied to ``DIR/tok_sN``
(its model, motion tokenizer, run record and metrics) and one found there is used, not trained again,
so the rows of a tokenizer can be trained in later sessions on other machines. Training runs in
a child process (``occtens train ... --resume``); the run folders belong outside the repository.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from occtens.cli import main as occtens
from occtens.config import to_dict
from occtens.eval.ablation import BASELINE_LINES, ROW_SCALES, SHIPPED, line_tasks
from occtens.io import read_json, safe_component
from occtens.presets import SCALE_LISTS, get_preset
from occtens.runs import TokenizerRun, WorldRun

# the rows (and their tokenizers' scale counts): occtens.eval.ablation.ROW_SCALES, which the table reads too;
# each row's own world-model overrides of the preset ("no-pose"'s come from the preset: no_pose_overrides)
ROWS = tuple(ROW_SCALES)
WORLD_OVERRIDES: dict[str, tuple[str, ...]] = {"ntp": ("world.variant=ntp",),
                                               "nondecomposed": ("world.variant=nondecomposed",)}
# the order of a tokenizer's rows: TENS first (the reference of every comparison), then the cheapest to measure:
# no pose forecasts only, the non-decomposed layout runs longer than TENS, NTP (a forward per token) the longest
MEASURE_ORDER = {"tens": 0, "no-pose": 1, "nondecomposed": 2, "ntp": 3}
# what --tokenizers keeps of a finished tokenizer run: the model and motion tokenizer a world run reads
# (occtens.train.world_stage.tokenizer_source), and the run's record and metrics (how it was trained)
KEPT_FILES = (*TokenizerRun.MODEL_FILES, "motion_tokenizer.json", "run.json", "metrics.csv")
LATENCY_VARIANT = {"ntp": ["--variant", "ntp"], "nondecomposed": ["--variant", "nondecomposed"],
                   "no-pose": ["--no-pose"]}


def _scales_arg(scales: Any) -> str:
    return "[" + ",".join(str(int(s)) for s in scales) + "]"


def no_pose_overrides(preset: str, base: list[str]) -> tuple[str, ...]:
    """``--set`` items of the preset's no-pose-aggregation ablation: no pose token and none of the ego
    priors that read it (:meth:`WorldConfig.without_pose`)."""
    world = get_preset(preset, base).world.without_pose()
    ego = "null" if world.ego_priors is None else json.dumps(to_dict(world.ego_priors))
    return ("world.pose_token=false", f"world.ego_priors={ego}")


class Plan:
    """What one budget trains and measures, and where: the rows, their tokenizers and overrides."""

    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.runs, self.out = Path(args.runs), Path(args.out)
        self.rows = [r.strip() for r in args.rows.split(",") if r.strip()]
        unknown = [r for r in self.rows if r not in ROWS]
        if unknown or "tens" not in self.rows:
            raise SystemExit(f"--rows: {', '.join(unknown) or 'tens missing'} (rows: {', '.join(ROWS)}; "
                             "tens is the reference of every comparison)")
        own = tuple(get_preset(args.preset, args.overrides).tokenizer.scales)
        self.scale_lists = {n: SCALE_LISTS.get(n) for n in (2, 4, 6, 8)}
        self.scale_lists[6] = own  # the TENS row's: the preset's own
        for spec in args.scale_list:
            n, _, lst = spec.partition("=")
            self.scale_lists[int(n)] = tuple(int(s) for s in lst.split(","))
        self.vals: dict[str, str] = {}
        for spec in args.val:
            name, sep, index = spec.partition("=")
            if not sep or not name or not index:
                raise SystemExit(f"--val {spec!r}: expected NAME=INDEX.json")
            if safe_component(name) != name or name in ("latency",):
                raise SystemExit(f"--val {spec!r}: NAME names a folder of --out: letters, digits, '-', '_', "
                                 "not 'latency'")
            self.vals[name] = index
        self.windows = {n: int(w) for n, _, w in (s.partition("=") for s in args.windows)}

    def tokenizer_overrides(self, n: int) -> tuple[str, ...]:
        """The ``--set`` items of every row (``--set`` given to this script) and the ``n``-scale list."""
        lst = self.scale_lists[n]
        if lst is None:
            raise SystemExit(f"no scale list for {n} scales: give --scale-list {n}=1,...")
        return (*self.args.overrides, f"tokenizer.scales={_scales_arg(lst)}")

    def world_overrides(self, row: str) -> tuple[str, ...]:
        """The row's world-model ``--set`` items: its tokenizer's (the scale list sets the vocabulary) and its own."""
        own = no_pose_overrides(self.args.preset, self.args.overrides) if row == "no-pose" \
            else WORLD_OVERRIDES.get(row, ())
        return (*self.tokenizer_overrides(ROW_SCALES[row]), *own)

    def scale_counts(self) -> list[int]:
        """The scale counts of the rows: one tokenizer each."""
        return sorted({ROW_SCALES[r] for r in self.rows})

    def tokenizer_run(self, n: int) -> Path:
        return self.runs / f"tok_s{n}"

    def kept_tokenizer(self, n: int) -> Path | None:
        """``--tokenizers DIR/tok_sN``: where the finished ``n``-scale tokenizer is kept, or None."""
        return None if self.args.tokenizers is None else Path(self.args.tokenizers) / self.tokenizer_run(n).name

    def world_run(self, row: str) -> Path:
        return self.runs / f"world_{row}"

    def budget(self) -> dict[str, Any]:
        a = self.args
        return {"preset": a.preset, "overrides": list(a.overrides), "data": str(Path(a.data).resolve()),
                "tokenizer_steps": a.tokenizer_steps, "world_steps": a.world_steps,
                "scale_lists": {str(n): list(self.scale_lists[n]) for n in self.scale_counts()},
                "rows": {r: {"tokenizer": self.tokenizer_run(ROW_SCALES[r]).name,
                             "tokenizer_overrides": list(self.tokenizer_overrides(ROW_SCALES[r])),
                             "world_overrides": list(self.world_overrides(r))} for r in self.rows},
                "val": self.vals, "windows": self.windows}


def _write_report(folder: Path, row: str, task: str, rep: dict[str, Any]) -> None:
    """``folder/TASK_ROW.json`` and its markdown: one report of a row or line, marked with its row (which the table
    checks against the file name) and its input (the ground-truth history)."""
    from occtens.eval.cli import write_report
    from occtens.eval.tables import forecast_markdown, planning_markdown

    rep = {**rep, "input": "ground truth", "row": row}
    write_report(folder / f"{task}_{row}.json", rep, (forecast_markdown if task == "forecast" else planning_markdown)(rep))


def keep_tokenizer(run: Path, kept: Path) -> None:
    """Copy the finished tokenizer ``run``'s :data:`KEPT_FILES` to ``kept`` whole or not at all, through
    :func:`occtens.io.replace_folder` (a copy cut short leaves ``kept`` as it was), each file fsynced."""
    from occtens.io import fsync_dir, replace_folder

    missing = [n for n in KEPT_FILES if not (run / n).is_file()]
    if missing:
        raise SystemExit(f"{run}: a finished tokenizer run without {', '.join(missing)}")
    with replace_folder(kept, "ablation") as part:
        for name in KEPT_FILES:
            shutil.copyfile(run / name, part / name)
            with open(part / name, "rb") as f:
                os.fsync(f.fileno())
        fsync_dir(part)
    print(f"kept {run} in {kept}", flush=True)


def _finished(run: Path, steps: int) -> bool:
    """Whether a training run reached ``steps`` (its latest checkpoint is that step's and its model is saved)."""
    latest = run / "checkpoints" / "latest"
    return (run / "model.safetensors").is_file() and latest.is_file() and \
        latest.read_text().strip() == f"step_{steps:08d}"


class Driver:
    def __init__(self, plan: Plan):
        self.plan, self.args = plan, plan.args
        self.deadline = time.monotonic() + 60.0 * self.args.max_minutes if self.args.max_minutes else None

    def minutes_left(self) -> float | None:
        return None if self.deadline is None else (self.deadline - time.monotonic()) / 60.0

    def out_of_time(self) -> bool:
        left = self.minutes_left()
        return left is not None and left <= 0.5

    def train(self, stage: str, run: Path, steps: int, overrides: tuple[str, ...], extra: list[str]) -> bool:
        """One chunk of ``occtens train STAGE`` into ``run``, resumed; True once the run reached ``steps``."""
        if _finished(run, steps):
            return True
        if self.out_of_time():
            return False
        a = self.args
        cmd = [sys.executable, "-m", "occtens.cli", "train", stage, "--preset", a.preset, "--data", a.data,
               "--out", str(run), "--max-steps", str(steps), "--resume", "--no-progress", *extra]
        for o in overrides:
            cmd += ["--set", o]
        if (left := self.minutes_left()) is not None:
            cmd += ["--max-minutes", f"{left:.2f}"]
        cmd += a.train_arg
        print(" ".join(cmd), flush=True)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
        return _finished(run, steps)

    def tokenizer(self, n: int) -> Path | None:
        """The finished ``n``-scale tokenizer: the one kept in ``--tokenizers`` (checked against the budget's
        tokenizer config, so a tokenizer of another recipe is refused, naming its file), else ``RUNS/tok_sN``
        trained (one chunk) and, once finished, kept; None while it is not finished."""
        plan = self.plan
        kept = plan.kept_tokenizer(n)
        if kept is not None and kept.is_dir():
            from occtens.pretrained import CheckpointError
            from occtens.tokenizer.scene import load_tokenizer

            if missing := [f for f in KEPT_FILES if not (kept / f).is_file()]:
                raise SystemExit(f"--tokenizers: {kept} lacks {', '.join(missing)}")
            want = get_preset(self.args.preset, list(plan.tokenizer_overrides(n))).tokenizer
            try:
                load_tokenizer(kept, expected_config=want)  # also the weights against config.json's checksum
            except (CheckpointError, OSError, ValueError) as e:
                raise SystemExit(f"--tokenizers: {e}") from None
            return kept
        run = plan.tokenizer_run(n)
        if not self.train("tokenizer", run, self.args.tokenizer_steps, plan.tokenizer_overrides(n), []):
            return None
        if kept is not None:
            keep_tokenizer(run, kept)
            return kept
        return run

    def evaluate(self, row: str, name: str, index_path: str, run: Path | None = None) -> None:
        """``NAME/forecast_ROW.json`` (+ ``planning_ROW.json``) of the row's world model (``run``: the model folder
        of the shipped line, else the row's run), one generation per window; a baseline line's reports, each of
        its own baseline (:data:`BASELINE_LINES`)."""
        import torch

        from occtens.data.index import SceneIndex
        from occtens.eval.api import EvalOptions, evaluate
        from occtens.eval.predictors import load_predictor

        folder = self.plan.out / name
        tasks = line_tasks(row)
        if self.reported(row, name) or self.out_of_time():
            return
        torch.set_num_threads(self.args.threads)
        index = SceneIndex.load(index_path)
        if row in BASELINE_LINES:
            from dataclasses import replace

            from occtens.eval.api import window_config

            folder.mkdir(parents=True, exist_ok=True)
            world = get_preset(self.args.preset, list(self.args.overrides)).world  # the rows' window, not 4 + 6
            for task, baseline in BASELINE_LINES[row].items():
                t0 = time.perf_counter()
                predictor = load_predictor(baseline, index.grid)
                cfg = replace(window_config(predictor, index), history=world.history, future=world.future)
                rep = evaluate(predictor, index, EvalOptions(tasks=(task,), windows=self.plan.windows.get(name),
                                                             config=cfg.validate()))[task]
                print(f"{baseline} ({row}) {task} on {name} ({index_path}): {time.perf_counter() - t0:.0f} s",
                      flush=True)
                _write_report(folder, row, task, {**rep, "data": index_path})
            return
        run = self.plan.world_run(row) if run is None else run
        predictor = load_predictor(str(run), index.grid)
        predictor.name = f"ablation:{row}"
        extra = self.shipped_record(predictor, run) if row == SHIPPED else {}
        t0 = time.perf_counter()
        reports = evaluate(predictor, index, EvalOptions(tasks=tasks, windows=self.plan.windows.get(name)))
        print(f"{row} on {name} ({index_path}): {time.perf_counter() - t0:.0f} s", flush=True)
        folder.mkdir(parents=True, exist_ok=True)
        # the weights checksum of the tokenizer the row was trained on (its run's record): rows that share a
        # tokenizer show it, whichever --runs folder or machine trained them
        tok_sha = read_json(WorldRun(run).run_record, "run record").get("tokenizer", {}).get("weights_sha256")
        for task, rep in reports.items():
            _write_report(folder, row, task, {**rep, "data": index_path, "run": str(run), "tokenizer_sha256": tok_sha,
                                              **extra})

    def shipped_record(self, predictor: Any, folder: Path) -> dict[str, Any]:
        """What the shipped line's reports say of it: its budget (the step counts its MANIFEST.json records) and
        whether it has the TENS row's sizes (world and tokenizer configs equal to the row's), so that the table
        can give it the TENS row's latency."""
        want = get_preset(self.args.preset, list(self.plan.world_overrides("tens")))
        same = predictor.model.cfg == want.world and predictor.tokenizer.cfg == want.tokenizer
        rec: dict[str, Any] = {"same_sizes_as_tens": bool(same)}
        if (m := WorldRun(folder).read_manifest()) is not None:
            rec["budget"] = {"tokenizer_steps": m["tokenizer"]["steps"], "world_steps": m["world"]["steps"]}
        return rec

    def compare(self, row: str, name: str) -> None:
        folder = self.plan.out / name
        for task in ("forecast", "planning"):
            a, b = folder / f"{task}_{row}.json", folder / f"{task}_tens.json"
            prefix = "" if task == "forecast" else "planning_"
            out = folder / f"compare_{prefix}{row}_vs_tens.json"
            # made again when a report is newer than it (a row measured again after a lost --runs)
            if row != "tens" and a.is_file() and b.is_file() and (
                    not out.is_file() or out.stat().st_mtime_ns < max(a.stat().st_mtime_ns, b.stat().st_mtime_ns)):
                if occtens(["eval", "compare", str(a), str(b), "--out", str(out)]) != 0:
                    raise SystemExit(f"failed: occtens eval compare {a} {b}")

    def latency(self) -> None:
        """Every row's latency in one pass (``occtens bench latency --json`` at its sizes, random weights: a
        row's speed does not depend on its training, so the pass needs none and runs first); all rows again
        when any is missing, so that the column is always one run on one machine."""
        folder = self.plan.out / "latency"
        if all((folder / f"{r}.json").is_file() for r in self.plan.rows) or self.out_of_time():
            return
        folder.mkdir(parents=True, exist_ok=True)
        from occtens.io import atomic_write_json

        for row in self.plan.rows:
            cmd = [sys.executable, "-m", "occtens.cli", "bench", "latency", "--preset", self.args.preset, "--json",
                   "--threads", str(self.args.threads), "--no-compare", *self.args.latency_arg,
                   *LATENCY_VARIANT.get(row, [])]
            for o in self.plan.tokenizer_overrides(ROW_SCALES[row]):  # every row's and the scale list; the variant's
                cmd += ["--set", o]                                 # own are LATENCY_VARIANT's flags
            print(" ".join(cmd), flush=True)
            res = subprocess.run(cmd, check=True, capture_output=True, text=True)
            atomic_write_json(folder / f"{row}.json", {**json.loads(res.stdout.strip().splitlines()[-1]), "row": row})

    def reported(self, row: str, name: str) -> bool:
        """Whether the row's reports on val set ``name`` are in ``--out``."""
        return all((self.plan.out / name / f"{t}_{row}.json").is_file() for t in line_tasks(row))

    def measured(self, row: str) -> bool:
        """Whether every report of the row is in ``--out``: then it is neither trained nor measured again, so
        the finished rows of an ``--out`` kept in the repository outlive a lost ``--runs`` folder."""
        return all(self.reported(row, name) for name in self.plan.vals)

    def run(self) -> bool:
        plan, a = self.plan, self.args
        extras = [*[SHIPPED] * bool(a.shipped), *list(BASELINE_LINES) * a.baselines]
        # the lines below the rows first: they need no training, only their measurement on the same windows
        for name, index in plan.vals.items():
            for line in extras:
                self.evaluate(line, name, index, run=Path(a.shipped) if line == SHIPPED else None)
        self.latency()
        # one tokenizer at a time, the TENS row's first, and its rows trained and measured before the next
        # tokenizer begins: the paper's main comparison (TENS, NTP, non-decomposed, no pose) is done first,
        # in the order of MEASURE_ORDER so that a chunk finishes as many rows as it can
        for n in sorted(plan.scale_counts(), key=lambda n: n != ROW_SCALES["tens"]):
            rows = sorted((r for r in plan.rows if ROW_SCALES[r] == n and not self.measured(r)),
                          key=lambda r: MEASURE_ORDER.get(r, 0))
            tokenizer = self.tokenizer(n) if rows else None
            if tokenizer is None:
                continue
            for row in rows:
                if self.train("world", plan.world_run(row), a.world_steps, plan.world_overrides(row),
                              ["--tokenizer", str(tokenizer)]):
                    for name, index in plan.vals.items():
                        self.evaluate(row, name, index)
        for name in plan.vals:
            for row in [*plan.rows, *extras]:
                self.compare(row, name)
        measured = all(self.measured(r) for r in [*plan.rows, *extras])
        complete = measured and all((plan.out / "latency" / f"{r}.json").is_file() for r in plan.rows)
        table = ["eval", "table", "--ablation", str(plan.out), "--out", str(plan.out / "table.md")]
        if complete and occtens(table) != 0:
            raise SystemExit("failed: occtens eval table --ablation")
        return complete


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="the scene index every row trains on (train split)")
    ap.add_argument("--val", action="append", default=[], metavar="NAME=INDEX", required=True,
                    help="a val set to measure every row on (repeatable; e.g. default=synth.json unseen=unseen.json)")
    ap.add_argument("--runs", required=True, help="folder of the training runs (outside the repository)")
    ap.add_argument("--out", required=True, help="folder of the reports, the latency figures and table.md")
    ap.add_argument("--tokenizers", default=None, metavar="DIR",
                    help="keep each finished tokenizer in DIR/tok_sN and use one found there (e.g. weights/ablation)")
    ap.add_argument("--shipped", default=None, metavar="DIR",
                    help="also measure this model (e.g. weights/cpu, trained at its own budget) on the same windows: "
                         "a separate line of the table, with its paired difference against TENS")
    ap.add_argument("--baselines", action="store_true",
                    help="also measure the baselines on the same windows: copy-last, and constant velocity "
                         "(ego-warp-cv forecasts, cv-planner plans), lines below the rows with their paired "
                         "differences against TENS")
    ap.add_argument("--preset", default="shipped", help="the recipe of every row (default: the shipped model's)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override one preset field for every row, training and latency (repeatable)")
    ap.add_argument("--tokenizer-steps", type=int, required=True, help="each scale list's tokenizer's steps")
    ap.add_argument("--world-steps", type=int, required=True, help="each row's world-model steps")
    ap.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated subset of {', '.join(ROWS)}")
    ap.add_argument("--scale-list", action="append", default=[], metavar="N=S1,S2,...",
                    help="the scale list of the N-scale rows (default: occtens.presets.SCALE_LISTS; 6 = the preset's)")
    ap.add_argument("--windows", action="append", default=[], metavar="NAME=N",
                    help="evaluate N windows of val set NAME, spread evenly (default: all)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the evaluation and the latency")
    ap.add_argument("--max-minutes", type=float, default=None, help="start no new work after this many minutes")
    ap.add_argument("--train-arg", action="append", default=[], help="an extra argument of every training call")
    ap.add_argument("--latency-arg", action="append", default=[], help="an extra argument of every latency call")
    args = ap.parse_args(argv)
    plan = Plan(args)
    plan.out.mkdir(parents=True, exist_ok=True)
    budget, path = plan.budget(), plan.out / "budget.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if old != budget:
            diff = sorted(k for k in set(old) | set(budget) if old.get(k) != budget.get(k))
            raise SystemExit(f"{path}: these reports are of another budget ({', '.join(diff)} differ); "
                             "one table is one budget: give another --out")
    else:
        from occtens.io import atomic_write_json

        atomic_write_json(path, budget)
    complete = Driver(plan).run()
    print("all done: " + str(plan.out / "table.md") if complete else "not done yet: run the same command again")
    return 0


if __name__ == "__main__":
    sys.exit(main())
