"""Converters from dataset layouts to the project's scene index (occtens.data.index).

- :func:`read_occ3d` – Occ3D-nuScenes release layout (and the synthetic world's copy of it);
- :func:`read_occworld_pkl` – OccWorld/VAD info pickles (dict-of-scenes and flat-list variants);
- :func:`read_waymo` – Occ3D-Waymo label folders with a pose source.

Each takes ``problems=list`` to collect layout problems instead of raising (``check-data``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from occtens.lazy import lazy_exports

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


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
