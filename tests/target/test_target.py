"""ekalibr-torch-target: boards at metric scale. Distances are checked in each file's own units (PDF points,
SVG millimetres), the printed boards are detected by the detectors that will see them (OpenCV circle-grid and
chessboard finders, the aprilgrid package, OpenCV's ChArUco detector) with every feature where
CalibrationBoard.points() puts it (ids included), and the snippets read back to the same board."""
import re
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest
import yaml

from ekalibr_torch.data.board import CalibrationBoard
from ekalibr_torch.target import board_layout, board_snippets, pdf_bytes, raster, svg_text
from ekalibr_torch.target.cli import main
from ekalibr_torch.target.writers import PT_PER_M

PX_PER_M = 4000.0  # 4 px / mm
NUM = r"(-?[\d.]+)"


def _pdf_circles(pdf: bytes):
    """(centre x, centre y, radius) in points of every 4-Bezier circle of the page's content stream."""
    out = []
    pat = re.compile(rf"{NUM} {NUM} m " + " ".join([rf"{NUM} {NUM} {NUM} {NUM} {NUM} {NUM} c"] * 4) + " f")
    for m in pat.finditer(pdf.decode("latin-1")):
        v = np.array(m.groups(), dtype=float)
        ends = np.array([v[0:2], v[6:8], v[12:14], v[18:20]])
        c = ends.mean(0)
        out.append((c[0], c[1], float(np.linalg.norm(ends - c, axis=1).mean())))
    return np.array(out)


def _pdf_rects(pdf: bytes):
    return np.array([[float(x) for x in m.groups()]
                     for m in re.finditer(rf"{NUM} {NUM} {NUM} {NUM} re f", pdf.decode("latin-1"))])


def test_asymmetric_grid_pdf_and_svg_at_metric_scale():
    b = CalibrationBoard("asymmetric_grid", 4, 11, 0.05, 2.5)
    lay = board_layout(b)
    pdf = pdf_bytes(lay)
    box = [float(x) for x in re.search(rb"/MediaBox \[0 0 ([\d.]+) ([\d.]+)\]", pdf).groups()]
    assert box == pytest.approx([lay.width * PT_PER_M, lay.height * PT_PER_M], abs=1e-3)
    c = _pdf_circles(pdf)
    assert len(c) == 44
    np.testing.assert_allclose(c[:, 2], 0.02 * PT_PER_M, atol=1e-3)  # radius = spacing / radius_rate = 20 mm
    # along a row the centres are 2 * spacing = 100 mm apart; rows are spacing = 50 mm apart
    np.testing.assert_allclose(np.diff(c[:4, 0]), 0.1 * PT_PER_M, atol=1e-3)
    np.testing.assert_allclose(c[0, 1] - c[4, 1], 0.05 * PT_PER_M, atol=1e-3)
    root = ET.fromstring(svg_text(lay))
    assert root.get("width") == f"{lay.width * 1e3:.4f}mm"
    circles = [e for e in root.iter() if e.tag.endswith("circle")]
    assert len(circles) == 44 and float(circles[0].get("r")) == pytest.approx(20.0)
    assert float(circles[1].get("cx")) - float(circles[0].get("cx")) == pytest.approx(100.0)


def _match(found_m, want_m, tol_m):
    d = np.linalg.norm(found_m[:, None] - want_m[None], axis=2)
    assert d.min(1).max() < tol_m and len(found_m) == len(want_m)


def test_circle_grid_and_chessboard_are_found_where_the_board_says():
    b = CalibrationBoard("asymmetric_grid", 4, 11, 0.02, 2.5)
    lay = board_layout(b)
    ok, centres = cv2.findCirclesGrid(raster(lay, PX_PER_M), (4, 11), flags=cv2.CALIB_CB_ASYMMETRIC_GRID)
    assert ok
    _match((centres.reshape(-1, 2) + 0.5) / PX_PER_M, lay.feature_points(), 2e-4)
    b = CalibrationBoard("chessboard", 7, 5, 0.025)
    lay = board_layout(b)
    rects = _pdf_rects(pdf_bytes(lay))
    np.testing.assert_allclose(rects[:, 2:], 0.025 * PT_PER_M, atol=1e-3)  # every square 25 mm
    ok, corners = cv2.findChessboardCorners(raster(lay, PX_PER_M), (7, 5))
    assert ok
    _match((corners.reshape(-1, 2) + 0.5) / PX_PER_M, lay.feature_points(), 2e-4)


def test_aprilgrid_kalibr_numbering():
    pytest.importorskip("aprilgrid", reason="the aprilgrid package is not installed")
    from ekalibr_torch.frames._aprilgrid import detect_aprilgrid

    b = CalibrationBoard("aprilgrid", 4, 3, 0.03, tag_spacing=0.3)
    lay = board_layout(b, margin=0.02)
    rects = _pdf_rects(pdf_bytes(lay))
    g = 0.3 * 0.03 * PT_PER_M
    assert np.sum(np.all(np.abs(rects[:, 2:] - g) < 1e-3, axis=1)) >= (4 + 1) * (3 + 1)  # Kalibr's corner squares
    img = cv2.GaussianBlur(raster(lay, PX_PER_M / 2), (3, 3), 0.8)
    got = detect_aprilgrid(img, b)
    assert got is not None
    px, valid = got
    assert valid.all()  # every tag, every corner
    np.testing.assert_allclose((px + 0.5) / (PX_PER_M / 2), lay.feature_points(), atol=5e-4)


def test_charuco_ids_where_opencv_expects_them():
    b = CalibrationBoard("charuco", 6, 5, 0.04, marker_size=0.03, dictionary="4X4_50")
    lay = board_layout(b)
    img = raster(lay, PX_PER_M / 2)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    det = cv2.aruco.CharucoDetector(cv2.aruco.CharucoBoard((6, 5), 0.04, 0.03, d))
    corners, ids, _, _ = det.detectBoard(img)
    assert ids is not None and len(ids) == b.num_points
    want = lay.feature_points()[ids.reshape(-1)]
    np.testing.assert_allclose((corners.reshape(-1, 2) + 0.5) / (PX_PER_M / 2), want, atol=5e-4)


@pytest.mark.parametrize("board", [CalibrationBoard("asymmetric_grid", 4, 11, 0.05, 2.5),
                                   CalibrationBoard("symmetric_grid", 7, 6, 0.03, 3.0),
                                   CalibrationBoard("chessboard", 8, 6, 0.025),
                                   CalibrationBoard("aprilgrid", 6, 6, 0.088, tag_spacing=0.3),
                                   CalibrationBoard("charuco", 6, 5, 0.04, marker_size=0.03)])
def test_snippets_read_back_to_the_same_board(board, tmp_path):
    from ekalibr_torch.io.kalibr_target import read_kalibr_target
    from ekalibr_torch.pipeline.data_sources import board_from_config

    snip = board_snippets(board)
    assert board_from_config(yaml.safe_load(snip["data_board"])["board"]) == board
    if board.type.value != "charuco":
        (tmp_path / "target.yaml").write_text(snip["target_yaml"])
        assert read_kalibr_target(tmp_path / "target.yaml", radius_rate=board.radius_rate) == board


def test_cli_writes_board_and_snippets(tmp_path, capsys):
    assert main([str(tmp_path / "b.pdf"), "--type", "aprilgrid", "--cols", "6", "--rows", "6", "--spacing",
                 "0.088"]) == 0
    assert (tmp_path / "b.pdf").read_bytes()[:5] == b"%PDF-"
    assert "tagSize: 0.088" in (tmp_path / "b.target.yaml").read_text()
    assert main([str(tmp_path / "b.pdf"), "--type", "aprilgrid"]) == 2  # never overwrites
    assert main([str(tmp_path / "c.png")]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
