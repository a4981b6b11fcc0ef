"""occtens.viz: software renderer (iso voxel view, BEV), panels, animations, HTML report.

Forecast files (what the panels draw) are a data format: :mod:`occtens.data.forecast_file`.

Everything is numpy + Pillow, so pictures are made on headless machines with the base install.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from occtens.lazy import lazy_exports

if TYPE_CHECKING:
    from occtens.viz.render import IsoCamera, render_iso, render_bev, top_class_bev
    from occtens.viz.panels import render_view, compose_grid, legend_image, forecast_panel, forecast_frames
    from occtens.viz.animate import save_png, save_gif, save_mp4, save_animation, MissingExtraError
    from occtens.viz.report import Report

# public name -> its module, imported on first use (importing one module of the package loads no other)
_EXPORTS = {
    "IsoCamera": "occtens.viz.render",
    "render_iso": "occtens.viz.render",
    "render_bev": "occtens.viz.render",
    "top_class_bev": "occtens.viz.render",
    "render_view": "occtens.viz.panels",
    "compose_grid": "occtens.viz.panels",
    "legend_image": "occtens.viz.panels",
    "forecast_panel": "occtens.viz.panels",
    "forecast_frames": "occtens.viz.panels",
    "save_png": "occtens.viz.animate",
    "save_gif": "occtens.viz.animate",
    "save_mp4": "occtens.viz.animate",
    "save_animation": "occtens.viz.animate",
    "MissingExtraError": "occtens.viz.animate",
    "Report": "occtens.viz.report",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
