"""Offset-free circle centres of accumulated event frames (events._disc_offset) against a synthetic disc whose OFF
events lie at r - e and ON events at r + e around a known centre (closed form), and the linearised move to a
common offset against a refit."""
import numpy as np

from ekalibr_torch.events._disc_offset import fit_disc_offsets, offset_free_centres


def _disc_events(rng, c, r, e, n=800, spread=0.2):
    a = rng.uniform(0, 2 * np.pi, n)
    off = np.cos(a) > 0  # leading half (+x motion) OFF, trailing half ON
    rho = np.where(off, r - e, r + e) + rng.normal(0, spread, n)
    return c + rho[:, None] * np.stack([np.cos(a), np.sin(a)], 1), off


def test_fit_recovers_centre_and_offset():
    rng = np.random.default_rng(0)
    C = np.array([[40.0, 30.0], [62.0, 30.0], [40.0, 52.0]])  # a disc and two neighbours 22 px away
    uv, off = [], []
    for c, e in zip(C, (0.09, 0.15, -0.05)):
        u, o = _disc_events(rng, c, 6.0, e)
        uv.append(u)
        off.append(o)
    uv, off = np.concatenate(uv), np.concatenate(off)
    # the detector's centres: each disc seen shifted by its offset along the motion (what the pattern gives)
    biased = C - np.array([[0.09, 0], [0.15, 0], [-0.05, 0]])
    c_free, e_free, J, ok = fit_disc_offsets(uv, off, biased, np.ones(3, bool))
    assert ok.all()
    np.testing.assert_allclose(e_free, [0.09, 0.15, -0.05], atol=0.03)
    np.testing.assert_allclose(c_free, C, atol=0.05)
    # moved to a common offset: the same as a centre fitted with e fixed (here: the true offsets agree)
    np.testing.assert_allclose(offset_free_centres(c_free, e_free, J, 0.09)[0], C[0], atol=0.05)
    # J is dc/de: with the motion along x the centre trades against e along x only
    assert abs(J[0, 0]) > 5 * abs(J[0, 1])


def test_too_few_events_per_side_is_not_fitted():
    rng = np.random.default_rng(1)
    uv, off = _disc_events(rng, np.array([20.0, 20.0]), 5.0, 0.1, n=30)
    keep = ~off | (np.arange(30) < 3)  # nearly no OFF events
    _, _, _, ok = fit_disc_offsets(uv[keep], off[keep], np.array([[20.0, 20.0], [50.0, 20.0]]), np.ones(2, bool))
    assert not ok.any()
