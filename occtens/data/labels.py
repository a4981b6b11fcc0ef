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
  lidar visibility mask), ``final_voxel_state`` (the camera visibility mask) and ``infov`` (inside
  the five cameras' fields of view). The camera mask returned is ``infov & final_voxel_state``,
  the mask Occ3D evaluates Waymo under (``final_voxel_state`` alone also marks voxels outside every
  camera's view). Masks are returned as 0/1 uint8 (any non-zero state counts as visible).

Speed: an npz is a zip of ``.npy`` members and ``np.load`` is lazy, but each key access goes
through several small reads. Here each requested member is decompressed in one call and wrapped
with ``np.frombuffer`` (no copy); unrequested keys (e.g. masks) are never decompressed.

Memory: a 1 MB npz can hold a member that inflates to gigabytes. Before anything is inflated,
the zip's declared size of the member is compared with what the grid can hold, and the ``.npy``
header (shape, dtype) is read and checked against the grid and the declared size; zipfile never
inflates past the declared size. So a label file never takes more memory than its grid's arrays.
"""

from __future__ import annotations

import ast
import functools
import math
import os
import zipfile
import zlib
from dataclasses import dataclass
from typing import Any, Callable, TypeVar

import numpy as np

from occtens.grid import GridSpec

__all__ = ["LabelError", "LabelFrame", "LABEL_KEYS", "CAMERA_FOV_KEYS", "CAMERA_MASK_RULE", "load_labels",
           "read_npz_arrays", "npz_headers", "label_problems", "label_header_problems"]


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
# format -> a field-of-view mask ANDed into the camera mask (Occ3D-Waymo's evaluation mask)
CAMERA_FOV_KEYS: dict[str, str] = {"waymo": "infov"}
# format -> what "the camera mask" is, as reports name it
CAMERA_MASK_RULE: dict[str, str] = {"occ3d": "mask_camera", "waymo": "infov & final_voxel_state"}


def _mask_keys(label_format: str, masks: bool) -> tuple[str, ...]:
    """The npz members one frame needs: semantics, then (with ``masks``) every mask member."""
    sem_key, lidar_key, cam_key = LABEL_KEYS[label_format]
    if not masks:
        return (sem_key,)
    fov = CAMERA_FOV_KEYS.get(label_format)
    return (sem_key, lidar_key, cam_key) + ((fov,) if fov else ())

_SEM_DTYPES = (np.dtype(np.uint8),)
_MASK_DTYPES = (np.dtype(np.uint8), np.dtype(np.bool_))


@functools.lru_cache(maxsize=64)
def _parse_header(text: bytes) -> tuple[np.dtype, tuple[int, ...], bool]:
    """``.npy`` header text -> (dtype, shape, fortran_order); cached: a dataset's headers repeat."""
    header = ast.literal_eval(text.decode("latin1"))
    return np.dtype(header["descr"]), tuple(int(s) for s in header["shape"]), bool(header["fortran_order"])


# a .npy header is ~128 bytes; anything near this is not a label file
_MAX_HEADER = 1 << 16
# the widest dtype a member may have and still get a clear "wrong dtype" message (complex128)
_MAX_ITEMSIZE = 16


def _npy_header(f: Any, where: str, key: str) -> tuple[np.dtype, tuple[int, ...], bool, int]:
    """Read a ``.npy`` header from the open member ``f`` -> (dtype, shape, fortran, header bytes)."""
    prefix = f.read(8)
    if prefix[:6] != b"\x93NUMPY":
        raise LabelError(f"{where}: member {key!r} is not a .npy array (bad magic)")
    major = prefix[6]
    if major not in (1, 2, 3):
        raise LabelError(f"{where}: member {key!r} has unsupported .npy version {major}")
    size_bytes = f.read(2 if major == 1 else 4)
    hlen = int.from_bytes(size_bytes, "little")
    if hlen > _MAX_HEADER:
        raise LabelError(f"{where}: member {key!r} has a {hlen}-byte .npy header (corrupt)")
    text = f.read(hlen)
    try:
        dtype, shape, fortran = _parse_header(bytes(text))
    except Exception as e:  # malformed header text of a corrupt file
        raise LabelError(f"{where}: member {key!r} has a corrupt .npy header ({type(e).__name__})") from None
    if dtype.hasobject:
        raise LabelError(f"{where}: member {key!r} holds Python objects (dtype {dtype}); refusing to unpickle")
    return dtype, shape, fortran, 8 + len(size_bytes) + hlen


T = TypeVar("T")


def _map_members(path: str | os.PathLike, keys: tuple[str, ...] | list[str], grid: GridSpec | None,
                 use: Callable[[zipfile.ZipFile, str, np.dtype, tuple[int, ...], bool, int], T]) -> dict[str, T]:
    """``use(zf, member, dtype, shape, fortran, offset)`` for each key's member, once its
    declared size and its header (read alone: a few KB inflated) are checked. LabelError names the file."""
    where = str(path)
    out: dict[str, T] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            for key in keys:
                member = key + ".npy" if key + ".npy" in names else key
                if member not in names:
                    have = sorted(n[:-4] if n.endswith(".npy") else n for n in names)
                    raise LabelError(f"{where}: missing key {key!r} (keys: {have})")
                declared = zf.getinfo(member).file_size
                if grid is not None and declared > math.prod(grid.shape) * _MAX_ITEMSIZE + _MAX_HEADER:
                    raise LabelError(f"{where}: member {key!r} would inflate to {declared} bytes, more than a "
                                     f"{tuple(grid.shape)} grid holds; refusing to decompress it")
                with zf.open(member) as f:
                    dtype, shape, fortran, offset = _npy_header(f, where, key)
                    if grid is not None:
                        _check_shape(shape, key, grid, where)
                if declared - offset != math.prod(shape) * dtype.itemsize:
                    raise LabelError(f"{where}: member {key!r} is truncated or padded: {declared - offset} "
                                     f"bytes of data for shape {shape} {dtype}")
                out[key] = use(zf, member, dtype, shape, fortran, offset)
    except LabelError:
        raise
    except FileNotFoundError:
        raise LabelError(f"{where}: label file not found") from None
    except IsADirectoryError:
        raise LabelError(f"{where}: is a directory, expected an npz label file") from None
    except zipfile.BadZipFile as e:
        raise LabelError(f"{where}: not a valid npz (zip) archive, truncated or corrupt ({e})") from None
    except (zlib.error, EOFError, OSError, ValueError, NotImplementedError, RuntimeError, OverflowError) as e:
        raise LabelError(f"{where}: corrupt npz archive ({type(e).__name__}: {e})") from None
    return out


def _read_data(zf: zipfile.ZipFile, member: str, dtype: np.dtype, shape: tuple[int, ...], fortran: bool,
               offset: int) -> np.ndarray:
    """The member as an array: inflated in one call (zipfile's fastest path, capped at the declared
    size), then wrapped without a copy."""
    # bytearray: a writable buffer, so callers may modify or torch.from_numpy the result
    data = bytearray(zf.read(member))
    arr = np.frombuffer(data, dtype=dtype, count=math.prod(shape), offset=offset)
    return arr.reshape(shape, order="F" if fortran else "C")


def read_npz_arrays(path: str | os.PathLike, keys: tuple[str, ...] | list[str],
                    grid: GridSpec | None = None) -> dict[str, np.ndarray]:
    """Read only ``keys`` from an npz file; LabelError naming the file on any problem.

    With ``grid`` given, a member whose declared size or header shape does not fit the grid is
    refused before it is decompressed.
    """
    return _map_members(path, keys, grid, _read_data)


def npz_headers(path: str | os.PathLike, keys: tuple[str, ...] | list[str],
                grid: GridSpec | None = None) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
    """(dtype, shape) of ``keys`` from their headers, with the checks of :func:`read_npz_arrays`,
    without decompressing the data (a quick check of a whole split)."""
    return _map_members(path, keys, grid, lambda zf, member, dtype, shape, fortran, offset: (dtype, shape))


def _check_shape(shape: tuple[int, ...], key: str, grid: GridSpec, where: str) -> None:
    if tuple(shape) != tuple(grid.shape):
        raise LabelError(f"{where}: {key!r} has shape {tuple(shape)}, expected {tuple(grid.shape)} ({grid.name})")


def _check_dtype(dtype: np.dtype, key: str, allowed: tuple[np.dtype, ...], where: str) -> None:
    if dtype not in allowed:
        raise LabelError(f"{where}: {key!r} has dtype {dtype}, expected {' or '.join(d.name for d in allowed)}")


def _decode_mask(arr: np.ndarray, key: str, grid: GridSpec, where: str) -> np.ndarray:
    _check_dtype(arr.dtype, key, _MASK_DTYPES, where)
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
    arrays = read_npz_arrays(path, _mask_keys(label_format, masks), grid)

    sem = arrays[sem_key]
    _check_dtype(sem.dtype, sem_key, _SEM_DTYPES, where)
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
        fov = CAMERA_FOV_KEYS.get(label_format)
        if fov is not None:
            frame.mask_camera = frame.mask_camera & _decode_mask(arrays[fov], fov, grid, where)
    return frame


def label_header_problems(path: str | os.PathLike, label_format: str, grid: GridSpec,
                          masks: bool = True) -> list[str]:
    """The problems a label file's sizes and headers show (missing, corrupt, wrong shape or dtype),
    without decompressing its voxels: fast enough to run over a whole split before training."""
    where = str(path)
    sem_key = LABEL_KEYS[label_format][0]
    try:
        heads = npz_headers(path, _mask_keys(label_format, masks), grid)
        for key, (dtype, _) in heads.items():
            _check_dtype(dtype, key, _SEM_DTYPES if key == sem_key else _MASK_DTYPES, where)
    except LabelError as e:
        return [str(e)]
    return []


def label_problems(path: str | os.PathLike, label_format: str, grid: GridSpec, masks: bool = True) -> list[str]:
    """The problems of one label file as messages (empty when it decodes cleanly)."""
    try:
        load_labels(path, label_format, grid, masks=masks)
    except LabelError as e:
        return [str(e)]
    return []
