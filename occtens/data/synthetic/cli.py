"""Command-line subcommands of this area (registered by occtens.cli)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add this area's subcommands to the ``occtens`` parser."""
