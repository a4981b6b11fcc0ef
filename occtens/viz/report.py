"""A small HTML report builder: title, sections of text, images and metric tables -> one file.

The demo and the evaluations write their results through this, so a run ends with one page a
person can open (no server, no JavaScript). Images are embedded as base64 PNG by default so the
page is self-contained; ``embed=False`` links them as files relative to the report instead
(arrays are then written beside it). The HTML is written atomically.

    rep = Report("Forecasting, val")
    sec = rep.section("Summary")
    sec.text("Copy-last baseline on 150 windows.")
    sec.table([{"step": "1s", "mIoU": 21.3}, {"step": "2s", "mIoU": 14.2}], caption="per step")
    sec.image(img_HW3, caption="GT vs prediction")
    rep.save("out/report.html")
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from PIL import Image

from occtens.io import atomic_write_bytes, atomic_write_text

__all__ = ["Report", "Section", "table_html"]

_CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 24px auto;
       max-width: 1400px; color: #222; padding: 0 16px; }
h1 { border-bottom: 2px solid #ddd; padding-bottom: 6px; }
h2 { margin-top: 32px; border-bottom: 1px solid #eee; }
table { border-collapse: collapse; margin: 8px 0 16px 0; font-size: 14px; }
th, td { border: 1px solid #ccc; padding: 4px 10px; text-align: right; }
th { background: #f3f3f3; } td.s, th.s { text-align: left; } td.s { white-space: pre-line; }
caption { caption-side: top; text-align: left; font-weight: bold; padding: 4px 0; }
figure { margin: 8px 16px 20px 0; display: inline-block; vertical-align: top; } figcaption { font-size: 14px; color: #555; }
img { max-width: 100%; border: 1px solid #ddd; } pre { background: #f7f7f7; padding: 8px; overflow-x: auto; }
.meta { color: #777; font-size: 13px; }
"""


_MAX_ITEMS = 8  # a list cell longer than this shows its first items and how many there are


# a cell formatter: (value, floatfmt) -> (cell text, whether it is numeric, i.e. right-aligned)
CellFormatter = Callable[[Any, str], "tuple[str, bool]"]


def _fmt(v: Any, floatfmt: str) -> tuple[str, bool]:
    """Cell text and whether it is numeric (right-aligned): the formatter of a table given none.

    viz sits below eval in the package's layers, so it cannot import the Markdown tables'
    formatter (``occtens.eval.tables.value_text``); a page whose tables must read exactly like the
    Markdown ones passes that as ``cell`` (the demo does: ``Report(..., cell=value_text)``).

    Every value reads as a person would write it: floats rounded by ``floatfmt``, lists as
    ``a, b, c`` (long ones cut to their first items and a count), dicts as ``key: value; ...``
    (never a raw JSON dump), None as an empty cell.
    """
    if v is None:
        return "", False
    if isinstance(v, bool):
        return ("yes" if v else "no"), False
    if isinstance(v, (int, np.integer)):
        return str(int(v)), True
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if math.isnan(f):
            return "nan", True
        return format(f, floatfmt), True
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        items = [_fmt(x, floatfmt)[0] or "-" for x in v[:_MAX_ITEMS]]
        more = f", ... ({len(v)} values)" if len(v) > _MAX_ITEMS else ""
        return ", ".join(items) + more, False
    if isinstance(v, dict):
        return "; ".join(f"{k}: {_fmt(x, floatfmt)[0] or '-'}" for k, x in v.items()), False
    return str(v), False


def table_html(rows: Sequence[dict[str, Any]], caption: str | None = None, floatfmt: str = ".2f",
               columns: Sequence[str] | None = None, cell: CellFormatter | None = None) -> str:
    """A list of dicts -> an HTML table; columns are the keys in first-seen order (or ``columns``),
    each cell's text from ``cell`` (default: :func:`_fmt`)."""
    cell = cell or _fmt
    rows = list(rows)
    if columns is None:
        cols: list[str] = []
        for r in rows:
            if not isinstance(r, dict):
                raise ValueError(f"table rows must be dicts, got {type(r).__name__}")
            for k in r:
                if k not in cols:
                    cols.append(k)
    else:
        cols = list(columns)
    out = ["<table>"]
    if caption:
        out.append(f"<caption>{html.escape(caption)}</caption>")
    out.append("<tr>" + "".join(f"<th>{html.escape(str(c))}</th>" for c in cols) + "</tr>")
    for r in rows:
        cells = []
        for c in cols:
            text, num = cell(r.get(c), floatfmt)
            cells.append(f"<td>{html.escape(text)}</td>" if num else f'<td class="s">{html.escape(text)}</td>')
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _png_bytes(img: np.ndarray) -> bytes:

    a = np.asarray(img)
    if a.ndim not in (2, 3) or a.dtype != np.uint8:
        raise ValueError(f"report image must be an (H, W[, 3]) uint8 array, got {a.shape} {a.dtype}")
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


_MIME = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}


@dataclass
class _Image:
    source: Any  # np.ndarray or path
    caption: str | None
    embed: bool
    name: str | None


@dataclass
class Section:
    """One heading and its blocks, rendered in the order they were added."""

    heading: str
    blocks: list[tuple[str, Any]] = field(default_factory=list)
    cell: CellFormatter | None = None  # the cell formatter of its tables (table_html's default when None)

    def text(self, text: str, pre: bool = False) -> "Section":
        """A paragraph (blank lines split paragraphs) or, with ``pre``, a monospace block."""
        self.blocks.append(("pre" if pre else "text", str(text)))
        return self

    def table(self, rows: Sequence[dict[str, Any]], caption: str | None = None, floatfmt: str = ".2f",
              columns: Sequence[str] | None = None) -> "Section":
        self.blocks.append(("html", table_html(rows, caption, floatfmt, columns, self.cell)))
        return self

    def image(self, source: np.ndarray | str | os.PathLike, caption: str | None = None, embed: bool = True,
              name: str | None = None) -> "Section":
        """An image from an (H, W, 3) uint8 array or an image file (PNG/GIF/JPEG).

        ``embed=True`` inlines it as base64 (self-contained page); ``embed=False`` links it by a
        path relative to the report (arrays are written beside the report as ``name`` or
        ``img_<n>.png``).
        """
        if not isinstance(source, np.ndarray):
            source = Path(source)
        self.blocks.append(("image", _Image(source, caption, embed, name)))
        return self


class Report:
    """Collects sections and writes one HTML page with :meth:`save`."""

    def __init__(self, title: str, subtitle: str | None = None, cell: CellFormatter | None = None):
        """``cell``: the formatter of every table's cells (see :func:`table_html`)."""
        self.title = title
        self.subtitle = subtitle
        self.cell = cell
        self.sections: list[Section] = []

    def section(self, heading: str) -> Section:
        s = Section(heading, cell=self.cell)
        self.sections.append(s)
        return s

    def _image_html(self, im: _Image, out_dir: Path, counter: list[int]) -> str:
        counter[0] += 1
        if isinstance(im.source, np.ndarray):
            data = _png_bytes(im.source)
            if im.embed:
                src = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
            else:

                name = im.name or f"img_{counter[0]:03d}.png"
                atomic_write_bytes(out_dir / name, data)
                src = name
        else:
            p = im.source
            if not p.is_file():
                raise FileNotFoundError(f"report image {p}: file not found")
            if im.embed:
                mime = _MIME.get(p.suffix.lower())
                if mime is None:
                    raise ValueError(f"report image {p}: unknown image type {p.suffix!r} (use {sorted(_MIME)})")
                src = f"data:{mime};base64," + base64.b64encode(p.read_bytes()).decode("ascii")
            else:
                src = Path(os.path.relpath(p.resolve(), out_dir.resolve())).as_posix()
        cap = f"<figcaption>{html.escape(im.caption)}</figcaption>" if im.caption else ""
        alt = html.escape(im.caption or "image", quote=True)
        return f'<figure><img src="{html.escape(src, quote=True)}" alt="{alt}">{cap}</figure>'

    def to_html(self, out_dir: str | Path = ".") -> str:
        out_dir = Path(out_dir)
        counter = [0]
        parts = [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            f"<title>{html.escape(self.title)}</title>",
            f"<style>{_CSS}</style></head><body>",
            f"<h1>{html.escape(self.title)}</h1>",
        ]
        if self.subtitle:
            parts.append(f"<p>{html.escape(self.subtitle)}</p>")
        stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        parts.append(f'<p class="meta">generated {stamp} by occtens</p>')
        for s in self.sections:
            parts.append(f"<h2>{html.escape(s.heading)}</h2>")
            for kind, payload in s.blocks:
                if kind == "text":
                    for para in str(payload).split("\n\n"):
                        parts.append(f"<p>{html.escape(para)}</p>")
                elif kind == "pre":
                    parts.append(f"<pre>{html.escape(payload)}</pre>")
                elif kind == "html":
                    parts.append(payload)
                else:
                    parts.append(self._image_html(payload, out_dir, counter))
        parts.append("</body></html>")
        return "\n".join(parts) + "\n"

    def save(self, path: str | Path) -> Path:
        """Write the page (and any linked array images beside it) atomically; returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write_text(path, self.to_html(path.parent))
