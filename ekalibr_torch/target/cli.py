"""``ekalibr-torch-target OUT.pdf|OUT.svg --type TYPE [--cols N --rows N --spacing M ...]``

Writes the board at metric scale (print at 100 %) and, next to it, ``OUT.board.yaml`` (the data.board snippet) and
``OUT.target.yaml`` (Kalibr's target.yaml; readable by data.kalibr.target / data.board=PATH). Defaults are
eKalibr's 4 x 11 asymmetric circle grid (spacing 0.05 m, radius rate 2.5)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ekalibr_torch.errors import EkalibrError


def main(argv=None) -> int:
    from ekalibr_torch.data.board import BoardType, CalibrationBoard
    from ekalibr_torch._atomic import atomic_write_text
    from ekalibr_torch.target import board_layout, board_snippets, write_target

    ap = argparse.ArgumentParser(prog="ekalibr-torch-target", description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="output file, .pdf or .svg")
    ap.add_argument("--type", default="asymmetric_grid", choices=[b.value for b in BoardType])
    ap.add_argument("--cols", type=int, default=4, help="circles per row / inner corners / tags / squares per row")
    ap.add_argument("--rows", type=int, default=11)
    ap.add_argument("--spacing", type=float, default=0.05, help="metres (asymmetric grid: HALF the centre distance "
                    "along a row; AprilGrid: tag edge; ChArUco: square edge)")
    ap.add_argument("--radius-rate", type=float, default=2.5, help="circle radius = spacing / radius rate")
    ap.add_argument("--tag-spacing", type=float, default=0.3, help="AprilGrid: gap / tag edge")
    ap.add_argument("--marker-size", type=float, default=0.0, help="ChArUco: marker edge, metres")
    ap.add_argument("--dictionary", default="4X4_50", help="ChArUco: ArUco dictionary (e.g. 4X4_50, 6X6_250)")
    ap.add_argument("--margin", type=float, default=0.01, help="white margin around the board, metres")
    a = ap.parse_args(argv)
    try:
        board = CalibrationBoard(a.type, a.cols, a.rows, a.spacing, a.radius_rate, a.tag_spacing, a.marker_size,
                                 a.dictionary)
        lay = board_layout(board, a.margin)
        write_target(lay, a.out)
        snip = board_snippets(board)
        stem = a.out.with_suffix("")
        atomic_write_text(stem.with_name(stem.name + ".board.yaml"), snip["data_board"])
        atomic_write_text(stem.with_name(stem.name + ".target.yaml"), snip["target_yaml"])
    except EkalibrError as exc:
        print(f"ekalibr-torch-target: error: {exc}", file=sys.stderr)
        return 2
    print(f"{a.out}: {board.type.value} {a.cols}x{a.rows}, page {lay.width * 1e3:.1f} x {lay.height * 1e3:.1f} mm "
          "(print at 100 %, no scaling)")
    print("data.board snippet:\n  " + snip["data_board"] + "target.yaml:\n  " + snip["target_yaml"].replace("\n", "\n  "))
    return 0


if __name__ == "__main__":
    sys.exit(main())
