"""AprilGrid (real EuRoC image, published intrinsics), ChArUco (rendered board) and Kalibr target.yaml parsing."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from ekalibr_torch.data import BoardType, CalibrationBoard, Frames
from ekalibr_torch.errors import ConfigError, DataFormatError
from ekalibr_torch.frames import detect_grids, detect_points
from ekalibr_torch.io.kalibr_target import kalibr_target_from_mapping, read_kalibr_target

def _euroc_cam0(path: Path):
    import yaml

    d = yaml.safe_load(path.read_text().replace("%YAML:1.0", ""))
    fx, fy, cx, cy = d["intrinsics"]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), np.array(d["distortion_coefficients"], float)


def test_aprilgrid_real_euroc_image_kalibr_numbering_and_pnp(shared_subdir):
    pytest.importorskip("aprilgrid", reason="the aprilgrid package (extra 'aprilgrid') is not installed")
    yac, euroc = shared_subdir("yac-aprilgrid-images"), shared_subdir("euroc-imu-april")
    board = read_kalibr_target(yac / "target.yaml")
    published = np.loadtxt(euroc / "board_points.csv", delimiter=",", skiprows=1)
    # the board points of the target.yaml are the published ones, id by id (Kalibr's 4 * tag_id + corner)
    np.testing.assert_array_equal(published[:, 0], np.arange(144))
    np.testing.assert_allclose(board.points(), published[:, 1:], atol=1e-12)
    img = cv2.imread(str(yac / "cam0_1403709395937837056.png"), cv2.IMREAD_GRAYSCALE)
    pixels, valid = detect_points(img, board)
    assert valid.sum() == 144
    K, D = _euroc_cam0(euroc / "cam0_sensor.yaml")
    obj, uv = board.points()[valid], pixels[valid]
    ok, rvec, tvec = cv2.solvePnP(obj, uv, K, D)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, D)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv) ** 2, axis=1))))
    assert ok and rms < 0.5, rms
    # a wrong corner order (e.g. corners 1 and 3 swapped) would not fit one pose
    swapped = pixels.reshape(36, 4, 2)[:, [0, 3, 2, 1]].reshape(-1, 2)
    ok2, r2, t2 = cv2.solvePnP(obj, swapped, K, D)
    proj2, _ = cv2.projectPoints(obj, r2, t2, K, D)
    assert np.sqrt(np.mean(np.sum((proj2.reshape(-1, 2) - swapped) ** 2, axis=1))) > 5 * rms


def test_aprilgrid_partial_view_keeps_ids(shared_subdir):
    pytest.importorskip("aprilgrid", reason="the aprilgrid package (extra 'aprilgrid') is not installed")
    yac = shared_subdir("yac-aprilgrid-images")
    board = read_kalibr_target(yac / "target.yaml")
    img = cv2.imread(str(yac / "cam0_1403709395937837056.png"), cv2.IMREAD_GRAYSCALE)
    full, _ = detect_points(img, board)
    cut = img.copy()
    cut[:, :360] = 128  # the left half of the grid out of view
    det = detect_grids(Frames(np.array([5]), cut[None], "cam0"), board)
    assert len(det) == 1 and not det.complete[0]
    v = det.valid[0]
    assert 16 <= v.sum() < 144 and v.reshape(36, 4).all(1).sum() * 4 == v.sum()
    np.testing.assert_allclose(det.pixels[0][v], full[v], atol=0.05)


def _charuco_image(board: CalibrationBoard, H: np.ndarray, px: int = 100, margin: int = 50):
    name = "DICT_" + board.dictionary
    cvb = cv2.aruco.CharucoBoard((board.cols, board.rows), board.spacing, board.marker_size,
                                 cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
    size = (board.cols * px + 2 * margin, board.rows * px + 2 * margin)
    flat = cvb.generateImage(size, marginSize=margin)
    out = cv2.warpPerspective(flat, H, (900, 700), flags=cv2.INTER_CUBIC, borderValue=255)
    # inner corner (c+1, r+1) squares from the board's corner: pixel-centre coordinates in the flat image
    src = board.points()[:, :2] / board.spacing * px + margin - 0.5
    dst = np.c_[src, np.ones(len(src))] @ H.T
    return out, dst[:, :2] / dst[:, 2:]


def test_charuco_rendered_board_subpixel():
    board = CalibrationBoard(BoardType.CHARUCO, 7, 5, 0.04, marker_size=0.03, dictionary="4X4_50")
    H = np.array([[0.9, 0.12, 60.0], [-0.05, 0.95, 80.0], [1e-4, 2e-4, 1.0]])
    img, true = _charuco_image(board, H)
    pixels, valid = detect_points(img, board)
    assert valid.all()
    err = np.linalg.norm(pixels - true, axis=1)
    assert err.max() < 0.3, err.max()
    assert np.sqrt(np.mean(err ** 2)) < 0.15


def test_charuco_dictionary_is_checked():
    with pytest.raises(ConfigError, match="dictionary"):
        CalibrationBoard(BoardType.CHARUCO, 7, 5, 0.04, marker_size=0.03, dictionary="9X9_7")
    with pytest.raises(ConfigError, match="marker_size"):
        CalibrationBoard(BoardType.CHARUCO, 7, 5, 0.04, marker_size=0.05)


def test_kalibr_target_types(tmp_path):
    cb = kalibr_target_from_mapping({"target_type": "checkerboard", "targetCols": 6, "targetRows": 7,
                                     "rowSpacingMeters": 0.06, "colSpacingMeters": 0.06})
    assert (cb.type, cb.cols, cb.rows, cb.spacing) == (BoardType.CHESSBOARD, 6, 7, 0.06)
    cg = kalibr_target_from_mapping({"target_type": "circlegrid", "targetCols": 4, "targetRows": 11,
                                     "spacingMeters": 0.02, "asymmetricGrid": True}, radius_rate=3.0)
    assert (cg.type, cg.cols, cg.rows, cg.spacing, cg.radius_rate) == (BoardType.ASYMMETRIC_GRID, 4, 11, 0.02, 3.0)
    sym = kalibr_target_from_mapping({"target_type": "circlegrid", "targetCols": 5, "targetRows": 6,
                                      "spacingMeters": 0.03})
    assert sym.type == BoardType.SYMMETRIC_GRID
    ag = kalibr_target_from_mapping({"target_type": "aprilgrid", "tagCols": 2, "tagRows": 3, "tagSize": 0.1,
                                     "tagSpacing": 0.5})
    p = ag.points()
    assert ag.num_points == 24 and p.shape == (24, 3)
    np.testing.assert_allclose(p[4 * 3 + 2], [0.15 + 0.1, 0.15 + 0.1, 0])  # tag 3 = row 1, col 1, corner 2
    with pytest.raises(ConfigError, match="rowSpacingMeters"):
        kalibr_target_from_mapping({"target_type": "checkerboard", "targetCols": 6, "targetRows": 7,
                                    "rowSpacingMeters": 0.06, "colSpacingMeters": 0.05})
    with pytest.raises(ConfigError, match="tagSize"):
        kalibr_target_from_mapping({"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6, "tagSpacing": 0.3})
    with pytest.raises(ConfigError, match="target_type"):
        kalibr_target_from_mapping({"target_type": "hexgrid"})
    bad = tmp_path / "target.yaml"
    bad.write_text("target_type: [unclosed\n")
    with pytest.raises(DataFormatError, match="target.yaml"):
        read_kalibr_target(bad)
    with pytest.raises(DataFormatError, match="missing.yaml"):
        read_kalibr_target(tmp_path / "missing.yaml")


def test_pipeline_board_from_target_path(tmp_path):
    from ekalibr_torch.pipeline.data_sources import board_from_config

    t = tmp_path / "april.yaml"
    t.write_text("target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\ntagSpacing: 0.3\n")
    b = board_from_config(str(t))
    assert b.type == BoardType.APRILGRID and b.num_points == 144
    with pytest.raises(ConfigError, match="not a file"):
        board_from_config(str(tmp_path / "nope.yaml"))
    with pytest.raises(ConfigError, match="unknown key"):
        board_from_config({"type": "chessboard", "cols": 5, "rows": 4, "spacing": 0.1, "colour": "red"})
