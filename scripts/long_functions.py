"""List every function or method in a package that is longer than N lines.

Usage::

    python scripts/long_functions.py occtens --max-lines 60

A function's length is counted from its ``def`` line (decorators excluded)
to its last line, so the docstring and any nested functions count too.
Nested functions are also listed on their own.  Output is one line per
function, ``LINES path:LINE qualified.name``, longest first; the exit
status is always 0, so the script can be used to report without failing.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path


def _walk_functions(tree: ast.AST, prefix: str = ""):
    """Yield ``(qualname, node)`` for each function, keeping class/def nesting in the name."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            name = f"{prefix}{node.name}"
            yield name, node
            yield from _walk_functions(node, name + ".")
        elif isinstance(node, ast.ClassDef):
            yield from _walk_functions(node, f"{prefix}{node.name}.")
        else:
            yield from _walk_functions(node, prefix)


def long_functions(root: Path, max_lines: int) -> list[tuple[int, str, int, str]]:
    """Return ``(lines, path, lineno, qualname)`` for functions over ``max_lines``."""
    paths = [root] if root.is_file() else sorted(root.rglob("*.py"))
    found = []
    for path in paths:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for name, node in _walk_functions(tree):
            lines = node.end_lineno - node.lineno + 1
            if lines > max_lines:
                found.append((lines, str(path), node.lineno, name))
    found.sort(key=lambda row: (-row[0], row[1], row[2]))
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("package", type=Path, help="package directory or .py file")
    parser.add_argument("--max-lines", type=int, default=60,
                        help="list functions longer than this (default 60)")
    args = parser.parse_args(argv)
    rows = long_functions(args.package, args.max_lines)
    for lines, path, lineno, name in rows:
        print(f"{lines:5d} {path}:{lineno} {name}")
    print(f"{len(rows)} function(s) over {args.max_lines} lines", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
