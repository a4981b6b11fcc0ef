"""A restricted unpickler for dataset info files: numpy arrays and builtin containers only.

Why: ``pickle.load`` executes whatever callable a file names, so loading a downloaded info
pickle (OccWorld/VAD ``nuscenes_infos_*.pkl``, Occ3D-Waymo infos) with the stock unpickler runs
arbitrary code. Those files only ever need numpy's array/dtype/scalar reconstruction and plain
containers, so :class:`SafeUnpickler` resolves exactly that set of globals and refuses every
other one with :class:`UnsafePickleError` naming the file and the global. Dicts, lists, tuples,
strings, numbers, bytes, ``None`` and booleans need no globals at all.

Use :func:`load_pickle` (path) or :func:`loads_pickle` (bytes); never ``pickle.load`` a user file.
"""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path
from typing import Any

__all__ = ["ALLOWED_GLOBALS", "SafeUnpickler", "UnsafePickleError", "load_pickle", "loads_pickle"]

# numpy moved its internals from numpy.core to numpy._core in 2.0; pickles written by either
# name the module they were written with, so both spellings are allowed.
_NUMPY_CORE = ("numpy.core", "numpy._core")

ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    [(f"{core}.multiarray", "_reconstruct") for core in _NUMPY_CORE]
    + [(f"{core}.multiarray", "scalar") for core in _NUMPY_CORE]
    + [(f"{core}.numeric", "_frombuffer") for core in _NUMPY_CORE]  # protocol-5 arrays
    + [
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        # protocol <= 2 pickles of bytes go through codecs.encode(str, 'latin1')
        ("_codecs", "encode"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "list"),
        ("builtins", "dict"),
        ("builtins", "tuple"),
        ("builtins", "bytearray"),
        ("builtins", "bytes"),
        ("builtins", "complex"),
        ("builtins", "slice"),
        ("builtins", "range"),
        ("collections", "OrderedDict"),
        ("__builtin__", "set"),  # python-2 era names
        ("__builtin__", "frozenset"),
    ]
)


class UnsafePickleError(ValueError):
    """A pickle that names a global outside :data:`ALLOWED_GLOBALS`, or one that cannot be read."""


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose ``find_class`` resolves only :data:`ALLOWED_GLOBALS`."""

    def __init__(self, file: Any, where: str = "<pickle>", **kwargs: Any) -> None:
        super().__init__(file, **kwargs)
        self.where = where

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in ALLOWED_GLOBALS:
            raise UnsafePickleError(
                f"{self.where}: refusing to unpickle global {module}.{name} "
                "(only numpy arrays/dtypes/scalars and builtin containers are allowed)"
            )
        if module in ("numpy.core.multiarray", "numpy.core.numeric") or module.startswith("numpy._core"):
            # resolve through whichever spelling this numpy provides, without the
            # DeprecationWarning that importing numpy.core raises on numpy >= 2
            import numpy as np

            core = getattr(np, "_core", None) or np.core  # type: ignore[attr-defined]
            sub = getattr(core, module.rsplit(".", 1)[1])
            return getattr(sub, name)
        if module == "__builtin__":
            module = "builtins"
        return super().find_class(module, name)


def loads_pickle(data: bytes, where: str = "<bytes>") -> Any:
    """Unpickle ``data`` with :class:`SafeUnpickler`; errors name ``where``."""
    try:
        return SafeUnpickler(io.BytesIO(data), where=where, encoding="latin1").load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError) as e:
        raise UnsafePickleError(f"{where}: not a readable pickle ({type(e).__name__}: {e})") from None


def load_pickle(path: str | os.PathLike) -> Any:
    """Read a pickle file through :class:`SafeUnpickler` (``encoding='latin1'`` for py2-era numpy)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: pickle file not found") from None
    except OSError as e:
        raise UnsafePickleError(f"{path}: cannot read ({e})") from None
    return loads_pickle(data, where=str(path))
