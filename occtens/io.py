"""Crash-safe file writing, and the checks every file name built from data or user input passes.

A reader never sees a half-written file: either the old content or the new one. Every file the
project writes that a later step trusts (indexes, label files, checkpoints, metric JSON) goes
through the ``atomic_*`` helpers.

Names that come from data (scene names, tokens, label paths in an index) go through
:func:`safe_component` (one file name, never a path) or :func:`safe_relpath` (a path that stays
inside its root), so a crafted index cannot make a command write or read outside the folders the
user gave. Outputs go through :func:`check_output` / :func:`prepare_output_folder` before any long
work starts, so a command never replaces one of its own inputs and a read-only folder is found
at once, not after an hour of evaluation.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = [
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_save_npz",
    "read_json",
    "fsync_dir",
    "UnsafePathError",
    "OutputError",
    "ALLOW_OUTSIDE_ROOT_ENV",
    "is_safe_component",
    "name_escapes",
    "safe_component",
    "escapes_root",
    "safe_relpath",
    "check_output",
    "prepare_output_folder",
]

# characters kept in a file name built from data; everything else becomes "_"
_UNSAFE_CHARS = re.compile(r"[^A-Za-z0-9._-]")
_MAX_NAME = 200  # bytes: under every file system's 255 with room for a suffix
# set to 1 to let an index name label files outside its root (absolute or ../ paths)
ALLOW_OUTSIDE_ROOT_ENV = "OCCTENS_ALLOW_OUTSIDE_ROOT"


class UnsafePathError(ValueError):
    """A file name or path built from data that would leave the folder it belongs to."""


class OutputError(ValueError):
    """An output location that is one of the command's inputs, not writable, or not empty."""


def is_safe_component(name: str) -> bool:
    """True when ``name`` is usable as one file name as it is (no separator, no dot-name, short)."""
    return (bool(name) and name not in (".", "..") and not name.startswith(".")
            and not _UNSAFE_CHARS.search(name) and len(name.encode()) <= _MAX_NAME)


def name_escapes(name: str) -> bool:
    """True when ``name``, used as a file name in a folder, would point elsewhere (a separator, a
    dot-name, NUL, empty). Other odd characters are merely replaced by :func:`safe_component`."""
    return name in ("", ".", "..") or any(c in name for c in "/\\\0")


def safe_component(name: str) -> str:
    """``name`` as one file name inside a folder, never a path.

    A name that is safe already is returned unchanged. Otherwise unsafe characters become ``_``,
    a leading dot is replaced and the name is cut to a safe length, and 8 hex digits of the
    name's SHA-256 are appended so that two different names never map to the same file
    (``a/b`` -> ``a_b-<hash>``, while ``a_b`` stays ``a_b``).
    """
    name = str(name)
    if is_safe_component(name):
        return name
    cleaned = _UNSAFE_CHARS.sub("_", name).lstrip(".")[: _MAX_NAME - 9] or "_"
    return f"{cleaned}-{hashlib.sha256(name.encode('utf-8', 'surrogatepass')).hexdigest()[:8]}"


def escapes_root(rel: str) -> bool:
    """True when ``rel`` (a path string from data) is absolute or climbs out of its root with ``..``."""
    s = str(rel).replace("\\", "/")
    if "\0" in s or os.path.isabs(s) or re.match(r"^[A-Za-z]:", s):
        return True
    return os.path.normpath(s).split(os.sep)[0] == ".."


def safe_relpath(root: str | os.PathLike, rel: str, allow_outside: bool | None = None) -> Path:
    """``root / rel`` for a path ``rel`` taken from data; UnsafePathError if it leaves ``root``.

    The check is on the path as written (``..`` segments, absolute paths), not on symlinks, so a
    dataset folder that links to another disk keeps working. ``allow_outside=None`` reads the
    environment variable ``OCCTENS_ALLOW_OUTSIDE_ROOT`` (``1`` allows), for users whose index
    deliberately names label files elsewhere.
    """
    if escapes_root(rel):
        if allow_outside is None:
            allow_outside = os.environ.get(ALLOW_OUTSIDE_ROOT_ENV, "") == "1"
        if not allow_outside:
            raise UnsafePathError(
                f"{rel!r} points outside {root} (set {ALLOW_OUTSIDE_ROOT_ENV}=1 to allow such paths)")
        return Path(rel) if os.path.isabs(rel) else Path(root) / rel
    return Path(root) / rel


def _same_file(a: Path, b: Path) -> bool:
    """Same file on disk (hard links and symlinks included) or, when one is missing, same resolved path."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return a.resolve() == b.resolve()


def _probe_writable(folder: Path, what: str) -> None:
    """Create and delete a file in ``folder`` (or its nearest existing parent): the only honest test
    (``os.access`` says yes to root on a read-only file system)."""
    probe = folder
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"{what} {folder}: {probe} is a file, not a folder")
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as e:
        raise OutputError(f"{what} {folder}: cannot write there ({e.strerror or e})") from None


def check_output(out: str | os.PathLike, inputs: tuple[str | os.PathLike | None, ...] = (),
                 what: str = "--out", folder: bool = False) -> Path:
    """Refuse an output that is one of ``inputs``, or that cannot be written; returns ``out`` as a
    Path. Call it before the work that produces the output.

    Inputs are compared as files (``os.path.samefile``), so ``./x.json``, an absolute spelling
    and a hard link all count as the same file.
    """
    out = Path(out)
    for given in inputs:
        if given is None:
            continue
        inp = Path(given)
        if not inp.exists():
            continue
        if _same_file(out, inp):
            raise OutputError(f"{what} {out}: is the input {inp}; write the output elsewhere")
    if out.is_dir() and not folder:
        raise OutputError(f"{what} {out}: is a folder, expected a file name")
    if out.exists() and folder and not out.is_dir():
        raise OutputError(f"{what} {out}: is a file, not a folder")
    _probe_writable(out if folder else out.parent, what)
    return out


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def prepare_output_folder(out: str | os.PathLike, force: bool, what: str = "--out",
                          inputs: tuple[str | os.PathLike | None, ...] = ()) -> Path:
    """An output folder that is new or empty; a non-empty one only with ``force``, which removes it
    whole (so no file of an earlier output is left beside the new one).

    Refuses to remove a folder that holds the current working directory or one of ``inputs``.
    """
    out = check_output(out, inputs, what, folder=True)
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise OutputError(f"{what} {out}: folder is not empty; pass --force to replace it whole")
        for keep in (Path.cwd(), *(Path(p) for p in inputs if p is not None)):
            if _inside(keep, out):
                raise OutputError(f"{what} {out}: holds {keep}; refusing to remove it")
        shutil.rmtree(out)
    return out


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a folder so a rename inside it survives a crash (no-op where folders cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _default_mode() -> int:
    """0o666 less the process umask: what ``open()`` would have given the file."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write(path: str | os.PathLike, write: Callable[[Any], None], mode: str = "wb") -> Path:
    """Call ``write(fileobj)`` on a temp file in ``path``'s folder, fsync it, rename onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates 0600 files; give the result the permissions a plain open() would
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data), "wb")


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda f: f.write(text), "w")


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int | None = 1) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


def atomic_save_npz(path: str | os.PathLike, compressed: bool = True, **arrays: np.ndarray) -> Path:
    """``np.savez(_compressed)`` through a temp file, so a crash never leaves a truncated npz."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def read_json(path: str | os.PathLike, what: str, error: type[Exception] = ValueError,
              missing: type[Exception] | None = None, missing_msg: str | None = None) -> Any:
    """Parse a JSON file, turning every way it can fail into one error that names the file.

    A missing file raises ``missing`` (default: ``error``) with ``missing_msg`` (default
    "<what> not found"); unreadable bytes or bad JSON raise ``error`` "not a readable <what>".
    """
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise (missing or error)(f"{path}: {missing_msg or what + ' not found'}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise error(f"{path}: not a readable {what} ({e})") from None
