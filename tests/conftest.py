"""Shared test fixtures: paths to the real nuScenes-derived fixtures, tiny temp folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from occtens.bench.fixtures import fixtures_dir

REPO = Path(__file__).resolve().parents[1]
# the real fixtures vendored in tests/fixtures/nuscenes (MIT, licence and provenance beside them),
# or OCCTENS_FIXTURES to point elsewhere: the one path the benchmarks read too
FIXTURES = fixtures_dir()


@pytest.fixture(scope="session")
def nuscenes_fixtures() -> Path:
    """Folder of the real fixtures; tests that need it skip with a reason when it is absent."""
    if not (FIXTURES / "nuscenes_mini_infos_val.pkl").is_file():
        pytest.skip(f"real fixtures not found at {FIXTURES} (expected tests/fixtures/nuscenes)")
    return FIXTURES
