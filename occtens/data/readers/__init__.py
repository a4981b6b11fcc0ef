"""Converters from dataset layouts to the project's scene index (occtens.data.index).

- :func:`read_occ3d` – Occ3D-nuScenes release layout (and the synthetic world's copy of it);
- :func:`read_occworld_pkl` – OccWorld/VAD info pickles (dict-of-scenes and flat-list variants);
- :func:`read_waymo` – Occ3D-Waymo label folders with a pose source.
"""

from occtens.data.readers.occ3d import read_occ3d

__all__ = ["read_occ3d"]
