"""Decoding occupancy label files (contract 2): Occ3D-nuScenes and Occ3D-Waymo npz.

``load_labels(path, label_format, grid) -> LabelFrame`` returns (X, Y, Z) uint8 arrays in the
project's class ids (``grid``'s), or raises :class:`LabelError` whose message names the file and
the problem: missing file, truncated or corrupt archive, missing key, wrong shape, wrong dtype,
class id out of range. Callers never see a traceback from deep inside numpy or zipfile.

Formats:

- ``occ3d``: keys ``semantics`` (classes 0..num_classes-1, free = ``grid.free_index``),
  ``mask_lidar``, ``mask_camera`` (0/1).
- ``waymo`` (Occ3D-Waymo ``*_04.npz``): ``voxel_label`` (raw classes 0..14, free stored as
  ``grid.raw_free_index`` = 23, mapped here to ``grid.free_index``), ``origin_voxel_state`` (the
  lidar visibility mask), ``final_voxel_state`` (the camera visibility mask). Masks are returned as
  0/1 uint8 (any non-zero state counts as visible).

Speed: an npz is a zip of ``.npy`` members and ``np.load`` is lazy, but each key access goes
through several small reads. Here each requested member is decompressed in one call and wrapped
with ``np.frombuffer`` (no copy); unrequested keys (e.g. masks) are never decompressed.
"""

from __future__ import annotations

import ast
import functools
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occtens.grid import GridSpec

__all__ = ["LabelError", "LabelFrame", "LABEL_KEYS", "load_labels", "read_npz_arrays", "label_problems"]


class LabelError(ValueError):
    """A label file that cannot be decoded; the message names the file and the problem."""


@dataclass
class LabelFrame:
    """One frame's labels, (X, Y, Z) uint8 in the grid's class ids; masks 0/1 or None."""

    semantics: np.ndarray
    mask_lidar: np.ndarray | None = None
    mask_camera: np.ndarray | None = None


# format -> (semantics key, lidar mask key, camera mask key)
LABEL_KEYS: dict[str, tuple[str, str, str]] = {
    "occ3d": ("semantics", "mask_lidar", "mask_camera"),
    "waymo": ("voxel_label", "origin_voxel_state", "final_voxel_state"),
}

_MASK_DTYPES = (np.dtype(np.uint8), np.dtype(np.bool_))


@functools.lru_cache(maxsize=64)
def _parse_header(text: bytes) -> tuple[np.dtype, tuple[int, ...], bool]:
    """``.npy`` header text -> (dtype, shape, fortran_order); cached: a dataset's headers repeat."""
    header = ast.literal_eval(text.decode("latin1"))
    return np.dtype(header["descr"]), tuple(int(s) for s in header["shape"]), bool(header["fortran_order"])


def _parse_npy(data: bytes, where: str, key: str) -> np.ndarray:
    """Bytes of one ``.npy`` member -> array, validating the header."""
    if data[:6] != b"\x93NUMPY":
        raise LabelError(f"{where}: member {key!r} is not a .npy array (bad magic)")
    major = data[6]
    if major == 1:
        hlen = int.from_bytes(data[8:10], "little")
        start = 10
    elif major in (2, 3):
        hlen = int.from_bytes(data[8:12], "little")
        start = 12
    else:
        raise LabelError(f"{where}: member {key!r} has unsupported .npy version {major}")
    try:
        dtype, shape, fortran = _parse_header(bytes(data[start : start + hlen]))
    except Exception as e:  # malformed header text of a corrupt file
        raise LabelError(f"{where}: member {key!r} has a corrupt .npy header ({type(e).__name__})") from None
    if dtype.hasobject:
        raise LabelError(f"{where}: member {key!r} holds Python objects (dtype {dtype}); refusing to unpickle")
    count = int(np.prod(shape, dtype=np.int64))
    offset = start + hlen
    if len(data) - offset != count * dtype.itemsize:
        raise LabelError(
            f"{where}: member {key!r} is truncated or padded: {len(data) - offset} bytes of data for shape "
            f"{shape} {dtype}"
        )
    # bytearray: a writable buffer, so callers may modify or torch.from_numpy the result
    arr = np.frombuffer(bytearray(data), dtype=dtype, count=count, offset=offset)
    return arr.reshape(shape, order="F" if fortran else "C")


def read_npz_arrays(path: str | os.PathLike, keys: tuple[str, ...] | list[str]) -> dict[str, np.ndarray]:
    """Read only ``keys`` from an npz file; LabelError naming the file on any problem."""
    path = Path(path)
    where = str(path)
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            for key in keys:
                member = key + ".npy" if key + ".npy" in names else key
                if member not in names:
                    have = sorted(n[:-4] if n.endswith(".npy") else n for n in names)
                    raise LabelError(f"{where}: missing key {key!r} (keys: {have})")
                out[key] = _parse_npy(zf.read(member), where, key)
    except LabelError:
        raise
    except FileNotFoundError:
        raise LabelError(f"{where}: label file not found") from None
    except IsADirectoryError:
        raise LabelError(f"{where}: is a directory, expected an npz label file") from None
    except zipfile.BadZipFile as e:
        raise LabelError(f"{where}: not a valid npz (zip) archive, truncated or corrupt ({e})") from None
    except (zlib.error, EOFError, OSError, ValueError, NotImplementedError, RuntimeError) as e:
        raise LabelError(f"{where}: corrupt npz archive ({type(e).__name__}: {e})") from None
    return out


def _check_shape(arr: np.ndarray, key: str, grid: GridSpec, where: str) -> None:
    if tuple(arr.shape) != tuple(grid.shape):
        raise LabelError(f"{where}: {key!r} has shape {tuple(arr.shape)}, expected {tuple(grid.shape)} ({grid.name})")


def _decode_mask(arr: np.ndarray, key: str, grid: GridSpec, where: str) -> np.ndarray:
    _check_shape(arr, key, grid, where)
    if arr.dtype not in _MASK_DTYPES:
        raise LabelError(f"{where}: {key!r} has dtype {arr.dtype}, expected uint8 or bool")
    if arr.dtype == np.bool_:
        return arr.view(np.uint8)
    if arr.max(initial=0) > 1:
        return (arr != 0).view(np.uint8)
    return arr


def _bad_values_message(values: np.ndarray) -> str:
    bad = np.unique(values)
    shown = ", ".join(str(int(v)) for v in bad[:6]) + (", ..." if len(bad) > 6 else "")
    return shown


def _waymo_lut(grid: GridSpec) -> np.ndarray:
    """raw uint8 value -> project class id, 255 = not a valid raw value."""
    lut = np.full(256, 255, dtype=np.uint8)
    for c in range(grid.num_classes):
        if c != grid.free_index:
            lut[c] = c
    raw_free = grid.raw_free_index if grid.raw_free_index is not None else grid.free_index
    lut[raw_free] = grid.free_index
    return lut


def load_labels(
    path: str | os.PathLike, label_format: str, grid: GridSpec, *, masks: bool = True
) -> LabelFrame:
    """Decode one label file. ``masks=False`` skips the mask members entirely (faster)."""
    where = str(path)
    if label_format not in LABEL_KEYS:
        raise LabelError(f"{where}: unknown label format {label_format!r}; known: {sorted(LABEL_KEYS)}")
    sem_key, lidar_key, cam_key = LABEL_KEYS[label_format]
    keys = (sem_key, lidar_key, cam_key) if masks else (sem_key,)
    arrays = read_npz_arrays(path, keys)

    sem = arrays[sem_key]
    _check_shape(sem, sem_key, grid, where)
    if sem.dtype != np.uint8:
        raise LabelError(f"{where}: {sem_key!r} has dtype {sem.dtype}, expected uint8")
    if label_format == "waymo":
        mapped = _waymo_lut(grid)[sem]
        if mapped.max(initial=0) == 255:
            bad = sem[mapped == 255]
            raise LabelError(
                f"{where}: {sem_key!r} has class id(s) {_bad_values_message(bad)} out of range "
                f"(valid: 0..{grid.num_classes - 2} and free={grid.raw_free_index}; {bad.size} voxels)"
            )
        sem = mapped
    else:
        if int(sem.max(initial=0)) >= grid.num_classes:
            bad = sem[sem >= grid.num_classes]
            raise LabelError(
                f"{where}: {sem_key!r} has class id(s) {_bad_values_message(bad)} out of range "
                f"0..{grid.num_classes - 1} ({bad.size} voxels)"
            )
    frame = LabelFrame(semantics=sem)
    if masks:
        frame.mask_lidar = _decode_mask(arrays[lidar_key], lidar_key, grid, where)
        frame.mask_camera = _decode_mask(arrays[cam_key], cam_key, grid, where)
    return frame


def label_problems(path: str | os.PathLike, label_format: str, grid: GridSpec, masks: bool = True) -> list[str]:
    """The problems of one label file as messages (empty when it decodes cleanly)."""
    try:
        load_labels(path, label_format, grid, masks=masks)
    except LabelError as e:
        return [str(e)]
    return []
