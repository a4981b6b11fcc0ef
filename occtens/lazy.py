"""Lazy package exports: a package names its public objects and the modules that define them, and
a module is imported only when one of its names is first used.

Why: importing one module of a package (``occtens.world.model`` for a test, the shipped-weights
loader for a user) must not load the whole package, and the package ``__init__`` files would
otherwise each carry the same ``__getattr__`` / ``__dir__`` pair (PEP 562).
"""

from __future__ import annotations

import importlib
import sys
from typing import Any, Callable

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package`` (its ``__name__``): ``exports`` maps a public name
    to the module that defines it; the first access imports that module and caches the object in
    the package's namespace, so later accesses are plain attribute reads."""
    namespace = sys.modules[package].__dict__

    def __getattr__(name: str) -> Any:
        if name in exports:
            value = getattr(importlib.import_module(exports[name]), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
