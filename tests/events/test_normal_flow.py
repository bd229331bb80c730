"""Normal flow of a translating straight edge against the analytic value (pipeline.md §2.3)."""
import numpy as np
import pytest

from ekalibr_torch.events import estimate_normal_flows
from ekalibr_torch.events._normal_flow import active_mask, select_seeds
from ekalibr_torch.events._sae import NO_EVENT


def _edge_surface(phi, speed, w=120, h=90, t_now=2_000_000_000):
    """Time surface of a straight edge moving along (cos phi, sin phi) at ``speed`` px/s."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    s = (xx - w / 2) * np.cos(phi) + (yy - h / 2) * np.sin(phi)  # arrival at s: t = s / speed
    t = t_now + np.rint(s / speed * 1e9).astype(np.int64)
    T = np.where(t <= t_now, t, NO_EVENT)  # pixels the edge has not reached yet have no event
    return T, t_now


@pytest.mark.parametrize("phi,speed", [(0.0, 200.0), (0.7, 350.0), (2.5, 120.0), (-1.9, 800.0)])
def test_translating_edge_flow(phi, speed):
    T, t_now = _edge_surface(phi, speed)
    nf = estimate_normal_flows(T, t_now, 20_000_000, rng=np.random.default_rng(0))
    assert len(nf) > 20
    mag = np.linalg.norm(nf.nf, axis=1)
    ang = np.arctan2(nf.nf[:, 1], nf.nf[:, 0])
    d_ang = np.angle(np.exp(1j * (ang - phi)))
    # integer-ns rounding only: exact plane
    np.testing.assert_allclose(mag, speed, rtol=1e-3)
    assert np.abs(d_ang).max() < 1e-3
    assert nf.inliers.sum(1).min() >= 7


def test_too_fast_flow_rejected():
    T, t_now = _edge_surface(0.3, 6000.0)
    nf = estimate_normal_flows(T, t_now, 20_000_000, max_flow_px_s=4000.0)
    assert len(nf) == 0


def test_seeds_are_spaced_and_maximal():
    rng = np.random.default_rng(3)
    active = rng.random((40, 50)) < 0.6
    seeds = select_seeds(active, 1, 5)
    # spacing: no two seeds within Chebyshev distance 1
    d = np.abs(seeds[:, None, :] - seeds[None, :, :]).max(2)
    np.fill_diagonal(d, 99)
    assert d.min() >= 2
    # maximal: every eligible pixel is a seed or next to one
    import cv2
    cnt = cv2.boxFilter(active.astype(np.uint8), cv2.CV_16U, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    elig = active & (cnt >= 5)
    elig[[0, -1], :] = False
    elig[:, [0, -1]] = False
    near = np.zeros_like(active)
    for x, y in seeds:
        near[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2] = True
    assert not (elig & ~near).any()
    assert elig[seeds[:, 1], seeds[:, 0]].all()


def test_active_window():
    T = np.array([[NO_EVENT, 100, 80, 79]], np.int64)
    np.testing.assert_array_equal(active_mask(T, 100, 20), [[False, True, True, False]])
