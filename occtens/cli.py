"""The ``occtens`` command. Each subcommand is a thin layer over the Python API.

Every area of the package contributes its subcommands through a ``register(subparsers)``
function in its own ``cli`` module, so this file only lists the areas.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# areas in the order their commands appear in --help
_AREAS = (
    "occtens.data.cli",  # index, check-data
    "occtens.data.synthetic.cli",  # synth
    "occtens.viz.cli",  # render
    "occtens.tokenizer.cli",  # tokenize
    "occtens.train.cli",  # train ...
    "occtens.world.cli",  # forecast
    "occtens.eval.cli",  # eval ...
    "occtens.demo",  # demo
)


class CLIError(Exception):
    """An error to report to the user as one line, without a traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="occtens", description=__doc__.splitlines()[0])
    from occtens import __version__

    parser.add_argument("--version", action="version", version=f"occtens {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _AREAS:
        importlib.import_module(mod).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except (CLIError, FileNotFoundError, ValueError, KeyError) as e:
        # user-facing errors: the readers and configs raise these with the file and the problem
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"occtens {args.command}: error: {msg}", file=sys.stderr)
        return 1
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    # `python -m occtens.cli`: call the imported module's main so that CLIError raised by the
    # areas (which import occtens.cli) is the class main() catches, not __main__.CLIError
    from occtens.cli import main as _main

    sys.exit(_main())
