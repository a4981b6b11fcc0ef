"""The GPU check: one prepared run that measures what the CPU-only development never could.

Run by ``scripts/gpu_check.sh`` (which picks the interpreter and the time limit). Sections, each
timed, each written to the JSON as soon as it ends (a run cut short keeps what it measured), each
caught on its own (a failure is recorded with its error and the next section still runs):

- ``environment``: the GPU (name, capability, memory), CUDA / torch versions, the CPU beside it;
- ``cuda_tests``: the test suite's CUDA tests (tests/world/test_world_cuda.py and the tokenizer
  loss's host-sync test), pass / fail / skip counts and the failures' names;
- ``latency``: :func:`occtens.bench.latency.forecast_latency` (the ``occtens bench latency``
  measurement, CUDA-synchronised around every stage) in fp32 and bf16 at batch 1 and 8: encode /
  generate / decode / total, with the NTP and no-KV-cache ratios at batch 1;
- ``train_steps``: one training step (forward, loss, backward, AdamW) of each stage at batch
  1 / 2 / 4 / 8 per GPU in the preset's precision: seconds per step (median of the timed steps,
  CUDA-synchronised), frames or tokens per second, peak memory (``max_memory_allocated``);
- ``projection``: from the batch-(global / 8) step times, the wall time of the preset's recipe on 8
  GPUs (steps x seconds per step; label decoding, the all-reduce and validation not included).

- ``latency_compiled``: the same forecast with ``torch.compile`` (regional: the tokenizer's encoder
  and decoder and every transformer block of the world model, ``dynamic=True``, so the generation
  loop's step methods run compiled code whatever position they write their KV caches at), fp32 and
  bf16 at batch 1 and 8, CUDA-synchronised per stage like the eager rows; ``compile_s`` is the
  first (compiling) forecast's wall time, the timed forecasts come after it. Last, because
  compiling is the slowest and least predictable part; a setting that fails records its error.

``--dry-run`` runs every section on the CPU at the ``tiny`` preset (the CUDA tests then skip; the
compiled rows, at batch 1 only, use dynamo's ``eager`` backend, which traces and checks every
graph without generating kernels, so the rehearsal stays within two minutes), so the script is exercised by the
slow tests and cannot rot. Without ``--dry-run`` and without CUDA it stops at once with exit code 2
and says so. A section's rows are written to the JSON as each one ends.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Callable

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

CUDA_TESTS = ["tests/world/test_world_cuda.py",
              "tests/tokenizer/test_tokenizer_losses.py::test_fused_loss_reads_nothing_back_to_the_host_on_cuda"]
GPUS_OF_THE_RECIPE = 8


class Budget:
    """Seconds left of the run; a measurement that would start past the end is skipped, and says so."""

    def __init__(self, seconds: float) -> None:
        self.end = time.monotonic() + seconds

    def left(self) -> float:
        return self.end - time.monotonic()


def environment(device: torch.device) -> dict[str, Any]:
    from occtens.precision import cpu_info, cpu_model

    out: dict[str, Any] = {
        "python": platform.python_version(), "torch": torch.__version__, "torch_cuda": torch.version.cuda,
        "cpu": cpu_model() or platform.machine(), "cpu_cores": os.cpu_count(), **cpu_info(), "device": str(device),
        "cuda_available": torch.cuda.is_available(),
    }
    try:
        out["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                                           timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        out.update({"gpu": p.name, "gpu_capability": f"{p.major}.{p.minor}", "gpu_memory_gib": p.total_memory / 2**30,
                    "gpu_count": torch.cuda.device_count(), "cudnn": torch.backends.cudnn.version(),
                    "nccl": ".".join(map(str, torch.cuda.nccl.version())) if hasattr(torch.cuda, "nccl") else None})
    return out


def cuda_tests(out_dir: Path, budget: Budget) -> dict[str, Any]:
    """Run the CUDA tests in a fresh interpreter; counts from pytest's JUnit XML."""
    xml = out_dir / "cuda_tests.xml"
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "", f"--junitxml={xml}", *CUDA_TESTS]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=max(30.0, min(240.0, budget.left())))
    out: dict[str, Any] = {"command": " ".join(cmd[1:]), "exit_code": proc.returncode,
                           "seconds": time.monotonic() - t0, "output_tail": proc.stdout[-2000:] + proc.stderr[-1000:]}
    if xml.is_file():
        cases = ET.parse(xml).getroot().iter("testcase")
        passed, failed, skipped = [], [], []
        for c in cases:
            name = f"{c.get('classname')}::{c.get('name')}"
            if c.find("failure") is not None or c.find("error") is not None:
                failed.append(name)
            elif c.find("skipped") is not None:
                skipped.append(name)
            else:
                passed.append(name)
        out.update({"passed": len(passed), "failed": len(failed), "skipped": len(skipped), "failures": failed,
                    "skipped_names": skipped})
    return out


def latency(preset: str, device: torch.device, dtypes: list[str], batches: list[int], warmup: int, repeats: int,
            budget: Budget, rows: list[dict[str, Any]] | None = None,
            on_row: Callable[[], None] | None = None) -> list[dict[str, Any]]:
    """forecast_latency per (dtype, batch); the NTP / no-cache comparisons at the first batch only.
    Rows are appended to ``rows`` (a new list by default) and ``on_row`` is called after each."""
    from occtens.bench.latency import forecast_latency

    rows = [] if rows is None else rows
    for dtype in dtypes:
        for b in batches:
            if budget.left() < 30:
                rows.append({"dtype": dtype, "batch": b, "skipped": "time budget spent"})
                continue
            try:
                r = forecast_latency(preset, dtype=dtype, device=str(device), batch=b, warmup=warmup, repeats=repeats,
                                     compare=b == batches[0], ntp_frames=1)
                r.pop("gflop_by_op", None)  # per-operator detail: large, and the same for every run
                rows.append(r)
            except Exception as e:  # noqa: BLE001 - a failed setting is recorded, the next one still runs
                rows.append({"dtype": dtype, "batch": b, "error": f"{type(e).__name__}: {e}"})
            _empty_cache(device)
            if on_row is not None:
                on_row()
    return rows


def compile_regions(tok: torch.nn.Module, model: torch.nn.Module, backend: str) -> int:
    """``torch.compile`` in place (``Module.compile``) the tokenizer's encoder and decoder and every
    transformer block of ``model``; returns how many modules were compiled. Regional compilation:
    the blocks are what the generation loop's step methods call, with caches and positions that
    change every step (``dynamic=True`` keeps one graph for all of them instead of one per position)."""
    n = 0
    for m in (getattr(tok, "encoder", None), getattr(tok, "decoder", None)):
        if m is not None:
            m.compile(backend=backend, dynamic=True)
            n += 1
    for stack in (getattr(model, name, None) for name in ("temporal", "spatial", "generation")):
        for blk in getattr(stack, "blocks", []) if stack is not None else []:
            blk.compile(backend=backend, dynamic=True)
            n += 1
    return n


def compiled_latency(preset: str, device: torch.device, dtype: str, batch: int, repeats: int,
                     backend: str = "inductor") -> dict[str, Any]:
    """The forecast of :func:`occtens.bench.latency.forecast_latency` (same setup, stages and timer)
    with :func:`compile_regions` applied: ``compile_s`` (the first, compiling, forecast), then the
    median of ``repeats`` forecasts per stage, CUDA-synchronised around every stage."""
    from occtens.bench.latency import forecast_setup
    from occtens.eval.latency import time_stages

    torch._dynamo.reset()  # each setting compiles its own modules from scratch
    su = forecast_setup(preset, dtype=dtype, device=str(device), batch=batch)
    n = compile_regions(su.tok, su.model, backend)
    with su.autocast():
        t0 = time.perf_counter()
        time_stages(su.stages, su.inputs, 0, 1, su.device)  # compiles (and runs once)
        compile_s = time.perf_counter() - t0
        med = time_stages(su.stages, su.inputs, 1, repeats, su.device)["median_s"]
    return {"preset": preset, "dtype": dtype, "device": str(su.device), "batch": batch, "history": su.history,
            "future": su.future, "compile": f"torch.compile(backend={backend!r}, dynamic=True), {n} modules",
            "compile_s": compile_s, "encode_s": med["encode"], "generate_s": med["generate"],
            "decode_s": med["decode"], "total_s": med["total"], "repeats": repeats, "warmup": 1}


def latency_compiled(preset: str, device: torch.device, dtypes: list[str], batches: list[int], repeats: int,
                     budget: Budget, backend: str = "inductor", rows: list[dict[str, Any]] | None = None,
                     on_row: Callable[[], None] | None = None,
                     eager: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """:func:`compiled_latency` per (dtype, batch), each with ``speedup_vs_eager`` when the eager
    row of the same setting (``eager``: the latency section's rows) was measured."""
    rows = [] if rows is None else rows
    for dtype in dtypes:
        for b in batches:
            if budget.left() < 60:
                rows.append({"dtype": dtype, "batch": b, "skipped": "time budget spent"})
            else:
                try:
                    r = compiled_latency(preset, device, dtype, b, repeats, backend)
                    ref = next((e for e in eager or [] if e.get("dtype") == dtype and e.get("batch") == b
                                and "total_s" in e), None)
                    if ref is not None:
                        r["speedup_vs_eager"] = ref["total_s"] / r["total_s"]
                    rows.append(r)
                except Exception as e:  # noqa: BLE001 - a failed setting is recorded, the next one still runs
                    rows.append({"dtype": dtype, "batch": b, "error": f"{type(e).__name__}: {str(e)[:2000]}"})
                _empty_cache(device)
            if on_row is not None:
                on_row()
    torch._dynamo.reset()
    return rows


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _empty_cache(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()


def _timed_steps(step: Callable[[], None], device: torch.device, steps: int) -> tuple[float, float | None]:
    """(median seconds of ``steps`` steps after one warm-up step, peak GiB allocated or None on the CPU)."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    step()
    _sync(device)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step()
        _sync(device)
        times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    return statistics.median(times), peak


def _autocast(device: torch.device, precision: str):
    import contextlib

    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def tokenizer_step(preset: str, device: torch.device, batch: int, precision: str) -> Callable[[], None]:
    """One tokenizer training step on random labels: forward, the stage's loss, backward, AdamW."""
    from occtens.presets import get_preset
    from occtens.tokenizer.losses import TokenizerLoss
    from occtens.tokenizer.scene import SceneTokenizer

    p = get_preset(preset)
    torch.manual_seed(0)
    model = SceneTokenizer(p.tokenizer).to(device).train()
    loss_fn = TokenizerLoss(p.tokenizer_recipe.loss, p.tokenizer.free_index)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    grid = p.tokenizer.grid_spec()
    g = torch.Generator().manual_seed(1)
    labels = torch.randint(0, grid.num_classes, (batch, *grid.shape), generator=g, dtype=torch.uint8).to(device)

    def step() -> None:
        with _autocast(device, precision):
            loss, _ = loss_fn(model(labels), labels)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    return step


def world_step(preset: str, device: torch.device, batch: int, precision: str) -> Callable[[], None]:
    """One world-model training step on random token windows of the recipe's length (the frozen
    tokenizer gives the next-scale inputs, as in training)."""
    from occtens.bench.train_step import random_batch
    from occtens.presets import get_preset
    from occtens.tokenizer.scene import SceneTokenizer
    from occtens.train.world_stage import teacher_forced_logits, world_loss
    from occtens.world.model import TENSFormer

    p = get_preset(preset)
    torch.manual_seed(0)
    tok = SceneTokenizer(p.tokenizer).to(device).eval().requires_grad_(False)
    cfg, recipe = p.world, p.world_recipe
    model = TENSFormer(cfg).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    one = random_batch(cfg, recipe.window)
    data = one.map(lambda v: v.repeat(batch, *([1] * (v.dim() - 1))).to(device))

    def step() -> None:
        with _autocast(device, precision):
            loss, _ = world_loss(teacher_forced_logits(model, tok, cfg, data), data, cfg, recipe)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    return step


def train_steps(preset: str, device: torch.device, batches: list[int], steps: int, budget: Budget,
                precision: str | None = None) -> dict[str, list[dict[str, Any]]]:
    """Seconds per step, throughput and peak memory of each stage at each per-GPU batch."""
    from occtens.presets import get_preset

    p = get_preset(preset)
    out: dict[str, list[dict[str, Any]]] = {}
    for stage, make, train_cfg in (("tokenizer", tokenizer_step, p.tokenizer_train), ("world", world_step,
                                                                                      p.world_train)):
        prec = precision or train_cfg.precision
        rows = []
        for b in batches:
            row: dict[str, Any] = {"batch": b, "precision": prec}
            if budget.left() < 20:
                rows.append({**row, "skipped": "time budget spent"})
                continue
            try:
                sec, peak = _timed_steps(make(preset, device, b, prec), device, steps)
                row.update({"seconds_per_step": sec, "peak_memory_gib": peak, "steps_timed": steps})
                if stage == "tokenizer":
                    row["frames_per_s"] = b / sec
                else:
                    row["tokens_per_s"] = b * p.world_recipe.window * p.world.tokens_per_frame / sec
                    row["windows_per_s"] = b / sec
            except torch.cuda.OutOfMemoryError as e:
                row["error"] = f"out of memory: {str(e).splitlines()[0]}"
            except Exception as e:  # noqa: BLE001 - recorded; the next batch still runs
                row["error"] = f"{type(e).__name__}: {e}"
            rows.append(row)
            _empty_cache(device)
        out[stage] = rows
    return out


def projection(preset: str, steps: dict[str, list[dict[str, Any]]], gpus: int = GPUS_OF_THE_RECIPE) -> dict[str, Any]:
    """The recipe's wall time on ``gpus`` GPUs from the measured step at batch (global batch / gpus)."""
    from occtens.presets import get_preset

    p = get_preset(preset)
    out: dict[str, Any] = {"gpus": gpus, "not_included": "label decoding, the DDP all-reduce, validation, checkpoints"}
    for stage, tc in (("tokenizer", p.tokenizer_train), ("world", p.world_train)):
        per_gpu = max(1, tc.batch_size // gpus)
        row = next((r for r in steps.get(stage, []) if r.get("batch") == per_gpu and "seconds_per_step" in r), None)
        entry: dict[str, Any] = {"global_batch": tc.batch_size, "per_gpu_batch": per_gpu, "max_steps": tc.max_steps}
        if row is None:
            entry["hours"] = None
            entry["why"] = f"no measured step at batch {per_gpu}"
        else:
            entry["seconds_per_step"] = row["seconds_per_step"]
            entry["hours"] = tc.max_steps * row["seconds_per_step"] / 3600
        out[stage] = entry
    return out


def summary_text(res: dict[str, Any]) -> str:
    """The short text beside the JSON: what ran, the headline figures, what failed."""
    env = res.get("environment", {})
    lines = [f"occtens GPU check ({res['mode']}, preset {res['preset']}), {res.get('seconds', 0):.0f} s",
             f"device: {env.get('gpu', env.get('device'))}; CPU: {env.get('cpu')} ({env.get('cpu_cores')} cores); "
             f"torch {env.get('torch')} CUDA {env.get('torch_cuda')}"]
    t = res.get("sections", {}).get("cuda_tests", {})
    if "passed" in t:
        lines.append(f"CUDA tests: {t['passed']} passed, {t['failed']} failed, {t['skipped']} skipped"
                     + (f" (failed: {', '.join(t['failures'])})" if t["failures"] else ""))
    for r in res.get("sections", {}).get("latency", []) or []:
        if "total_s" in r:
            extra = "".join(f", {k} {r[k]:.2f}x" for k in ("ntp_ratio", "nocache_ratio") if k in r)
            lines.append(f"latency {r['dtype']} batch {r['batch']}: encode {r['encode_s']:.3f} s, generate "
                         f"{r['generate_s']:.3f} s, decode {r['decode_s']:.3f} s, total {r['total_s']:.3f} s{extra}")
        else:
            lines.append(f"latency {r.get('dtype')} batch {r.get('batch')}: {r.get('error') or r.get('skipped')}")
    for r in res.get("sections", {}).get("latency_compiled", []) or []:
        if "total_s" in r:
            extra = f", {r['speedup_vs_eager']:.2f}x eager" if "speedup_vs_eager" in r else ""
            lines.append(f"latency compiled {r['dtype']} batch {r['batch']}: total {r['total_s']:.3f} s "
                         f"(compile {r['compile_s']:.0f} s){extra}")
        else:
            lines.append(f"latency compiled {r.get('dtype')} batch {r.get('batch')}: "
                         f"{r.get('error') or r.get('skipped')}")
    for stage, rows in (res.get("sections", {}).get("train_steps") or {}).items():
        for r in rows:
            if "seconds_per_step" in r:
                mem = f", peak {r['peak_memory_gib']:.2f} GiB" if r.get("peak_memory_gib") is not None else ""
                lines.append(f"train {stage} batch {r['batch']} ({r.get('precision', '?')}): {r['seconds_per_step']:.3f} s/step{mem}")
            else:
                lines.append(f"train {stage} batch {r['batch']}: {r.get('error') or r.get('skipped')}")
    proj = res.get("sections", {}).get("projection") or {}
    for stage in ("tokenizer", "world"):
        e = proj.get(stage)
        if e and e.get("hours") is not None:
            lines.append(f"projected {stage} recipe on {proj['gpus']} GPUs: {e['hours']:.1f} h "
                         f"({e['max_steps']} steps x {e['seconds_per_step']:.3f} s, {proj['not_included']} not included)")
    for name, err in res.get("errors", {}).items():
        lines.append(f"section {name} failed: {err}")
    return "\n".join(lines) + "\n"


def _write(out_dir: Path, res: dict[str, Any]) -> None:
    """JSON and summary, each written to a temporary name and renamed (a kill leaves the last whole one)."""
    for name, text in (("gpu_check.json", json.dumps(res, indent=2, default=str)), ("summary.txt", summary_text(res))):
        tmp = out_dir / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out_dir / name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.environ.get("OUT") or "gpu_check_out",
                    help="folder for gpu_check.json and summary.txt (default: $OUT, else ./gpu_check_out)")
    ap.add_argument("--dry-run", action="store_true", help="every section on the CPU at the tiny preset")
    ap.add_argument("--budget-s", type=float, default=540.0, help="seconds after which measurements are skipped")
    ap.add_argument("--skip-tests", action="store_true", help="no cuda_tests section")
    args = ap.parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not args.dry_run and not torch.cuda.is_available():
        msg = (f"gpu_check: CUDA is not available to {sys.executable} (torch {torch.__version__}, built for CUDA "
               f"{torch.version.cuda}); run on a GPU machine, or pass --dry-run for the CPU rehearsal")
        _write(out_dir, {"mode": "cuda", "preset": "paper", "error": msg, "environment": environment(torch.device("cpu")),
                         "sections": {}})
        print(msg, file=sys.stderr)
        return 2
    dry = args.dry_run
    device = torch.device("cpu" if dry else "cuda")
    preset = "tiny" if dry else "paper"
    budget = Budget(args.budget_s)
    t0 = time.monotonic()
    res: dict[str, Any] = {"mode": "dry-run (CPU, tiny preset)" if dry else "cuda", "preset": preset,
                           "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "sections": {},
                           "errors": {}}
    res["environment"] = environment(device)
    _write(out_dir, res)
    plan: list[tuple[str, Callable[[], Any]]] = []
    if not args.skip_tests:
        plan.append(("cuda_tests", lambda: cuda_tests(out_dir, budget)))
    batches = [1, 2] if dry else [1, 8]

    def rows_of(name: str) -> list[dict[str, Any]]:
        """The section's row list, in the results already: each row is written as it ends."""
        return res["sections"].setdefault(name, [])

    plan += [
        ("latency", lambda: latency(preset, device, ["fp32", "bf16"], batches, 0 if dry else 1, 1 if dry else 3,
                                    budget, rows=rows_of("latency"), on_row=lambda: _write(out_dir, res))),
        ("train_steps", lambda: train_steps(preset, device, [1, 2] if dry else [1, 2, 4, 8], 1 if dry else 3, budget,
                                            precision="fp32" if dry else None)),
        ("projection", lambda: projection(preset, res["sections"].get("train_steps") or {})),
        ("latency_compiled", lambda: latency_compiled(
            preset, device, ["fp32", "bf16"], [1] if dry else batches, 1 if dry else 3, budget,
            backend="eager" if dry else "inductor", rows=rows_of("latency_compiled"),
            on_row=lambda: _write(out_dir, res), eager=res["sections"].get("latency"))),
    ]
    for name, fn in plan:
        s0 = time.monotonic()
        try:
            res["sections"][name] = fn()
        except Exception as e:  # noqa: BLE001 - one broken section must not lose the others
            res["errors"][name] = f"{type(e).__name__}: {e}"
        res.setdefault("section_seconds", {})[name] = time.monotonic() - s0
        res["seconds"] = time.monotonic() - t0
        _write(out_dir, res)
        print(f"gpu_check: {name} done in {res['section_seconds'][name]:.1f} s", file=sys.stderr)
    print(summary_text(res), end="")
    print(f"gpu_check: wrote {out_dir / 'gpu_check.json'} and {out_dir / 'summary.txt'}", file=sys.stderr)
    return 1 if res["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
