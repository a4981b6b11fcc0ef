"""Converters from dataset layouts to the project's scene index (occtens.data.index).

- :func:`read_occ3d` – Occ3D-nuScenes release layout (and the synthetic world's copy of it);
- :func:`read_occworld_pkl` – OccWorld/VAD info pickles (dict-of-scenes and flat-list variants);
- :func:`read_waymo` – Occ3D-Waymo label folders with a pose source.

Each takes ``problems=list`` to collect layout problems instead of raising (``check-data``).
"""

from occtens.data.readers.occ3d import read_occ3d
from occtens.data.readers.occworld import read_occworld_pkl
from occtens.data.readers.waymo import read_waymo

__all__ = ["read_occ3d", "read_occworld_pkl", "read_waymo"]
