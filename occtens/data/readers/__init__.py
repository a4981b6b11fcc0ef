"""Converters from dataset layouts to the project's scene index (occtens.data.index).

- :func:`read_occ3d` – Occ3D-nuScenes release layout (and the synthetic world's copy of it);
- :func:`read_occworld_pkl` – OccWorld/VAD info pickles (dict-of-scenes and flat-list variants);
- :func:`read_waymo` – Occ3D-Waymo label folders with a pose source.

Each takes ``problems=list`` to collect layout problems instead of raising (``check-data``).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from occtens.data.readers.occ3d import read_occ3d
    from occtens.data.readers.occworld import read_occworld_pkl
    from occtens.data.readers.waymo import read_waymo

# public name -> its module, imported on first use (importing one module of the package loads no other)
_EXPORTS = {
    "read_occ3d": "occtens.data.readers.occ3d",
    "read_occworld_pkl": "occtens.data.readers.occworld",
    "read_waymo": "occtens.data.readers.waymo",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
