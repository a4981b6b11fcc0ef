"""The HTML report in a real headless Chromium: tables, images and animations load, nothing is broken.

The page is opened from disk (file://) through the Chrome DevTools protocol (playwright driving
the distribution's chromium: playwright's own browser download is not used), which reports
what ``chromium --dump-dom`` cannot: console errors, uncaught exceptions and failed loads.
:func:`check_page` is shared with the demo's end-to-end test (tests/cli/test_cli_demo.py).
The test is skipped only when no chromium is installed (scripts/setup.sh installs it).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from occtens.viz.animate import save_gif, save_png
from occtens.viz.report import Report

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    """$OCCTENS_CHROMIUM, else the first chromium on PATH (None when there is none)."""
    env = os.environ.get("OCCTENS_CHROMIUM")
    if env:
        return env
    return next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)


def require_chromium() -> str:
    exe = find_chromium()
    if exe is None:
        pytest.skip("no chromium found (looked for $OCCTENS_CHROMIUM and " + ", ".join(CHROMIUM_NAMES)
                    + " on PATH); scripts/setup.sh installs it with apt-get")
    return exe


def check_page(html: Path, screenshot: Path) -> dict[str, Any]:
    """Open ``html`` in headless chromium, save a full-page screenshot, and return what it saw:
    ``errors`` (console errors, page exceptions, failed requests), ``images`` (src, naturalWidth
    per <img>), ``tables`` (the caption or first header of each <table>) and ``headings`` (h2)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:  # a set-up problem, not a missing browser: fail, say how to fix it
        pytest.fail("the browser test needs playwright (the 'test' extra: pip install -e '.[test]', "
                    "or bash scripts/setup.sh)")
    exe = require_chromium()
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox", "--disable-gpu"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            page.on("requestfailed", lambda r: errors.append(f"failed to load {r.url}: {r.failure}"))
            page.goto(Path(html).resolve().as_uri(), wait_until="load")
            page.wait_for_function("[...document.images].every(i => i.complete)", timeout=15000)
            images = page.evaluate("[...document.images].map(i => [i.getAttribute('src'), i.naturalWidth])")
            tables = page.evaluate("[...document.querySelectorAll('table')].map(t => "
                                   "(t.caption ? t.caption.textContent : t.querySelector('th').textContent))")
            headings = page.evaluate("[...document.querySelectorAll('h2')].map(h => h.textContent)")
            page.screenshot(path=str(screenshot), full_page=True)
        finally:
            browser.close()
    return {"errors": errors, "images": [tuple(x) for x in images], "tables": tables, "headings": headings}


def assert_page_sound(seen: dict[str, Any]) -> None:
    """No error, and every image decoded (naturalWidth > 0: a broken reference decodes to 0)."""
    assert seen["errors"] == [], seen["errors"]
    broken = [src[:80] for src, w in seen["images"] if not w]
    assert broken == [], f"images that did not load: {broken}"


def _sample_report(tmp_path: Path) -> Path:
    frames = [np.full((24, 32, 3), (40 * k, 200 - 40 * k, 90), np.uint8) for k in range(4)]
    gif = save_gif(tmp_path / "figs" / "anim.gif", frames)
    png = save_png(tmp_path / "figs" / "still.png", frames[0])
    rep = Report("browser check")
    s = rep.section("Results")
    s.table([{"method": "copy-last", "mIoU 1s": 21.3, "usage": [0.1, 0.25]}], caption="forecasting")
    s.image(frames[1], caption="embedded")
    s.image(png, caption="linked", embed=False)
    s.image(gif, caption="animation", embed=False)
    return rep.save(tmp_path / "out" / "report.html")


def test_report_loads_in_chromium(tmp_path):
    require_chromium()
    html = _sample_report(tmp_path)
    shot = tmp_path / "report.png"
    seen = check_page(html, shot)
    print(f"screenshot: {shot}")
    assert_page_sound(seen)
    assert seen["tables"] == ["forecasting"] and seen["headings"] == ["Results"]
    assert [w for _, w in seen["images"]] == [32, 32, 32]
    assert any(src.endswith("anim.gif") for src, _ in seen["images"])
    assert shot.stat().st_size > 0


def test_broken_reference_is_caught(tmp_path):
    """The check itself can fail: a linked image that went missing is reported, not passed over."""
    require_chromium()
    html = _sample_report(tmp_path)
    (tmp_path / "figs" / "still.png").unlink()
    seen = check_page(html, tmp_path / "broken.png")
    assert any("still.png" in e for e in seen["errors"])
    assert [src for src, w in seen["images"] if not w] == ["../figs/still.png"]
    with pytest.raises(AssertionError):
        assert_page_sound(seen)
