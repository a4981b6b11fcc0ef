"""The real nuScenes-derived fixture files the benchmarks read: one place, inside the repository.

``tests/fixtures/nuscenes`` of the checkout this package is installed from (``pip install -e .``),
or the folder ``OCCTENS_FIXTURES`` names, as for the tests (``tests/conftest.py`` reads the same
:func:`fixtures_dir`). A benchmark that needs a fixture and does not find it stops with the path it
looked at: a figure measured on a stand-in would read as one measured on the real frames.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["FIXTURES_ENV", "fixtures_dir", "fixture"]

FIXTURES_ENV = "OCCTENS_FIXTURES"
_IN_REPO = Path("tests") / "fixtures" / "nuscenes"


def fixtures_dir() -> Path:
    """``$OCCTENS_FIXTURES``, else ``tests/fixtures/nuscenes`` beside the ``occtens`` package folder."""
    env = os.environ.get(FIXTURES_ENV)
    return Path(env) if env else Path(__file__).resolve().parents[2] / _IN_REPO


def fixture(name: str, folder: str | Path | None = None) -> Path:
    """The fixture file ``name`` (e.g. ``occ3d_frame_a_labels.npz``) in ``folder`` (default
    :func:`fixtures_dir`); FileNotFoundError naming where it looked."""
    path = Path(folder if folder is not None else fixtures_dir()) / name
    if not path.is_file():
        raise FileNotFoundError(f"{path}: fixture not found (the checkout's {_IN_REPO.as_posix()}, or set "
                                f"{FIXTURES_ENV} to the folder that holds {name})")
    return path
