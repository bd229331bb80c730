"""Frame-camera board detection (pipeline.md §2.10) on rendered and real images."""

import cv2
import numpy as np
import pytest

from ekalibr_torch.data import BoardType, CalibrationBoard, Frames
from ekalibr_torch.frames import detect_grids, detect_in_image

def _render_circles(board, H, size=(480, 640), ss=4):
    """Dark discs on a white board, supersampled; returns the image and the true centres."""
    h, w = size
    img = np.full((h * ss, w * ss), 235, np.uint8)
    S = np.diag([ss, ss, 1.0])
    pts = board.points()[:, :2]
    ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    for p in pts:
        ring = np.c_[p[0] + board.radius * np.cos(ang), p[1] + board.radius * np.sin(ang), np.ones(64)] @ (S @ H).T
        ring = ring[:, :2] / ring[:, 2:]
        cv2.fillPoly(img, [np.rint(ring * 16).astype(np.int32)], 25, lineType=cv2.LINE_AA, shift=4)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    c = np.c_[pts, np.ones(len(pts))] @ H.T
    # pixel-centre convention: supersampled pixel centres map to (ss * u + (ss - 1) / 2)
    return img, c[:, :2] / c[:, 2:] - (ss - 1) / (2 * ss)


@pytest.mark.parametrize("board", [CalibrationBoard(BoardType.ASYMMETRIC_GRID, 4, 11, 0.02, 2.5),
                                   CalibrationBoard(BoardType.SYMMETRIC_GRID, 7, 6, 0.03, 3.0)])
def test_rendered_circle_grid(board):
    H = np.array([[1400.0, 120.0, 180.0], [-90.0, 1450.0, 70.0], [0.05, 0.1, 1.0]])
    img, true = _render_circles(board, H)
    frames = Frames(np.array([10, 20]), np.stack([img, np.full_like(img, 235)]), "cam")
    det = detect_grids(frames, board)
    assert len(det) == 1 and det.t_ns[0] == 10 and det.complete.all() and det.valid.all()
    assert det.center_velocity is None and det.span_ns is None
    err = np.linalg.norm(det.pixels[0] - true, axis=1)
    assert err.max() < 0.5


def test_bgr_and_wrong_size():
    board = CalibrationBoard(BoardType.ASYMMETRIC_GRID, 4, 11, 0.02, 2.5)
    img, true = _render_circles(board, np.array([[1400.0, 0, 180.0], [0, 1400.0, 70.0], [0, 0, 1.0]]))
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    got = detect_in_image(bgr, board)
    assert got is not None and np.linalg.norm(got - true, axis=1).max() < 0.5  # the rendered centres
    np.testing.assert_array_equal(got, detect_in_image(img, board))  # same as the mono image
    assert detect_in_image(img, CalibrationBoard(BoardType.ASYMMETRIC_GRID, 5, 11, 0.02, 2.5)) is None


def _agree_with_cv2(files, board, cv2_detect):
    found_ours, found_cv = 0, 0
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        ours = detect_in_image(img, board)
        ok, ref = cv2_detect(img)
        found_cv += bool(ok)
        if ok:
            assert ours is not None, f"missed the board in {f.name}, where plain cv2 finds it"
            ref = ref.reshape(-1, 2)
            off = np.linalg.norm(ours - ref, axis=1)
            if off.max() >= 1.0 and board.type == BoardType.CHESSBOARD:
                # our corner-spacing window undid plain cv2's 11 x 11 window's pull towards the board's edge
                # (left02.jpg, corner 27: 3.5 px); OpenCV's independent sector-based detector must agree
                _, sb = cv2.findChessboardCornersSB(img, (board.cols, board.rows),
                                                    flags=cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE)
                sb = sb.reshape(-1, 2)
                sb = sb[np.linalg.norm(sb[:, None] - ref[None], axis=2).argmin(axis=0)]  # in ref's order
                far = off >= 1.0
                assert (np.linalg.norm(ours - sb, axis=1)[far] < np.linalg.norm(ref - sb, axis=1)[far]).all()
            else:
                assert off.max() < 1.0
        found_ours += ours is not None
    return found_ours, found_cv


def test_opencv_sample_chessboards(shared_subdir):
    d = shared_subdir("opencv-samples-chessboard")
    board = CalibrationBoard(BoardType.CHESSBOARD, 9, 6, 0.025)
    files = sorted(d.glob("left*.jpg"))[:6]

    def ref(img):
        ok, c = cv2.findChessboardCorners(img, (9, 6))
        if ok:
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
            c = cv2.cornerSubPix(img, c, (11, 11), (-1, -1), crit)
        return ok, c

    ours, cv = _agree_with_cv2(files, board, ref)
    assert cv == len(files) and ours == len(files)


def test_boofcv_chessboard_and_circle_grid(shared_subdir):
    d = shared_subdir("boofcv-data-calibration")
    chess = CalibrationBoard(BoardType.CHESSBOARD, 4, 6, 0.03)
    files = sorted((d / "mono" / "Sony_DSC-HX5V_Chess").glob("*.jpg"))[:5]
    ours, cv = _agree_with_cv2(files, chess, lambda im: cv2.findChessboardCorners(im, (4, 6)))
    assert ours == len(files)
    circ = CalibrationBoard(BoardType.SYMMETRIC_GRID, 10, 8, 0.025, 2.5 / 0.75)
    files = sorted((d / "mono" / "Sony_DSC-HX5V_CircleRegular").glob("*.jpg"))
    ours, cv = _agree_with_cv2(files, circ, lambda im: cv2.findCirclesGrid(im, (10, 8),
                                                                          flags=cv2.CALIB_CB_SYMMETRIC_GRID))
    assert cv >= 4 and ours == cv
    frames = Frames(np.arange(len(files)) * 1000 + 5,
                    np.stack([cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]), "sony")
    det = detect_grids(frames, circ)
    assert len(det) == ours and det.pixels.shape[1:] == (80, 2) and det.width == 640


def test_boofcv_hexagonal_grid_is_refused_not_misdetected(shared_subdir):
    """A dense hexagonal grid that OpenCV's grid finder cannot order (BoofCV-Data SOURCE.txt): the whole board
    is in view (the blob detector finds the number of circles its target file gives), and the detector says
    'not found', as plain cv2.findCirclesGrid does: never a wrong or a partial grid."""
    import yaml

    d = shared_subdir("boofcv-data-calibration") / "mono" / "Sony_DSC-HX5V_CircleHexagonal"
    grid = yaml.safe_load((d / "calibration_target.yaml").read_text())[
        "boofcv.alg.fiducial.calib.ConfigCalibrationTarget"]["grid"]
    n_circles = grid["numRows"] * grid["numCols"] // 2  # hexagonal: every other site of the rows x cols lattice
    board = CalibrationBoard(BoardType.ASYMMETRIC_GRID, 14, 24, 0.0085, 1.7)
    assert board.num_points == n_circles == 336
    files = sorted(d.glob("*.jpg"))[:2]
    for f in files:
        blobs = cv2.SimpleBlobDetector_create().detect(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))
        assert n_circles <= len(blobs) <= n_circles + 2, (f.name, len(blobs))
    ours, cv = _agree_with_cv2(files, board, lambda im: cv2.findCirclesGrid(im, (14, 24),
                                                                          flags=cv2.CALIB_CB_ASYMMETRIC_GRID))
    assert (ours, cv) == (0, 0)
