"""The scripts in ``benchmarks/`` import the installed package, never a path: no ``sys.path`` edits, no
sibling-script imports, no fixture folder outside the repository; their fixtures come from one place."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

from occtens.bench import fixtures

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = sorted((REPO / "benchmarks").glob("*.py"))


def test_there_are_scripts_to_check():
    assert len(SCRIPTS) >= 10 and (REPO / "benchmarks" / "README.md").is_file()


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.name)
def test_no_benchmark_edits_the_import_path_or_reads_outside_the_repository(path):
    text = path.read_text()
    assert "sys.path" not in text, f"{path.name}: edits sys.path (import the installed occtens instead)"
    assert "PYTHONPATH" not in text, f"{path.name}: sets PYTHONPATH (the installed occtens is imported)"
    assert not re.search(r'"shared"|\.\./shared', text), f"{path.name}: reads a folder outside the repository"
    siblings = {p.stem for p in SCRIPTS}
    imported = set(re.findall(r"^\s*(?:from|import) (\w+)", text, re.M))
    assert not imported & siblings, f"{path.name}: imports another script ({imported & siblings}); use occtens.bench"


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.name)
def test_every_benchmark_imports_from_the_package_alone(path):
    """Executing the module body (its imports, not main) works with benchmarks/ off sys.path."""
    spec = importlib.util.spec_from_file_location(f"_bench_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert callable(mod.main)


def test_the_fixtures_path_is_the_repository_folder_or_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv(fixtures.FIXTURES_ENV, raising=False)
    assert fixtures.fixtures_dir() == REPO / "tests" / "fixtures" / "nuscenes"
    monkeypatch.setenv(fixtures.FIXTURES_ENV, str(tmp_path))
    assert fixtures.fixtures_dir() == tmp_path
    (tmp_path / "here.npz").write_bytes(b"x")
    assert fixtures.fixture("here.npz") == tmp_path / "here.npz"
    with pytest.raises(FileNotFoundError) as e:  # no fallback: the error names where it looked
        fixtures.fixture("occ3d_frame_a_labels.npz")
    assert str(e.value).startswith(f"{tmp_path / 'occ3d_frame_a_labels.npz'}: fixture not found")
    assert fixtures.FIXTURES_ENV in str(e.value)
    with pytest.raises(FileNotFoundError, match="elsewhere.npz: fixture not found"):
        fixtures.fixture("elsewhere.npz", tmp_path / "other")
