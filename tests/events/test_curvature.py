"""The curvature correction of the window's straight-line centre (``ekalibr_torch.events._curvature``) against
a least-squares line fitted to exact samples of a curved trajectory."""
import numpy as np

from ekalibr_torch.events._curvature import correct_curvature, line_end_alpha


def _line_at_zero(t, c):
    """Value at t = 0 and slope of the least-squares line through (t, c) ((N,), (N, 2))."""
    A = np.stack([np.ones_like(t), t], 1)
    coef = np.linalg.lstsq(A, c, rcond=None)[0]
    return coef[0], coef[1]


def test_alpha_is_the_line_fit_error_of_t_squared():
    rng = np.random.default_rng(0)
    ts = [rng.uniform(-0.02, 0.0, 200), -0.02 * rng.beta(2, 5, 80), np.linspace(-0.02, 0, 64)]
    pair = np.concatenate([np.full(t.shape[0], k) for k, t in enumerate(ts)])
    alpha, m1 = line_end_alpha(pair, np.concatenate(ts), len(ts))
    for k, t in enumerate(ts):
        b, _ = _line_at_zero(t, (t * t)[:, None])
        assert alpha[k] == pytest_approx(b[0])
        assert m1[k] == pytest_approx(t.mean())
    # evenly spread over T: -T^2 / 6, i.e. a centre error -q T^2 / 12
    assert abs(alpha[2] / (-0.02 ** 2 / 6) - 1) < 0.05


def pytest_approx(x):
    import pytest

    return pytest.approx(x, rel=1e-9, abs=1e-15)


def test_correction_recovers_a_curved_trajectory():
    """Windows every 20 ms on c(t) = c0 + v t + q t^2 / 2 + a slow cubic: the line fitted over each window's
    samples and read at its end misses by ~q T^2 / 12 (0.05 px); corrected with the acceleration from the
    neighbouring windows' slopes, what is left (the cubic's term, one-sided differences at the ends) is < 5 % of
    it."""
    rng = np.random.default_rng(1)
    T, G, P = 0.02, 30, 3
    stamps = 0.1 + T * np.arange(G)
    v0 = np.array([[250.0, -120.0], [200.0, 40.0], [-80.0, 300.0]])
    q0 = np.array([[1500.0, 800.0], [-1200.0, 300.0], [400.0, -1600.0]])
    j0 = np.array([[3000.0, -2000.0], [1000.0, 500.0], [-2500.0, 1000.0]])

    def traj(t):  # (..., P, 2)
        t = np.asarray(t)[..., None, None]
        return 100.0 + v0 * t + 0.5 * q0 * t ** 2 + j0 * t ** 3 / 6

    pixels = np.zeros((G, P, 2))
    vel = np.zeros((G, P, 2))
    t_mean = np.zeros((G, P))
    alpha = np.zeros((G, P))
    for g in range(G):
        for p in range(P):
            t = np.sort(rng.uniform(-T, 0.0, 60))
            c = traj(stamps[g] + t)[:, p]
            pixels[g, p], vel[g, p] = _line_at_zero(t, c)
            a, m = line_end_alpha(np.zeros(t.shape[0], np.int64), t, 1)
            alpha[g, p], t_mean[g, p] = a[0], m[0]
    valid = np.ones((G, P), bool)
    truth = traj(stamps)
    err0 = np.linalg.norm(pixels - truth, axis=2)
    out, got = correct_curvature(stamps, pixels, valid, vel, t_mean, alpha, max_gap_s=1.5 * T)
    err1 = np.linalg.norm(out - truth, axis=2)
    assert got.all()
    assert err0.mean() > 0.02
    assert err1.max() < 0.05 * err0.max() and err1.mean() < 0.03 * err0.mean(), (err1.max(), err0.max())
    # a gap: the observation after it has one neighbour only (one-sided), one on its own keeps its centre
    keep = np.r_[0:10, 12:30]
    out2, got2 = correct_curvature(stamps[keep], pixels[keep], valid[keep], vel[keep], t_mean[keep], alpha[keep],
                                   max_gap_s=1.5 * T)
    assert got2.all() and np.linalg.norm(out2 - truth[keep], axis=2).max() < 0.2 * err0.max()
    lone = np.r_[0:10, 20]
    out3, got3 = correct_curvature(stamps[lone], pixels[lone], valid[lone], vel[lone], t_mean[lone], alpha[lone],
                                   max_gap_s=1.5 * T)
    assert not got3[-1].any() and np.array_equal(out3[-1], pixels[20])
    # a neighbour whose point is far from the linear prediction (grid read in another order) is not used
    bad = pixels.copy()
    bad[5, 0] += 5.0
    out4, got4 = correct_curvature(stamps, bad, valid, vel, t_mean, alpha, max_gap_s=1.5 * T)
    assert not got4[5, 0] and got4[5, 1] and got4[4, 0] and got4[6, 0]  # 4 and 6: from 3 and 7 only
    assert np.linalg.norm(out4[[4, 6], 0] - truth[[4, 6], 0], axis=1).max() < 0.2 * err0.max()


def test_pair_time_stats_equal_numpy():
    from ekalibr_torch.events._curvature import pair_time_stats

    rng = np.random.default_rng(4)
    pair = rng.integers(0, 50, 3000)
    pair[pair == 7] = 8  # a pair without events
    t = rng.uniform(-0.02, 0.0, 3000)
    st = pair_time_stats(pair, t, 51)
    np.testing.assert_array_equal(st[0], np.bincount(pair, minlength=51))
    lo, hi = np.full(51, np.inf), np.full(51, -np.inf)
    np.minimum.at(lo, pair, t)
    np.maximum.at(hi, pair, t)
    np.testing.assert_array_equal(st[1], lo)
    np.testing.assert_array_equal(st[2], hi)
    for k in (1, 2, 3):  # accumulated in sample order, as np.bincount: equal to the bit
        np.testing.assert_array_equal(st[2 + k], np.bincount(pair, t ** k if k < 3 else t * t * t, 51))
