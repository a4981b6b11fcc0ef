"""Crash-safe file writing, and the checks every file name built from data or user input passes.

A reader never sees a half-written file: either the old content or the new one. Every file the
project writes that a later step trusts (indexes, label files, checkpoints, metric JSON) goes
through the ``atomic_*`` helpers.

Names that come from data (scene names, tokens, label paths in an index) go through
:func:`safe_component` (one file name, never a path) or :func:`safe_relpath` (a path that stays
inside its root), so a crafted index cannot make a command write or read outside the folders the
user gave. Outputs go through :func:`check_output` / :func:`check_output_folder` before any long
work starts, so a command never replaces one of its own inputs and a read-only folder is found
at once, not after an hour of evaluation.

What the user owns is never an output: besides the input files themselves, the folders a command
reads (:class:`InputFolder`: the data root an index points to, the folders of its label files)
may not be an output, hold one or contain one. The one exception is a folder that the same
command wrote before, which carries the marker file :data:`OUTPUT_MARKER` naming the command.
A command that writes a folder writes it through :func:`replace_folder`: under a temporary name
beside it, renamed into place when complete, so a crash or a full disk leaves the old folder or
the new one, never a mix.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import tempfile
import unicodedata
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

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
    "printable",
    "OUTPUT_MARKER",
    "InputFolder",
    "output_marker",
    "write_output_marker",
    "holds_only",
    "is_earlier_output",
    "check_output_folder",
    "replace_folder",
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


OUTPUT_MARKER = ".occtens-output.json"  # in a folder an occtens command wrote: {"command": ...}
_MARKER_FORMAT = "occtens-output"


@dataclass(frozen=True)
class InputFolder:
    """A folder a command reads whose files the user owns (a dataset root, the folder of label
    files an index names): no output may be it, lie inside it or hold it. ``what`` says what it
    is, for the message ("the data root of in/index.json")."""

    path: Path
    what: str


def output_marker(folder: str | os.PathLike) -> str | None:
    """The command named by ``folder``'s :data:`OUTPUT_MARKER`, or None (no marker, or not ours)."""
    try:
        d = json.loads((Path(folder) / OUTPUT_MARKER).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(d, dict) or d.get("format") != _MARKER_FORMAT or not isinstance(d.get("command"), str):
        return None
    return d["command"]


def write_output_marker(folder: str | os.PathLike, command: str) -> Path:
    """Mark ``folder`` as written by ``occtens <command>`` (what lets the command replace it later)."""
    return atomic_write_json(Path(folder) / OUTPUT_MARKER, {"format": _MARKER_FORMAT, "version": 1,
                                                           "command": command})


def holds_only(folder: str | os.PathLike, required: frozenset[str], allowed: frozenset[str]) -> bool:
    """True when ``folder`` holds every name of ``required`` and nothing but ``allowed`` ones (the
    marker aside): how an output written before the marker existed is recognised."""
    names = {p.name for p in Path(folder).iterdir()}
    return required <= names and names <= (allowed | required | {OUTPUT_MARKER})


def is_earlier_output(folder: str | os.PathLike, command: str,
                      legacy: Callable[[Path], bool] | None = None) -> bool:
    """True when ``folder`` was written by ``occtens <command>``: it carries the marker naming the
    command, or ``legacy(folder)`` recognises an output written before markers existed (see
    :func:`holds_only`). A folder with anything else in it is the user's: never replaced."""
    folder = Path(folder)
    if not folder.is_dir() or folder.is_symlink():
        return False
    if output_marker(folder) == command:
        return True
    return legacy is not None and legacy(folder)


def _check_inputs(out: Path, inputs: tuple[str | os.PathLike | None, ...], what: str) -> None:
    """Refuse ``out`` when it is one of ``inputs`` (compared as files: ``./x.json``, an absolute
    spelling and a hard link all count as the same file)."""
    for given in inputs:
        if given is None:
            continue
        inp = Path(given)
        if not inp.exists():
            continue
        if _same_file(out, inp):
            raise OutputError(f"{what} {out}: is the input {inp}; write the output elsewhere")


def _check_folders(out: Path, folders: Iterable[InputFolder], what: str, folder: bool) -> None:
    """Refuse ``out`` when it is, lies inside or (a folder output) holds one of ``folders``."""
    o = out.resolve()
    for f in folders:
        r = f.path.resolve()
        if o == r:
            raise OutputError(f"{what} {out}: is {f.what} ({f.path}); write the output elsewhere")
        if r in o.parents:
            raise OutputError(f"{what} {out}: lies inside {f.what} ({f.path}); write the output outside it")
        if folder and o in r.parents:
            raise OutputError(f"{what} {out}: holds {f.what} ({f.path}); write the output elsewhere")


def check_output(out: str | os.PathLike, inputs: tuple[str | os.PathLike | None, ...] = (),
                 what: str = "--out", folder: bool = False, folders: Iterable[InputFolder] = ()) -> Path:
    """Refuse an output that is one of ``inputs``, that is, lies inside or holds one of the input
    ``folders``, or that cannot be written; returns ``out`` as a Path. Call it before the work
    that produces the output.
    """
    out = Path(out)
    _check_inputs(out, inputs, what)
    _check_folders(out, folders, what, folder)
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


def _refuse_holding(out: Path, inputs: tuple[str | os.PathLike | None, ...], what: str) -> None:
    """A folder about to be replaced whole must not hold the working directory or an input."""
    for keep in (Path.cwd(), *(Path(p) for p in inputs if p is not None)):
        if _inside(keep, out):
            raise OutputError(f"{what} {out}: holds {keep}; refusing to remove it")


def prepare_output_folder(out: str | os.PathLike, force: bool, what: str = "--out",
                          inputs: tuple[str | os.PathLike | None, ...] = (),
                          folders: Iterable[InputFolder] = ()) -> Path:
    """An output folder that is new or empty; a non-empty one only with ``force``, which removes it
    whole (so no file of an earlier output is left beside the new one).

    Refuses to remove a folder that holds the current working directory or one of ``inputs``.
    Commands that write the folder in one go use :func:`check_output_folder` and
    :func:`replace_folder` instead, which remove only an earlier output of their own.
    """
    out = check_output(out, inputs, what, folder=True, folders=folders)
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise OutputError(f"{what} {out}: folder is not empty; pass --force to replace it whole")
        _refuse_holding(out, inputs, what)
        shutil.rmtree(out)
    return out


def check_output_folder(out: str | os.PathLike, command: str, *, force: bool | None = None,
                        inputs: tuple[str | os.PathLike | None, ...] = (), folders: Iterable[InputFolder] = (),
                        legacy: Callable[[Path], bool] | None = None, what: str = "--out") -> Path:
    """The checks for a folder that ``occtens <command>`` will write whole with :func:`replace_folder`.

    ``out`` may be new, empty, or an earlier output of the same command (:func:`is_earlier_output`);
    an earlier output needs ``force`` for a command that has ``--force`` (``force`` not None),
    and is replaced without asking by one that has not. Any other non-empty folder is the user's
    and is refused with or without ``force``. The input checks are :func:`check_output`'s, except
    that an earlier output of the command may overlap the input ``folders`` (an index made from
    it, say): its files are the command's own. Nothing is written or removed here.
    """
    out = Path(out)
    own = is_earlier_output(out, command, legacy)
    _check_inputs(out, inputs, what)
    if not own:
        _check_folders(out, folders, what, folder=True)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{what} {out}: is a file, not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not own:
            first = sorted(p.name for p in out.iterdir())[0]
            raise OutputError(f"{what} {out}: folder is not empty (it holds {first!r}) and is not an earlier "
                              f"`occtens {command}` output (no {OUTPUT_MARKER}); write to a new or empty folder")
        if force is False:
            raise OutputError(f"{what} {out}: folder is not empty; pass --force to replace it whole")
    if out.is_dir():
        _refuse_holding(out, inputs, what)
    _probe_writable(out.parent if out.parent != out else out, what)
    return out


@contextmanager
def replace_folder(out: str | os.PathLike, command: str) -> Iterator[Path]:
    """Write a folder output whole: yields a new temporary folder beside ``out``
    (``.<name>.partial-<pid>``); when the block completes, marks it as ``command``'s output and
    renames it to ``out`` (an earlier ``out`` is moved aside first and removed after), so a crash
    leaves the old folder or the new one, never a mix. When the block fails the temporary folder
    is removed and ``out`` is as it was; an OSError from the file system (a full disk, say) is
    raised again naming ``out``. Check ``out`` first with :func:`check_output_folder`.
    """
    out = Path(os.path.abspath(out))  # "." and "dir/.." name a folder whose parent is not Path.parent
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():  # left by a killed run whose process id this one reuses
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
        write_output_marker(tmp, command)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if e.strerror:
            state = "the folder is as it was" if out.exists() else "nothing was created"
            raise OSError(e.errno, f"{e.strerror} (writing the {command} output beside it as {tmp.name}; "
                                   f"that was removed, {state})", str(out)) from e
        raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    try:
        if out.exists() or out.is_symlink():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            os.rename(out, old)
        os.rename(tmp, out)
    except OSError as e:
        if old is not None and not out.exists():
            os.rename(old, out)  # put the earlier folder back
        shutil.rmtree(tmp, ignore_errors=True)
        raise OSError(e.errno, f"{e.strerror} (renaming the new {command} output into place; the folder is "
                               "as it was)", str(out)) from e
    fsync_dir(out.parent)
    if old is not None:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old)
        else:
            old.unlink()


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


# what printable() escapes besides the C0 / C1 control characters: the bidirectional overrides and
# isolates (they reorder what the terminal shows after them) and the Unicode line separators
_DISPLAY_CONTROLS = frozenset("\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069\u2028\u2029")


def printable(text: object) -> str:
    """``text`` for a terminal: its control characters escaped as ``repr`` writes them (``\\x1b``,
    ``\\n``, ``\\u202e``), everything else (non-ASCII letters included) as it is.

    Names come from data (scene names, tokens, paths in an index): printed raw, an escape sequence
    in one could move the cursor, recolour or clear the terminal, or hide the rest of a message.
    """
    s = str(text)
    if s.isprintable():
        return s
    return "".join(repr(c)[1:-1] if unicodedata.category(c) == "Cc" or c in _DISPLAY_CONTROLS else c for c in s)
