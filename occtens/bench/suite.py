"""``occtens bench suite``: every latency figure of the forecast in one go, JSONs and a Markdown summary.

Each figure is one ``occtens bench latency --json`` run in a subprocess of its own (so its peak
RSS is its own), at ``--threads`` threads:

- the headline: each of ``--presets`` (paper, cpu) in each of ``--dtypes`` (fp32, bf16) at batch
  1, with the NTP and no-KV-cache comparisons (NTP timed on ``--ntp-frames`` frames and scaled
  where a preset is listed there: the paper preset's NTP loop is 8262 steps a forecast);
- scales: ``cpu-scalesN`` for N in ``--scales`` (2, 4, 6, 8) in ``--scaling-dtype``;
- batch: each of ``--presets`` at every batch in ``--batches`` (1, 2, 4) in ``--scaling-dtype``;
- variants: ``--variants`` (ntp, nondecomposed, no-pose) at ``--variant-preset`` (cpu), the
  latency rows of the ablation table (``occtens eval table --ablation``).

Before them the matmul peak of this machine at ``--threads`` is measured per dtype (the median
of a few 2048^3 matmuls), so the summary can give each figure's achieved fraction of it, and the
rate of the attention kernel at the paper preset's largest call (SDPA, stack 1's finest-scale block
of 625 queries against ten frames of 1377 keys, 4 heads of 32): three quarters of the paper
preset's generation FLOPs are attention, which runs far below the matmul peak on a CPU, so the
summary bounds the generation by both. The
summary (``summary.md``) lists every run, the latency goals checked against the headline runs
(total <= 1.0 s in the faster dtype, generation <= 0.3 s, >= 10x NTP, >= 3x no cache), and the
scaling tables. ``--dry-run`` prints the planned commands and runs nothing; ``--summary-only``
rewrites ``summary.md`` from the JSONs an earlier run left in ``--out``.

On a CPU without native bf16 (:func:`occtens.precision.cpu_bf16_native`: AVX2 without AVX-512,
for one) the bf16 runs are left out, with a note, and the scaling runs use fp32: there bf16 falls
back to loops tens of times slower than float32 (the paper preset's bf16 forecast would take many
minutes per repeat). ``--allow-slow-bf16`` runs them anyway. The CPU's capability is recorded in
``matmul_peak.json`` and the summary's heading.

    occtens bench suite --out /tmp/latency [--threads 2] [--dry-run]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

__all__ = ["add_parser", "cmd_suite", "Job", "plan", "drop_slow_bf16", "matmul_peak_gflops", "attention_gflops",
           "ATTENTION_SHAPE", "GOALS", "summary_markdown"]

GOALS = {"total_s": 1.0, "generate_s": 0.3, "ntp_ratio": 10.0, "nocache_ratio": 3.0}


@dataclasses.dataclass(frozen=True)
class Job:
    """One ``bench latency`` run: what it measures (``group``) and its command-line options."""

    group: str  # headline | scales | batch | variant
    preset: str
    dtype: str
    batch: int = 1
    variant: str = "tens"
    no_pose: bool = False
    compare: bool = False
    ntp_frames: int | None = None

    @property
    def name(self) -> str:
        v = self.variant + ("-nopose" if self.no_pose else "")
        return f"{self.group}_{self.preset}_{v}_{self.dtype}_b{self.batch}"

    def argv(self, threads: int, repeats: int, warmup: int) -> list[str]:
        a = ["bench", "latency", "--preset", self.preset, "--variant", self.variant, "--dtype", self.dtype,
             "--batch", str(self.batch), "--threads", str(threads), "--repeats", str(repeats),
             "--warmup", str(warmup), "--json"]
        if self.no_pose:
            a.append("--no-pose")
        if not self.compare:
            a.append("--no-compare")
        elif self.ntp_frames is not None:
            a += ["--ntp-frames", str(self.ntp_frames)]
        return a


def _csv(s: str) -> list[str]:
    return [v for v in s.split(",") if v]


def _ntp_frames(s: str) -> dict[str, int]:
    """"paper=1,cpu=2" -> {"paper": 1, "cpu": 2}."""
    out = {}
    for item in _csv(s):
        k, sep, v = item.partition("=")
        if not sep or not v.isdigit() or int(v) < 1:
            raise ValueError(f"--ntp-frames: {item!r} is not PRESET=FRAMES (FRAMES >= 1)")
        out[k] = int(v)
    return out


def plan(args: argparse.Namespace) -> list[Job]:
    """The jobs of a suite, in the order they run (module docstring)."""
    ntp = _ntp_frames(args.ntp_frames)
    jobs = [Job("headline", p, d, compare=True, ntp_frames=ntp.get(p)) for p in _csv(args.presets)
            for d in _csv(args.dtypes)]
    jobs += [Job("scales", f"cpu-scales{n}", args.scaling_dtype) for n in _csv(args.scales)]
    jobs += [Job("batch", p, args.scaling_dtype, batch=int(b)) for p in _csv(args.presets) for b in _csv(args.batches)]
    for v in _csv(args.variants):
        if v == "no-pose":
            jobs.append(Job("variant", args.variant_preset, args.scaling_dtype, no_pose=True))
        else:
            jobs.append(Job("variant", args.variant_preset, args.scaling_dtype, variant=v))
    return jobs


def drop_slow_bf16(args: argparse.Namespace, native: bool) -> list[str]:
    """Without native bf16 (and no ``--allow-slow-bf16``): bf16 out of ``--dtypes``, fp32 for the scaling
    runs. Changes ``args`` in place; returns a note per change (module docstring)."""
    if native or args.allow_slow_bf16:
        return []
    notes = []
    dtypes = _csv(args.dtypes)
    if "bf16" in dtypes:
        kept = [d for d in dtypes if d != "bf16"] or ["fp32"]
        args.dtypes = ",".join(kept)
        notes.append(f"--dtypes: bf16 left out (this CPU has no native bf16), measuring {args.dtypes}")
    if args.scaling_dtype == "bf16":
        args.scaling_dtype = "fp32"
        notes.append("--scaling-dtype: fp32 instead of bf16 (this CPU has no native bf16)")
    return notes


def _gflops(fn: Callable[[], object], flop: float, repeats: int) -> float:
    """GFLOP/s of ``fn`` (``flop`` FLOPs a call): the median of ``repeats`` calls after one warm-up
    (:func:`occtens.eval.latency.time_call`)."""
    from occtens.eval.latency import time_call

    return flop / time_call(fn, repeats, warmup=1) / 1e9


def matmul_peak_gflops(dtype: str, threads: int, n: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of an n^3 matmul in ``dtype`` at ``threads`` threads (median of ``repeats`` after one)."""
    import torch

    torch.set_num_threads(threads)
    dt = torch.bfloat16 if dtype == "bf16" else torch.float32
    a, b = torch.randn(n, n, dtype=dt), torch.randn(n, n, dtype=dt)
    return _gflops(lambda: a @ b, 2 * n ** 3, repeats)


ATTENTION_SHAPE = (4, 625, 13770, 32)  # heads, queries, keys, head dim: stack 1's largest call at the paper preset


def attention_gflops(dtype: str, threads: int, repeats: int = 5) -> float:
    """GFLOP/s of SDPA at :data:`ATTENTION_SHAPE` in ``dtype`` (4 h L S d FLOPs a call; median of
    ``repeats`` after one)."""
    import torch
    import torch.nn.functional as F

    torch.set_num_threads(threads)
    h, L, S, d = ATTENTION_SHAPE
    dt = torch.bfloat16 if dtype == "bf16" else torch.float32
    q, kv = torch.randn(1, h, L, d, dtype=dt), torch.randn(1, h, S, d, dtype=dt)
    return _gflops(lambda: F.scaled_dot_product_attention(q, kv, kv), 4 * h * L * S * d, repeats)


def run_job(job: Job, args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """Run one job in a fresh interpreter (``python -m occtens.cli``: the installed package, e.g.
    ``pip install -e .``); its JSON is written to ``out/<name>.json`` and returned."""
    from occtens.io import atomic_write_json

    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    argv = job.argv(args.threads, args.repeats, args.warmup)
    p = subprocess.run([sys.executable, "-m", "occtens.cli", *argv], capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"{job.name}: `occtens {' '.join(argv)}` failed ({p.returncode}):\n{p.stderr[-2000:]}")
    rec = {**json.loads(p.stdout.strip().splitlines()[-1]), "group": job.group}
    atomic_write_json(out / f"{job.name}.json", rec)
    return rec


def read_record(path: Path, out: Path) -> dict[str, Any]:
    """One JSON an earlier run wrote to ``out``; a missing or unreadable one is named."""
    from occtens.io import read_json

    return read_json(path, "latency suite record",
                     missing_msg=f"missing (was the suite run into {out} with the same options?)")


def _f(v: Any, digits: int = 3) -> str:
    return "-" if v is None else f"{float(v):.{digits}f}"


def _bound(r: dict[str, Any], peak: float | None, attention_rate: float | None = None) -> str:
    """What the counted FLOPs alone take at the measured matmul peak, against the goals; with the
    generation's attention share where the record has it, and what that attention alone takes at the
    attention kernel's measured rate (``attention_rate`` GFLOP/s) where the suite measured it.

    The matmul figure is the library's 2048^3 matmul, not the hardware's peak: on an AVX-512 EPYC the
    paper preset's encoder convolutions (oneDNN) ran at 213 GFLOP/s against a 184 GFLOP/s matmul. The
    attention figure is the firmer bound: no other attention kernel is faster on a CPU here
    (``benchmarks/bench_bf16_ops.py`` times attention as matmuls beside SDPA)."""
    gen = r.get("gflop_per_stage", {}).get("generate")
    if not peak or gen is None:
        return ""
    att = r.get("attention_gflop", {}).get("generate")
    share = "" if att is None else f" ({att:.0f} of its {gen:.0f} GFLOP attention)"
    line = (f"Bound at the {r['dtype']} matmul peak ({peak:.0f} GFLOP/s): the counted FLOPs alone take "
            f"{r['gflop'] / peak:.2f} s in all, {gen / peak:.2f} s for the generation{share}.")
    if att is not None and attention_rate:
        line += (f" At the {r['dtype']} attention kernel's {attention_rate:.0f} GFLOP/s measured here, that "
                 f"attention alone takes {att / attention_rate:.2f} s.")
    return line


def _goal_lines(heads: list[dict[str, Any]], peaks: dict[str, float], attention: dict[str, float]) -> list[str]:
    """Per preset of the headline runs: :data:`GOALS` checked against its faster dtype, and its bound."""
    lines: list[str] = []
    for preset in dict.fromkeys(r["preset"] for r in heads):
        rs = [r for r in heads if r["preset"] == preset]
        best = min(rs, key=lambda r: r["total_s"])
        checks = [f"total {best['total_s']:.3f} s <= {GOALS['total_s']} s: {best['total_s'] <= GOALS['total_s']}",
                  f"generation {best['generate_s']:.3f} s <= {GOALS['generate_s']} s: "
                  f"{best['generate_s'] <= GOALS['generate_s']}"]
        for k, label in (("ntp_ratio", "NTP"), ("nocache_ratio", "no cache")):
            if k in best:
                gen_k = k.replace("_ratio", "_generate_ratio")  # absent from records written before it
                alone = f" (generation alone {best[gen_k]:.1f}x)" if gen_k in best else ""
                checks.append(f"{label} {best[k]:.1f}x{alone} >= {GOALS[k]:g}x: {best[k] >= GOALS[k]}")
        lines += ["", f"Goals, {preset} in its faster dtype ({best['dtype']}): " + "; ".join(checks) + "."]
        lines += [line for line in [_bound(best, peaks.get(best["dtype"]), attention.get(best["dtype"]))] if line]
    return lines


def summary_markdown(results: list[dict[str, Any]], peaks: dict[str, float], threads: int,
                     cpu: dict[str, Any] | None = None, notes: list[str] | None = None,
                     attention: dict[str, float] | None = None) -> str:
    """The suite's Markdown: every run, the goals against the headline runs, scaling by scales and batch.
    ``cpu``: :func:`occtens.precision.cpu_info` of the machine, named in the heading; ``notes``: what
    :func:`drop_slow_bf16` changed; ``attention``: :func:`attention_gflops` per dtype (None: a run
    recorded before the suite measured it)."""
    attention = attention or {}
    def frac(r: dict[str, Any], stage: str | None = None) -> str:
        """Achieved share (%) of the matmul peak: all counted FLOPs over the total time, or one stage's."""
        peak = peaks.get(r["dtype"])
        if stage is None:
            flop, seconds = r["gflop"], r["total_s"]
        else:
            flop, seconds = r.get("gflop_per_stage", {}).get(stage), r[f"{stage}_s"]
        return "-" if not peak or flop is None else f"{100 * flop / seconds / peak:.1f}"

    from occtens.precision import cpu_label

    where = f", {cpu_label(cpu)}" if cpu and "cpu_capability" in cpu else ""
    lines = [f"# Forecast latency suite ({threads} threads{where})", ""]
    lines += [f"Note: {n}." for n in notes or []] + ([""] if notes else [])
    lines += ["Matmul peak measured here: " + ", ".join(f"{d} {v:.0f} GFLOP/s" for d, v in peaks.items())]
    if attention:
        h, L, S, d = ATTENTION_SHAPE
        lines += [f"Attention kernel (SDPA, {L} queries x {S} keys, {h} heads of {d}): "
                  + ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in attention.items())]
    lines += ["",
             "| group | preset | variant | dtype | batch | encode (s) | generate (s) | decode (s) | total (s) | "
             "tokens | GFLOP | % of matmul peak | generation % of peak | NTP ratio | no-cache ratio | "
             "peak RSS (MiB) |",
             "| --- " * 16 + "|"]
    for r in results:
        ntp = _f(r.get("ntp_ratio"), 1) + ("*" if r.get("ntp_frames_timed", r["future"]) != r["future"] else "")
        lines.append(f"| {r['group']} | {r['preset']} | {r['variant']} | {r['dtype']} | {r['batch']} | "
                     f"{_f(r['encode_s'])} | {_f(r['generate_s'])} | {_f(r['decode_s'])} | {_f(r['total_s'])} | "
                     f"{r['tokens']} | {_f(r['gflop'], 1)} | {frac(r)} | {frac(r, 'generate')} | "
                     f"{ntp if 'ntp_ratio' in r else '-'} | "
                     f"{_f(r.get('nocache_ratio'), 1)} | {r['peak_rss_mib']:.0f} |")
    if any(r.get("ntp_frames_timed", r["future"]) != r["future"] for r in results):
        lines += ["", "`*` NTP timed on fewer frames and scaled to the forecast's (`--ntp-frames`)."]
    lines += _goal_lines([r for r in results if r["group"] == "headline"], peaks, attention)
    for group, key, label in (("scales", "preset", "preset"), ("batch", "batch", "batch")):
        rs = [r for r in results if r["group"] == group]
        if rs:
            lines += ["", f"## Latency against {group}", "", f"| {label} | dtype | total (s) | generate (s) | "
                      "tokens | total per sample (s) |", "| --- " * 6 + "|"]
            lines += [f"| {r[key]} | {r['dtype']} | {_f(r['total_s'])} | {_f(r['generate_s'])} | {r['tokens']} | "
                      f"{_f(r['total_s'] / r['batch'])} |" for r in rs]
    return "\n".join(lines) + "\n"


def add_parser(bsub: argparse._SubParsersAction) -> None:
    """``occtens bench suite`` (registered by :func:`occtens.bench.register`)."""
    ap = bsub.add_parser("suite", help="every latency figure (bench latency runs): JSONs and summary.md in --out",
                         description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for the JSONs and summary.md")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--presets", default="paper,cpu")
    ap.add_argument("--dtypes", default="fp32,bf16")
    ap.add_argument("--scales", default="2,4,6,8", help="cpu-scalesN presets ('' for none)")
    ap.add_argument("--batches", default="1,2,4")
    ap.add_argument("--variants", default="ntp,nondecomposed,no-pose")
    ap.add_argument("--variant-preset", default="cpu")
    ap.add_argument("--scaling-dtype", default="bf16", help="dtype of the scales / batch / variant runs")
    ap.add_argument("--ntp-frames", default="paper=1", help="PRESET=FRAMES: time NTP on fewer frames and scale")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--allow-slow-bf16", action="store_true",
                    help="run the bf16 figures on a CPU without native bf16 too (tens of times slower than fp32)")
    ap.add_argument("--dry-run", action="store_true", help="print the planned commands, run nothing")
    ap.add_argument("--summary-only", action="store_true",
                    help="run nothing: rewrite --out's summary.md from the JSONs a run with the same options left there")
    ap.set_defaults(func=cmd_suite)


def cmd_suite(args: argparse.Namespace) -> int:
    """Plan, run (or print, or summarise) the suite of ``args`` (module docstring)."""
    if args.threads < 1 or args.repeats < 1 or args.warmup < 0:
        raise ValueError("--threads and --repeats must be >= 1, --warmup >= 0")
    out = Path(args.out)
    if args.summary_only:  # the dtypes the run measured (recorded beside its matmul peaks) replace the options'
        rec = read_record(out / "matmul_peak.json", out)
        args.dtypes, args.scaling_dtype = rec.get("dtypes", args.dtypes), rec.get("scaling_dtype", args.scaling_dtype)
        notes = rec.get("notes", [])
    else:
        from occtens.precision import cpu_bf16_native

        notes = drop_slow_bf16(args, cpu_bf16_native())
        for n in notes:
            print(f"note: {n}", file=sys.stderr)
    jobs = plan(args)
    if args.dry_run:
        for j in jobs:
            print(f"{j.name}: occtens {' '.join(j.argv(args.threads, args.repeats, args.warmup))}")
        return 0
    from occtens.io import atomic_write_json, atomic_write_text
    from occtens.precision import cpu_info

    if args.summary_only:
        results = [read_record(out / f"{j.name}.json", out) for j in jobs]
        atomic_write_text(out / "summary.md", summary_markdown(results, rec["gflops"], args.threads, rec, notes,
                                                               rec.get("attention_gflops")))
        print(f"wrote {out / 'summary.md'} from {len(results)} JSONs")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    peaks = {d: matmul_peak_gflops(d, args.threads) for d in dict.fromkeys(_csv(args.dtypes) + [args.scaling_dtype])}
    attention = {d: attention_gflops(d, args.threads) for d in peaks}
    rec = {"threads": args.threads, "gflops": peaks, "attention_gflops": attention, **cpu_info(), "dtypes": args.dtypes,
           "scaling_dtype": args.scaling_dtype, "notes": notes}
    atomic_write_json(out / "matmul_peak.json", rec)
    results = []
    for i, j in enumerate(jobs):
        t0 = time.perf_counter()
        results.append(run_job(j, args, out))
        print(f"[{i + 1}/{len(jobs)}] {j.name}: total {results[-1]['total_s']:.3f} s "
              f"({time.perf_counter() - t0:.0f} s wall)", flush=True)
    atomic_write_text(out / "summary.md", summary_markdown(results, peaks, args.threads, rec, notes, attention))
    print(f"wrote {out / 'summary.md'}")
    return 0

