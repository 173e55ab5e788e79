"""Report figures (OpenCV) and the self-contained HTML page; :mod:`mission.outputs` drives them."""

from mission.report.figures import BranchMark, ZoneMark, side_view_figure, top_view_figure
from mission.report.page import Figure, render_page

__all__ = ["BranchMark", "ZoneMark", "top_view_figure", "side_view_figure", "Figure", "render_page"]
