"""Every command README.md, benchmarks/README.md and docs/ show is one the code accepts, so a renamed flag fails here.

Each line of a ```bash block (continuations joined, comments dropped) is checked by what it runs:

- ``occtens ARGS``: parsed by the real ``occtens`` parser (abbreviations off, so a shortened
  flag does not pass for a renamed one) down to a subcommand that runs something;
- ``torchrun ... -m occtens.cli ARGS``: torchrun's own parser for its flags, then the above;
- ``bash scripts/X.sh ARGS``: the script exists; ``demo.sh``'s ARGS parse as ``occtens demo``'s
  (it hands them on), ``test.sh``'s go to pytest;
- ``python FILE``: the file exists.

Any other line fails unless :data:`ALLOWED` names it with a reason. ``a|b|c`` in a word means each
alternative (every one is checked); a bare ``...`` after the subcommand stands for the options of
the previous line with the same subcommand (``occtens forecast ... --trajectory turn.json``).
Inline code spans in the prose that start with ``occtens`` are fragments (``occtens eval forecast
--predictor P``), so for them every ``--flag`` must exist on the subcommand, and a flag with
choices must offer each value shown (an upper-case value is a placeholder, as in ``--variant V``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import re
import shlex
from pathlib import Path

import pytest

from occtens.cli import build_parser

REPO = Path(__file__).resolve().parents[2]
DOCS = [REPO / "README.md", REPO / "benchmarks" / "README.md", *sorted((REPO / "docs").glob("*.md"))]

# (file name, line prefix) -> why the line is not checked here
ALLOWED: dict[tuple[str, str], str] = {
    ("datasets.md", "ls "): "shows the expected files of a downloaded dataset, which no test has",
    ("datasets.md", "tar "): "unpacks the downloaded release, which no test has",
    ("training.md", "tensorboard "): "TensorBoard is an optional viewer, not a dependency",
}


def shell_lines(text: str) -> list[tuple[int, str]]:
    """(line number, command) of every ```bash block line, continuations joined, blank lines dropped."""
    out: list[tuple[int, str]] = []
    for m in re.finditer(r"^```bash\n(.*?)^```", text, re.S | re.M):
        first = text.count("\n", 0, m.start(1)) + 1
        pending, start = "", 0
        for k, raw in enumerate(m.group(1).splitlines()):
            if not pending:
                start = first + k
            line = raw.rstrip()
            if line.endswith("\\"):
                pending += line[:-1] + " "
                continue
            cmd = (pending + line).strip()
            pending = ""
            if cmd and not cmd.startswith("#"):
                out.append((start, cmd))
    return out


def inline_commands(text: str) -> list[tuple[int, str]]:
    """(line number, span) of inline code spans in the prose that start with ``occtens ``."""
    prose = re.sub(r"^```.*?^```", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.S | re.M)
    return [(prose.count("\n", 0, m.start()) + 1, m.group(1).replace("\n", " "))
            for m in re.finditer(r"`(occtens [^`]+)`", prose)]


def _sub_action(p: argparse.ArgumentParser) -> argparse._SubParsersAction | None:
    return next((a for a in p._actions if isinstance(a, argparse._SubParsersAction)), None)


def _strict(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The parser and every subparser with abbreviations off: ``--max-min`` is not ``--max-minutes``."""
    p.allow_abbrev = False
    sub = _sub_action(p)
    for child in (sub.choices.values() if sub else ()):
        _strict(child)
    return p


PARSER = _strict(build_parser())


def command_path(words: list[str]) -> tuple[list[str], argparse.ArgumentParser]:
    """The subcommand words at the start of ``words`` and the parser they lead to."""
    p, path = PARSER, []
    for w in words:
        sub = _sub_action(p)
        if sub is None or w not in sub.choices:
            break
        p, path = sub.choices[w], path + [w]
    return path, p


def alternatives(words: list[str]) -> list[list[str]]:
    """Every combination of the ``a|b|c`` words (a word with ``=`` is a value and kept whole)."""
    options = [w.split("|") if "|" in w and "=" not in w and all(w.split("|")) else [w] for w in words]
    return [list(c) for c in itertools.product(*options)]


def parse_occtens(args: list[str], where: str) -> argparse.Namespace:
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            ns = PARSER.parse_args(args)
    except SystemExit:
        pytest.fail(f"{where}: `occtens {shlex.join(args)}` does not parse: {err.getvalue().strip()}")
    assert getattr(ns, "func", None) is not None, f"{where}: `occtens {shlex.join(args)}` names no command that runs"
    return ns


def check_shell_line(cmd: str, where: str, previous: dict[tuple[str, ...], list[str]]) -> None:
    """One shell line of a doc, by what it runs (module docstring)."""
    words = shlex.split(cmd, comments=True)
    if words[0] == "torchrun":
        from torch.distributed.run import get_args_parser

        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err):
                ns = get_args_parser().parse_args(words[1:])
        except SystemExit:
            pytest.fail(f"{where}: torchrun's flags do not parse: {err.getvalue().strip()}")
        assert ns.module and ns.training_script == "occtens.cli", f"{where}: torchrun should run -m occtens.cli"
        words = ["occtens", *ns.training_script_args]
    if words[0] == "bash":
        script = REPO / words[1]
        assert script.is_file(), f"{where}: {words[1]} does not exist"
        if script.name == "demo.sh":
            parse_occtens(["demo", *words[2:]], where)
        return
    if words[0] == "python":
        assert (REPO / words[1]).is_file(), f"{where}: {words[1]} does not exist"
        return
    assert words[0] == "occtens", f"{where}: `{cmd}` is not a command this test knows (add it to ALLOWED with a reason)"
    for args in alternatives(words[1:]):
        path, _ = command_path(args)
        rest = args[len(path):]
        if rest[:1] == ["..."]:
            assert tuple(path) in previous, f"{where}: `...` but no earlier `occtens {' '.join(path)}` line"
            rest = previous[tuple(path)] + rest[1:]
        parse_occtens(path + rest, where)
        previous[tuple(path)] = rest


def check_fragment(span: str, where: str) -> None:
    """An inline ``occtens ...`` span: its flags exist, and flags with choices offer the values shown."""
    words = shlex.split(span.replace("[", " ").replace("]", " "))[1:]
    for args in alternatives(words):
        path, p = command_path(args)
        assert path, f"{where}: `{span}` names no occtens subcommand"
        flags = {o: a for a in p._actions for o in a.option_strings}
        value_of_previous = False
        for i, w in enumerate(args[len(path):], len(path)):
            if value_of_previous or not w.startswith("--"):  # e.g. --synth-args "--seed 0": a value, not a flag
                value_of_previous = False
                continue
            name = w.split("=", 1)[0]
            value_of_previous = "=" not in w and name in flags and flags[name].nargs != 0
            assert name in flags, f"{where}: `{span}`: occtens {' '.join(path)} has no flag {name}"
            value = w.split("=", 1)[1] if "=" in w else (args[i + 1] if i + 1 < len(args) else None)
            choices = flags[name].choices
            placeholder = value is None or value.startswith("-") or value.isupper()  # --variant V
            if choices is not None and not placeholder:
                assert value in choices, f"{where}: `{span}`: {name} {value} is not one of {sorted(choices)}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_shell_command_parses(doc):
    previous: dict[tuple[str, ...], list[str]] = {}
    lines = shell_lines(doc.read_text())
    checked = 0
    for lineno, cmd in lines:
        if any(doc.name == f and cmd.startswith(prefix) for f, prefix in ALLOWED):
            continue
        check_shell_line(cmd, f"{doc.name}:{lineno}", previous)
        checked += 1
    if doc == REPO / "README.md":
        assert checked >= 19, f"README.md: only {checked} shell commands found; did the block syntax change?"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_inline_command_has_real_flags(doc):
    for lineno, span in inline_commands(doc.read_text()):
        check_fragment(span, f"{doc.name}:{lineno}")


def test_a_renamed_flag_fails():
    """The checks themselves catch what they are for (a test that cannot fail asserts nothing)."""
    previous: dict[tuple[str, ...], list[str]] = {}
    check_shell_line("occtens eval forecast --data i.json --predictor copy-last --out f.json", "ok", previous)
    for bad in ("occtens eval forecast --data i.json --predictor copy-last --output f.json",  # renamed
                "occtens eval forecast --data i.json --predictor copy-last --ou f.json",  # abbreviated
                "occtens eval --data i.json",  # a group, not a command
                "torchrun --nproc-per-nodes 8 -m occtens.cli eval forecast --data i --predictor p --out f.json",
                "occtens train tokenizer|wrld --data i.json --out r"):  # one alternative wrong
        with pytest.raises(pytest.fail.Exception):
            check_shell_line(bad, "bad", previous)
    with pytest.raises(AssertionError, match="has no flag --variants"):
        check_fragment("occtens bench latency --variants ntp", "bad")
    with pytest.raises(AssertionError, match="--preset papr is not one of"):
        check_fragment("occtens bench latency --preset paper|papr", "bad")
    with pytest.raises(AssertionError, match="not a command this test knows"):
        check_shell_line("wget https://example.org/data.zip", "bad", previous)
    assert shell_lines("```bash\nocctens a \\\n  --b c  # note\n# comment\n```\n") == [(2, "occtens a    --b c  # note")]
