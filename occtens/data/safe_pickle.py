"""A restricted unpickler for dataset info files: numpy arrays and plain data only.

Why: ``pickle.load`` executes whatever callable a file names, so loading a downloaded info
pickle (OccWorld/VAD ``nuscenes_infos_*.pkl``, Occ3D-Waymo infos) with the stock unpickler runs
arbitrary code. Those files only ever need numpy's array/dtype/scalar reconstruction, so
:class:`SafeUnpickler` resolves exactly that set of globals (:data:`ALLOWED_GLOBALS`) and refuses
every other one with :class:`UnsafePickleError` naming the file and the global. Dicts, lists,
tuples, sets (protocol >= 4), strings, numbers, bytes, ``None`` and booleans are opcodes, not
globals, and take at most the memory their bytes in the file describe.

Memory: a tiny pickle must not take gigabytes. Nothing allowed here builds an object whose size
is a number in the file rather than data in the file, except numpy's ``_reconstruct`` (the empty
array that ``__setstate__`` then fills; numpy always writes shape ``(0,)``), which is capped at
:data:`MAX_RECONSTRUCT_BYTES`. So builtins such as ``bytearray``, ``bytes``, ``range`` and
``set`` (``set(range(10**11))``) are not allowed.

Use :func:`load_pickle` (path) or :func:`loads_pickle` (bytes); never ``pickle.load`` a user file.
"""

from __future__ import annotations

import io
import math
import os
import pickle
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = ["ALLOWED_GLOBALS", "MAX_RECONSTRUCT_BYTES", "SafeUnpickler", "UnsafePickleError", "load_pickle",
           "loads_pickle"]

# numpy moved its internals from numpy.core to numpy._core in 2.0; pickles written by either
# name the module they were written with, so both spellings are allowed.
_NUMPY_CORE = ("numpy.core", "numpy._core")

# the real info pickles need _reconstruct / ndarray / dtype (the fixture nuscenes_mini_infos_val.pkl
# names exactly these); numpy scalars (np.float64 values) need ``scalar``, protocol-5 arrays
# ``_frombuffer``, and protocol <= 2 pickles of bytes (mmcv writes protocol 2) ``_codecs.encode``
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    [(f"{core}.multiarray", "_reconstruct") for core in _NUMPY_CORE]
    + [(f"{core}.multiarray", "scalar") for core in _NUMPY_CORE]
    + [(f"{core}.numeric", "_frombuffer") for core in _NUMPY_CORE]
    + [("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode")]
)

# numpy pickles an array as _reconstruct(ndarray, (0,), b"b") + __setstate__(data); a larger shape
# would allocate memory that no byte of the file accounts for
MAX_RECONSTRUCT_BYTES = 1 << 20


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
                "(only numpy arrays/dtypes/scalars are allowed)"
            )
        if module == "_codecs":
            return self._latin1_encode
        if module == "numpy":
            return getattr(np, name)
        # resolve through whichever spelling this numpy provides, without the DeprecationWarning
        # that importing numpy.core raises on numpy >= 2
        core = getattr(np, "_core", None) or np.core  # type: ignore[attr-defined]
        found = getattr(getattr(core, module.rsplit(".", 1)[1]), name)
        return self._capped_reconstruct(found) if name == "_reconstruct" else found

    def _latin1_encode(self, text: str, encoding: str = "utf-8") -> bytes:
        """``_codecs.encode`` as protocol-2 pickles of bytes use it: latin1 only (no other codec runs)."""
        if encoding.replace("-", "").lower() != "latin1" or not isinstance(text, str):
            raise UnsafePickleError(f"{self.where}: refusing _codecs.encode with encoding {encoding!r}")
        return text.encode("latin1")

    def _capped_reconstruct(self, reconstruct: Callable[..., Any]) -> Callable[..., Any]:
        def capped(subtype: Any, shape: Any, dtype: Any) -> Any:
            dims = (shape,) if isinstance(shape, int) else tuple(shape)
            nbytes = math.prod(int(d) for d in dims) * max(np.dtype(dtype).itemsize, 1)
            if subtype is not np.ndarray or nbytes > MAX_RECONSTRUCT_BYTES:
                raise UnsafePickleError(
                    f"{self.where}: refusing numpy _reconstruct of {getattr(subtype, '__name__', subtype)} with "
                    f"shape {dims} (numpy writes an empty array here; this one would allocate memory)")
            return reconstruct(subtype, shape, dtype)

        return capped


def loads_pickle(data: bytes, where: str = "<bytes>") -> Any:
    """Unpickle ``data`` with :class:`SafeUnpickler`; errors name ``where``."""
    try:
        return SafeUnpickler(io.BytesIO(data), where=where, encoding="latin1").load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            OverflowError, MemoryError, RecursionError) as e:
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
