"""Where a forecast's time goes: torch.profiler tables of encode / generate / decode (prints, saves tables).

The same stages as ``occtens bench latency`` (random weights at a preset's sizes, batch 1,
history -> future frames), one warm-up forecast, then one profiled forecast per dtype. For each
dtype and stage a table of the top operators by self CPU time is written to ``--out``
(``profile_<dtype>_<stage>.txt``), and a short summary (stage seconds, top operators' share) is
printed. Ratios within one run are what to read on a shared machine, not absolute seconds.

    python benchmarks/profile_forecast.py --preset paper --dtypes fp32,bf16 --threads 1 --out /tmp/speed
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from occtens.bench import forecast_setup
from occtens.io import atomic_write_text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--variant", default="tens")
    ap.add_argument("--dtypes", default="fp32,bf16")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rows", type=int, default=25, help="operators per table")
    ap.add_argument("--out", required=True, help="folder for the tables")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for dtype in args.dtypes.split(","):
        setup = forecast_setup(args.preset, args.variant, dtype=dtype)
        with setup.autocast():
            x = setup.inputs
            for _, fn in setup.stages:  # warm-up forecast
                x = fn(x)
            x = setup.inputs
            for name, fn in setup.stages:
                t0 = time.perf_counter()
                with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
                    x = fn(x)
                wall = time.perf_counter() - t0
                ka = prof.key_averages()
                table = ka.table(sort_by="self_cpu_time_total", row_limit=args.rows)
                shapes = prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total",
                                                                            row_limit=args.rows)
                path = out / f"profile_{args.preset}_{dtype}_{name}.txt"
                atomic_write_text(path, f"{args.preset} {args.variant} {dtype} {name}: {wall:.3f} s wall (profiled), "
                                        f"{args.threads} thread(s)\n\n{table}\n\nby input shape:\n\n{shapes}\n")
                total = sum(e.self_cpu_time_total for e in ka)
                top = sorted(ka, key=lambda e: -e.self_cpu_time_total)[:6]
                print(f"{dtype} {name}: {wall:.3f} s; " + ", ".join(
                    f"{e.key} {100 * e.self_cpu_time_total / total:.0f}%" for e in top))
                sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
