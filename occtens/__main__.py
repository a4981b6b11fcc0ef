"""``python -m occtens ...``: the same command line as the ``occtens`` script."""

from occtens.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
