"""occtens.lazy: a package's public names imported on first use, cached, and listed by dir()."""

from __future__ import annotations

import sys
import types

import pytest

from occtens.lazy import lazy_exports


def test_first_use_imports_the_module_and_caches_the_object(monkeypatch):
    pkg = types.ModuleType("fake_pkg")
    monkeypatch.setitem(sys.modules, "fake_pkg", pkg)
    monkeypatch.delitem(sys.modules, "colorsys", raising=False)  # a stdlib module nothing here has loaded
    pkg.__getattr__, pkg.__dir__ = lazy_exports("fake_pkg", {"rgb_to_hsv": "colorsys"})
    assert "rgb_to_hsv" not in vars(pkg) and "colorsys" not in sys.modules
    fn = pkg.rgb_to_hsv
    assert "colorsys" in sys.modules and fn is sys.modules["colorsys"].rgb_to_hsv
    assert vars(pkg)["rgb_to_hsv"] is fn  # cached: the next access is a plain attribute read
    assert "rgb_to_hsv" in dir(pkg)
    with pytest.raises(AttributeError, match="module 'fake_pkg' has no attribute 'hsv'"):
        pkg.hsv


def test_the_packages_export_what_they_name():
    import occtens.tokenizer
    import occtens.world

    assert occtens.world.load_predictor.__module__ == "occtens.world.predictor"
    assert occtens.tokenizer.SceneTokenizer.__module__ == "occtens.tokenizer.scene"
    assert set(occtens.world.__all__) <= set(dir(occtens.world))
