"""Grid recognition from candidate points with cv2.findCirclesGrid's point-array mode (pipeline.md §2.8)."""
import numpy as np
import pytest

from ekalibr_torch.data import BoardType, CalibrationBoard
from ekalibr_torch.events import find_grid_in_points


def _project(board, H):
    p = np.c_[board.points()[:, :2], np.ones(board.num_points)] @ H.T
    return p[:, :2] / p[:, 2:]


@pytest.mark.parametrize("board", [CalibrationBoard(BoardType.ASYMMETRIC_GRID, 4, 11, 0.05, 2.5),
                                   CalibrationBoard(BoardType.ASYMMETRIC_GRID, 3, 7, 0.05, 2.5),
                                   CalibrationBoard(BoardType.SYMMETRIC_GRID, 7, 5, 0.03, 3.0)])
@pytest.mark.parametrize("angle", [0.0, 0.3, -0.4])
def test_order_matches_board(board, angle):
    rng = np.random.default_rng(0)
    c, s = np.cos(angle), np.sin(angle)
    H = np.array([[330 * c, -330 * s, 60.0], [330 * s, 330 * c, 40.0], [0.1, -0.2, 1.0]])
    pts = _project(board, H)
    perm = rng.permutation(board.num_points)
    extra = np.array([[5.0, 5.0], [300.0, 5.0], [5.0, 250.0]])  # stray circles far from the board
    cand = np.concatenate([pts[perm], extra])
    idx = find_grid_in_points(cand, board)
    assert idx is not None
    # OpenCV may return a symmetric grid rotated by 180 degrees; for these poses it must be the board order
    np.testing.assert_allclose(cand[idx], pts, atol=1e-4)


def test_wrong_size_or_too_few_points():
    board = CalibrationBoard(BoardType.ASYMMETRIC_GRID, 4, 11, 0.05, 2.5)
    H = np.array([[330.0, 0, 60.0], [0, 330.0, 40.0], [0, 0, 1.0]])
    pts = _project(board, H)
    assert find_grid_in_points(pts[:-4], board) is None
    assert find_grid_in_points(np.zeros((0, 2)), board) is None
    bigger = CalibrationBoard(BoardType.ASYMMETRIC_GRID, 5, 11, 0.05, 2.5)
    assert find_grid_in_points(pts, bigger) is None
    assert find_grid_in_points(np.full((44, 2), np.nan), board) is None


def test_temporal_prior_matching():
    from ekalibr_torch.events._grid import match_to_prediction

    board = CalibrationBoard(BoardType.ASYMMETRIC_GRID, 4, 11, 0.05, 2.5)
    H = np.array([[300.0, 20.0, 60.0], [-15.0, 300.0, 40.0], [0.0, 0.0, 1.0]])
    pts = _project(board, H)
    rng = np.random.default_rng(1)
    perm = rng.permutation(board.num_points)
    cand = np.concatenate([pts[perm], [[5.0, 5.0]]])
    pred = pts + rng.normal(0, 0.5, pts.shape)  # previous grid moved by its velocities: sub-pixel error
    idx = match_to_prediction(pred, cand)
    np.testing.assert_array_equal(cand[idx], pts)
    assert match_to_prediction(pts + 6.0, cand) is None  # too far: fall back to the OpenCV finder
    assert match_to_prediction(pred, cand[:-5]) is None  # a board point lost its circle
