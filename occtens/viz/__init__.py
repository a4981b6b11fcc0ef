"""occtens.viz: software renderer (iso voxel view, BEV), panels, animations, HTML report.

Forecast files (what the panels draw) are a data format: :mod:`occtens.data.forecast_file`.

Everything is numpy + Pillow, so pictures are made on headless machines with the base install.
"""

from occtens.viz.animate import MissingExtraError, save_animation, save_gif, save_mp4, save_png
from occtens.viz.panels import compose_grid, forecast_frames, forecast_panel, legend_image, render_view
from occtens.viz.render import IsoCamera, render_bev, render_iso, top_class_bev
from occtens.viz.report import Report

__all__ = [
    "IsoCamera",
    "render_iso",
    "render_bev",
    "top_class_bev",
    "render_view",
    "compose_grid",
    "legend_image",
    "forecast_panel",
    "forecast_frames",
    "save_png",
    "save_gif",
    "save_mp4",
    "save_animation",
    "MissingExtraError",
    "Report",
]
