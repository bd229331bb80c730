"""Printable calibration targets (``ekalibr-torch-target``): circle grids, chessboards, Kalibr AprilGrids and
ChArUco boards as metric-scale PDF / SVG, plus the matching data.board / target.yaml snippets."""
from ekalibr_torch.target.layout import Circle, Layout, Rect, board_layout, board_snippets
from ekalibr_torch.target.writers import pdf_bytes, raster, svg_text, write_target

__all__ = ["Circle", "Layout", "Rect", "board_layout", "board_snippets", "pdf_bytes", "raster", "svg_text",
           "write_target"]
