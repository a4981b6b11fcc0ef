"""``occtens demo``: the whole pipeline end to end on the built-in synthetic world.

It grows as the stages land: synthesize -> index -> check -> render -> train -> evaluate.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the pipeline end to end on a synthetic driving world")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    raise NotImplementedError("demo lands with the data layer")
