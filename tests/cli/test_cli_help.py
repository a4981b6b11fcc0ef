"""Every command's ``--help`` prints (argparse formats help strings with ``%``: a bare "95 % CI" in
one of them made ``occtens eval --help`` crash with a ValueError)."""

from __future__ import annotations

import argparse

import pytest

from occtens.cli import build_parser


def _parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, path + (name,))


def test_every_command_and_subcommand_formats_its_help():
    seen = []
    for path, parser in _parsers(build_parser()):
        text = parser.format_help()  # raises on a bad % in any help string
        assert text.startswith("usage:"), path
        seen.append(" ".join(path))
    # the tree was walked, not just the top level
    assert {"eval", "eval forecast", "eval compare", "synth", "train"} <= set(seen), seen


@pytest.mark.parametrize("argv", [["--help"], ["eval", "--help"], ["eval", "compare", "--help"]])
def test_help_exits_zero(argv, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 0
    assert "usage:" in capsys.readouterr().out
