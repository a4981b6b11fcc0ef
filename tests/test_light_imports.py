"""Loading the shipped weights is light: ``from occtens.shipped import load_shipped`` (the README's
first Python call) and the load itself import neither the trainer nor the evaluation, and the
packages' ``__init__`` modules import their submodules on first use only."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _loaded(code: str) -> list[str]:
    """The occtens modules loaded after ``code`` in a fresh interpreter."""
    code += "\nimport json, sys\nprint(json.dumps(sorted(m for m in sys.modules if m.startswith('occtens'))))"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def _heavy(loaded: list[str]) -> list[str]:
    return [m for m in loaded if m.split(".")[:2] in (["occtens", "train"], ["occtens", "eval"])]


@pytest.mark.skipif(not (REPO / "weights" / "cpu" / "MANIFEST.json").is_file(), reason="no shipped weights")
def test_loading_the_shipped_weights_imports_neither_train_nor_eval():
    loaded = _loaded("from occtens.shipped import load_shipped\nload_shipped('cpu')")
    assert not _heavy(loaded), f"load_shipped loaded {_heavy(loaded)}"
    assert "occtens.shipped" in loaded and len(loaded) <= 10, loaded  # 56 modules before the split


def test_the_shipped_names_still_import_from_occtens_shipped():
    loaded = _loaded("from occtens.shipped import (EXPORT_FILES, MANIFEST_FILE, SHIPPED_ROOT, WEIGHTS_ENV, "
                     "ShippedWeightsError, file_records, load_shipped, verify_shipped)")
    assert not _heavy(loaded)
    # the rest loads on first use
    loaded = _loaded("from occtens.shipped import TOLERANCE, check_figure_set, compare_figures, evaluate_figures, "
                     "export_weights, MAX_TOTAL_BYTES, run_provenance, synth_provenance, register")
    assert "occtens.shipped.export" in loaded and "occtens.eval.api" in loaded


@pytest.mark.parametrize("module", ["occtens.world.config", "occtens.tokenizer.config", "occtens.viz.render",
                                    "occtens.data.readers.common", "occtens.data.synthetic.config", "occtens.runs"])
def test_a_package_init_imports_no_submodule(module):
    loaded = _loaded(f"import {module}")
    pkg = module.rsplit(".", 1)[0]
    siblings = [m for m in loaded if m.startswith(pkg + ".") and m != module]
    assert not siblings or module == "occtens.runs", f"importing {module} loaded {siblings}"
    if module == "occtens.runs":  # the layout names files only: no torch, no area
        assert loaded == ["occtens", "occtens.io", "occtens.runs"], loaded


def test_the_lazy_names_resolve():
    import occtens.data.readers as readers
    import occtens.data.synthetic as synthetic
    import occtens.tokenizer as tokenizer
    import occtens.viz as viz
    import occtens.world as world

    for pkg in (readers, synthetic, tokenizer, viz, world):
        for name in pkg.__all__:
            assert getattr(pkg, name) is not None, f"{pkg.__name__}.{name}"
        with pytest.raises(AttributeError):
            getattr(pkg, "no_such_name")
