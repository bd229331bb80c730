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


def _match_reference(pred, points, ratio=0.25):
    """match_to_prediction in plain numpy (the rule it compiles)."""
    dp = np.linalg.norm(pred[:, None] - pred[None], axis=2)
    np.fill_diagonal(dp, np.inf)
    d = np.linalg.norm(pred[:, None] - points[None], axis=2)
    idx = np.argmin(d, axis=1)
    if d[np.arange(len(pred)), idx].max() >= ratio * dp.min() or np.unique(idx).shape[0] != len(pred):
        return None
    return idx


def test_prior_matching_equals_numpy_reference():
    from ekalibr_torch.events._grid import match_to_prediction

    rng = np.random.default_rng(2)
    for trial in range(60):
        P = int(rng.integers(2, 12))
        pred = rng.uniform(0, 60, (P, 2))
        points = np.concatenate([pred[rng.permutation(P)] + rng.normal(0, rng.uniform(0.1, 8.0), (P, 2)),
                                 rng.uniform(0, 60, (int(rng.integers(0, 4)), 2))])
        ref, got = _match_reference(pred, points), match_to_prediction(pred, points)
        assert (ref is None) == (got is None), trial
        if ref is not None:
            np.testing.assert_array_equal(got, ref)


def test_overlap_filter_equals_numpy_reference():
    """drop_overlapping (all windows at once) against the per-window rule: of two circles closer than the sum of
    their radii the bigger goes (ties: the later one, as a stable sort ranks them)."""
    from ekalibr_torch.events._grid import drop_overlapping

    rng = np.random.default_rng(3)
    Q = 600
    c = rng.uniform(0, 80, (Q, 2))
    r = rng.uniform(1, 6, Q).round(1)  # rounded: many equal radii
    good = rng.random(Q) < 0.8
    bounds = np.concatenate([[0], np.sort(rng.choice(np.arange(1, Q), 30, replace=False)), [Q]])
    keep = drop_overlapping(c, r, good, bounds)
    for k in range(bounds.shape[0] - 1):
        ids = bounds[k] + np.nonzero(good[bounds[k]:bounds[k + 1]])[0]
        d = np.linalg.norm(c[ids, None] - c[None, ids], axis=2)
        ov = d < r[ids, None] + r[None, ids]
        np.fill_diagonal(ov, False)
        rank = np.argsort(np.argsort(r[ids], kind="stable"), kind="stable")
        drop = (ov & (rank[None, :] > rank[:, None])).any(0)
        np.testing.assert_array_equal(np.nonzero(keep[bounds[k]:bounds[k + 1]])[0] + bounds[k], ids[~drop])
