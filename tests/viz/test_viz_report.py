"""HTML report: table values, embedded and linked images (decoded back), escaping, atomic write."""

from __future__ import annotations

import base64
import io
import re

import numpy as np
import pytest
from PIL import Image

from occtens.viz.animate import save_png
from occtens.viz.report import Report, table_html


def test_report_tables_images_text(tmp_path):
    img = np.zeros((12, 20, 3), np.uint8)
    img[:, 10:] = (10, 200, 30)
    linked = save_png(tmp_path / "figs" / "panel.png", img[::-1])
    rep = Report("Forecast <eval>", subtitle="val split")
    s = rep.section("Metrics")
    s.text("Copy-last baseline.\n\nSecond paragraph & more.")
    s.table([{"step": "1s", "mIoU": 21.346, "IoU": 30.0, "n": 150},
             {"step": "2s", "mIoU": 14.2, "extra": None, "n": 150}], caption="per step")
    s.table([{"x": 0.123456}], floatfmt=".4f")
    s = rep.section("Pictures")
    s.image(img, caption="embedded array")
    s.image(linked, caption="linked file", embed=False)
    s.image(img, caption="array as file", embed=False, name="arr.png")
    s.text("a <b>", pre=True)
    out = rep.save(tmp_path / "rep" / "report.html")
    html = out.read_text()

    assert "<title>Forecast &lt;eval&gt;</title>" in html
    assert "Second paragraph &amp; more." in html and "a &lt;b&gt;" in html
    # table: header in first-seen key order, values formatted, missing cells empty
    assert re.search(r"<th>step</th><th>mIoU</th><th>IoU</th><th>n</th><th>extra</th>", html)
    for v in ("21.35", "14.20", "30.00", ">150<", ">1s<", "0.1235"):
        assert v in html
    # embedded image decodes back to the same pixels
    m = re.search(r'src="data:image/png;base64,([^"]+)"', html)
    got = np.asarray(Image.open(io.BytesIO(base64.b64decode(m.group(1)))).convert("RGB"))
    np.testing.assert_array_equal(got, img)
    # linked images use paths relative to the report folder
    assert 'src="../figs/panel.png"' in html
    assert 'src="arr.png"' in html and (tmp_path / "rep" / "arr.png").is_file()
    assert not [p for p in (tmp_path / "rep").iterdir() if p.name.startswith(".")]


def test_embedded_file_and_errors(tmp_path):
    p = save_png(tmp_path / "a.png", np.full((4, 4, 3), 9, np.uint8))
    rep = Report("t")
    rep.section("s").image(p)
    text = rep.to_html(tmp_path)
    assert base64.b64encode(p.read_bytes()).decode() in text
    bad = Report("t")
    bad.section("s").image(tmp_path / "missing.png")
    with pytest.raises(FileNotFoundError, match="missing.png"):
        bad.save(tmp_path / "r.html")
    with pytest.raises(ValueError, match="dicts"):
        table_html([1, 2])


def test_cells_are_formatted_for_a_person():
    """Lists read as short text, dicts as key: value, never a raw JSON dump; long lists are cut."""
    html = table_html([{"usage": [0.00048828, 0.0066, 0.34], "perplexity": {"coarse": 1.75, "fine": 1089.9},
                        "long": list(range(12)), "ok": True, "nested": {"a": [1, 2]}}])
    assert "0.00, 0.01, 0.34" in html
    assert "coarse: 1.75; fine: 1089.90" in html
    assert "0, 1, 2, 3, 4, 5, 6, 7, ... (12 values)" in html
    assert ">yes<" in html and "a: 1, 2" in html
    assert "[" not in html and "{" not in html
