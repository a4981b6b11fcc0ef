"""The ``occtens`` command. Each subcommand is a thin layer over the Python API.

Every area of the package contributes its subcommands through a ``register(subparsers)``
function in its own ``cli`` module, so this file only lists the areas.

Errors a user can cause (bad files, bad arguments, a read-only or full disk, too little memory)
are printed as one line naming the file and the problem, with exit status 1; the readers raise
ValueError subclasses with that line. Any other exception is a bug and keeps its traceback.
``--debug`` (or ``OCCTENS_DEBUG=1``) shows the traceback of the one-line errors too.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from typing import Any, Callable

# areas in the order their commands appear in --help
_AREAS = (
    "occtens.data.cli",  # index, check-data
    "occtens.data.synthetic.cli",  # synth
    "occtens.viz.cli",  # render
    "occtens.tokenizer.cli",  # tokenize
    "occtens.train.cli",  # train ...
    "occtens.world.cli",  # forecast
    "occtens.eval.cli",  # eval ...
    "occtens.bench",  # bench latency
    "occtens.demo",  # demo
    "occtens.shipped",  # export-weights
)


class CLIError(Exception):
    """An error to report to the user as one line, without a traceback."""


def _bounded(kind: type, low: float, strict: bool) -> Callable[[str], Any]:
    """argparse ``type=``: a finite ``kind`` (int or float) >= ``low`` (> ``low`` when ``strict``)."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if not math.isfinite(value) or (value <= low if strict else value < low):
            raise argparse.ArgumentTypeError(f"{value} must be {'>' if strict else '>='} {low:g}")
        return value

    return parse


def int_at_least(low: int) -> Callable[[str], int]:
    """argparse ``type=``: an integer >= ``low`` (``--workers -4`` is refused, not clamped)."""
    return _bounded(int, low, strict=False)


def float_above(low: float) -> Callable[[str], float]:
    """argparse ``type=``: a finite float > ``low``."""
    return _bounded(float, low, strict=True)


def float_between(low: float, high: float, unit: str = "") -> Callable[[str], float]:
    """argparse ``type=``: a finite float within [``low``, ``high``] (``inf``, ``nan`` and 1e-300 are
    refused at the command line, not met later as empty figures or an internal message)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise argparse.ArgumentTypeError(f"{value:g} must be a finite number within [{low:g}, {high:g}]{unit}")
        return value

    return parse


def _error_line(e: BaseException) -> str:
    """The one line printed for a user-facing error."""
    if isinstance(e, KeyError) and e.args:
        return str(e.args[0])
    if isinstance(e, MemoryError):
        return "out of memory (an input is larger than this machine can hold; try fewer workers or a smaller batch)"
    if isinstance(e, OSError) and e.strerror:  # raised by the OS: read-only folder, full disk, permissions
        return f"{e.filename if e.filename is not None else 'file system'}: {e.strerror}"
    return str(e)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="occtens", description=__doc__.splitlines()[0])
    from occtens import __version__

    parser.add_argument("--version", action="version", version=f"occtens {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the traceback of every error (or OCCTENS_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _AREAS:
        importlib.import_module(mod).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # the command as typed, for run records
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    debug = args.debug or os.environ.get("OCCTENS_DEBUG", "") == "1"
    try:
        rc = args.func(args)
    except (CLIError, FileNotFoundError, ValueError, KeyError, OSError, MemoryError) as e:
        if debug:
            raise
        # user-facing errors: the readers and configs raise these with the file and the problem
        from occtens.io import printable

        # one line, whatever names from data the message holds (control characters escaped)
        print(f"occtens {args.command}: error: {printable(_error_line(e))}", file=sys.stderr)
        return 1
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    # `python -m occtens.cli`: call the imported module's main so that CLIError raised by the
    # areas (which import occtens.cli) is the class main() catches, not __main__.CLIError
    from occtens.cli import main as _main

    sys.exit(_main())
