"""Incomplete-grid tracking by quadratic extrapolation + nearest neighbour (pipeline.md §2.9)."""
import numpy as np

from ekalibr_torch.data import BoardType, CalibrationBoard
from ekalibr_torch.events import track_incomplete


def _grids(G=14, P_board=CalibrationBoard(BoardType.ASYMMETRIC_GRID, 4, 11, 0.05, 2.5)):
    t = np.arange(G) * 0.02
    pts = P_board.points()[:, :2] * 330
    # smooth curved motion, ~200 px/s with acceleration
    off = np.stack([40 + 200 * t + 300 * t ** 2, 30 + 80 * np.sin(3 * t)], 1)
    return t, pts[None] + off[:, None]


def test_tracks_partial_grids_in_both_directions():
    rng = np.random.default_rng(0)
    t, true = _grids()
    G, P = true.shape[:2]
    complete = np.ones(G, bool)
    targets = [0, 1, 6, 12, 13]  # start, middle and end: needs ascending and descending passes
    complete[targets] = False
    ordered = np.where(complete[:, None, None], true, -1.0)
    valid = complete[:, None] & np.ones((G, P), bool)
    cands, keep = [], {}
    for g in range(G):
        if complete[g]:
            cands.append(np.zeros((0, 2)))
            continue
        k = np.arange(int(0.6 * P)) + (g % 3)  # the same rows stay in view (board leaving the image)
        perm = rng.permutation(k.shape[0])
        keep[g] = (k, perm)
        cands.append(np.concatenate([true[g, k[perm]] + rng.normal(0, 0.05, (k.shape[0], 2)), [[500.0, 500.0]]]))
    slot, tracked = track_incomplete(t, complete, ordered, valid, cands)
    assert tracked.all()
    for g in targets:
        k, perm = keep[g]
        s = slot[g]
        got = set(np.nonzero(s >= 0)[0].tolist())
        # only points valid in all three source grids can be tracked (the subsets shift by <= 2 points)
        assert got <= set(k.tolist()) and len(got) >= k.shape[0] - 2
        # the candidate matched to board point k[perm[i]] is candidate i
        for i, pt in enumerate(k[perm]):
            assert s[pt] in (i, -1)


def test_too_few_candidates_stay_untracked():
    t, true = _grids()
    G, P = true.shape[:2]
    complete = np.ones(G, bool)
    complete[7] = False
    cands = [np.zeros((0, 2))] * G
    cands[7] = true[7, :3]  # 3 < max(int(0.4 P), 4)
    slot, tracked = track_incomplete(t, complete, np.where(complete[:, None, None], true, -1.0),
                                     complete[:, None] & np.ones((G, P), bool), cands)
    assert not tracked[7] and (slot[7] == -1).all()
    # wrong positions (far from the prediction) are not matched either
    cands[7] = true[7] + np.array([8.0, -5.0])
    slot, tracked = track_incomplete(t, complete, np.where(complete[:, None, None], true, -1.0),
                                     complete[:, None] & np.ones((G, P), bool), cands)
    assert not tracked[7]
