"""``occtens bench ...``: the benchmarks whose figures the README and docs/ quote, as commands.

- ``occtens bench latency`` (:mod:`occtens.bench.latency`): one forecast's encode / generate / decode
  seconds and GFLOP, against NTP and the loop without KV caches;
- ``occtens bench suite`` (:mod:`occtens.bench.suite`): every latency figure in one run (one
  ``bench latency`` subprocess each), JSONs and a Markdown summary;
- ``occtens bench ceiling`` (:mod:`occtens.bench.ceiling`): a baseline's forecast against the same
  forecast through a scene tokenizer (what the tokenizer alone costs a world model).

The scripts in ``benchmarks/`` time the rest (loader, renderer, training steps, ...) with the same
timer (:func:`occtens.eval.latency.time_stages`) and the helpers here (:mod:`occtens.bench.fixtures`,
:mod:`occtens.bench.ops`, :mod:`occtens.bench.train_step`, :mod:`occtens.bench.loader`).

The latency API (``forecast_setup``, ``forecast_latency``, ``count_gflop``, ...) is importable from
here too (``from occtens.bench import forecast_setup``), loaded on first use, so importing a helper
module such as :mod:`occtens.bench.fixtures` does not import the world model.
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any

__all__ = ["register"]

# the subcommands, in the order of `occtens bench --help`; each module has add_parser(subparsers)
_COMMANDS = ("occtens.bench.latency", "occtens.bench.suite", "occtens.bench.ceiling")
_LATENCY_NAMES = {"ForecastSetup", "forecast_setup", "forecast_latency", "count_gflop", "attention_gflop",
                  "cmd_latency", "_world"}


def register(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("bench", help="benchmarks that print figures (latency, latency suite, tokenizer ceiling)")
    bsub = b.add_subparsers(dest="bench_command", metavar="BENCH")
    b.set_defaults(func=lambda args: (b.print_help(), 2)[1])
    for mod in _COMMANDS:
        importlib.import_module(mod).add_parser(bsub)


def __getattr__(name: str) -> Any:
    """``from occtens.bench import forecast_setup``: the latency module's names, imported when asked for."""
    if name in _LATENCY_NAMES:
        return getattr(importlib.import_module("occtens.bench.latency"), name)
    raise AttributeError(f"module 'occtens.bench' has no attribute {name!r}")
