"""Tokenizer reconstruction evaluation (``occtens eval recon``); filled in by the tokenizer work."""

from __future__ import annotations

import argparse


def register(evalsub: argparse._SubParsersAction) -> None:
    """Add ``eval recon`` to the ``eval`` subcommand group."""
