"""Circle centres of accumulated event frames without the polarity edge offset (``stages.frontend.mode=accumulate``).

A log-intensity pixel fires the events of a dark-going (OFF) edge deeper into the dark side than those of a
bright-going (ON) edge (its log-intensity steps bunch at the dark end of the edge's intensity ramp). A dark disc
moving across the image has its leading edge OFF and its trailing edge ON, so the disc of an accumulated frame is
shifted against the motion by half the difference: measured on the simulator, 0.09 px whatever the speed, which
the camera-IMU calibration reads as a 0.5 ms time offset (scripts/bench_accumulate.py).

Per disc, the frame's (warped) events around its detected centre are fitted by a circle whose OFF events lie at
``r - e`` and ON events at ``r + e`` from a common centre (Gauss-Newton in (cx, cy, r, e), one refit without
the events off by more than 3 robust sigmas): the centre of that fit is free of the offset. ``e`` is a property
of the sensor and the board's contrast, so it is taken as the median over every disc of the recording, and each
centre is moved to its value at that median (linearised: ``c(e) = c_free + J (e - e_free)``, ``J = dc/de`` of
the fit's normal equations). eKalibr's circle front end models the same offset (FrontEndConfig.edge_offset_px).
"""
from __future__ import annotations

import numpy as np

from ekalibr_torch._jit import njit

MIN_EVENTS_PER_SIDE = 12


def fit_disc_offsets(uv: np.ndarray, off: np.ndarray, centres: np.ndarray, valid: np.ndarray,
                     iterations: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-disc offset-free centres of one frame.

    Args:
        uv: (N, 2) event pixels of the frame (warped to its reference time).
        off: (N,) bool, True for OFF (brightness decrease) events.
        centres: (P, 2) detected disc centres, pixels. valid: (P,) bool.

    Returns:
        (c_free (P, 2), e_free (P,), J (P, 2) = dc/de, ok (P,) bool); the events of a disc are those nearest to
        its centre and nearer than 0.45 of the distance to the nearest other centre (the disc radius is ~0.28
        of it on eKalibr's asymmetric grid).
    """
    P = centres.shape[0]
    c_out, e_out, J_out, ok = np.zeros((P, 2)), np.zeros(P), np.zeros((P, 2)), np.zeros(P, bool)
    idx = np.nonzero(valid)[0]
    if idx.size < 2 or uv.shape[0] == 0:
        return c_out, e_out, J_out, ok
    C = centres[idx]
    d = np.linalg.norm(C[:, None] - C[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    r_search = 0.45 * d.min(axis=1)
    from scipy.spatial import cKDTree

    # every event to its nearest centre (within that centre's search radius), grouped by centre
    dist, j = cKDTree(C).query(uv, distance_upper_bound=float(r_search.max()))
    inside = np.nonzero(j < len(C))[0]
    inside = inside[dist[inside] < r_search[j[inside]]]
    order = inside[np.argsort(j[inside], kind="stable")]
    bounds = np.searchsorted(j[order], np.arange(len(C) + 1))
    s_all = np.where(off, 1.0, -1.0)
    for m, p in enumerate(idx):
        near = order[bounds[m]:bounds[m + 1]]
        x, s = uv[near], s_all[near]
        if (s > 0).sum() < MIN_EVENTS_PER_SIDE or (s < 0).sum() < MIN_EVENTS_PER_SIDE:
            continue
        good, theta, J = _fit(np.ascontiguousarray(x, np.float64), s, C[m].astype(np.float64), int(iterations))
        if good:
            c_out[p], e_out[p], J_out[p] = theta[:2], theta[3], J
            ok[p] = True
    return c_out, e_out, J_out, ok


@njit
def _gauss_newton(x: np.ndarray, s: np.ndarray, theta0: np.ndarray, keep: np.ndarray, iterations: int):
    """Gauss-Newton of ``|x - c| = r - s e`` over theta = (cx, cy, r, e) on the kept events.

    Returns (theta (4,), normal matrix H (4, 4) at the last step, ok): not ok where a step's normal matrix is
    not positive definite (its Cholesky factorisation, written out: numba compiles loops fast, LAPACK slowly)."""
    theta = theta0.copy()
    H = np.zeros((4, 4))
    L = np.zeros((4, 4))
    g = np.zeros(4)
    a = np.zeros(4)
    z = np.zeros(4)
    for _ in range(iterations):
        H[:, :] = 0.0
        g[:] = 0.0
        for i in range(x.shape[0]):
            if keep[i]:
                dx = x[i, 0] - theta[0]
                dy = x[i, 1] - theta[1]
                rho = max(np.sqrt(dx * dx + dy * dy), 1e-9)
                res = rho - theta[2] + s[i] * theta[3]
                a[0] = -dx / rho
                a[1] = -dy / rho
                a[2] = -1.0
                a[3] = s[i]
                for u in range(4):
                    g[u] += a[u] * res
                    for v in range(4):
                        H[u, v] += a[u] * a[v]
        tol = 1e-12 * (H[0, 0] + H[1, 1] + H[2, 2] + H[3, 3])
        for u in range(4):  # H = L L^T
            for v in range(u + 1):
                acc = H[u, v]
                for k in range(v):
                    acc -= L[u, k] * L[v, k]
                if u == v:
                    if acc <= tol:
                        return theta, H, False
                    L[u, u] = np.sqrt(acc)
                else:
                    L[u, v] = acc / L[v, v]
        for u in range(4):  # L z = g, then L^T step = z
            acc = g[u]
            for k in range(u):
                acc -= L[u, k] * z[k]
            z[u] = acc / L[u, u]
        for u in range(3, -1, -1):
            acc = z[u]
            for k in range(u + 1, 4):
                acc -= L[k, u] * z[k]
            z[u] = acc / L[u, u]
        for u in range(4):
            theta[u] -= z[u]
    return theta, H, True


def _fit(x: np.ndarray, s: np.ndarray, c0: np.ndarray, iterations: int):
    """Gauss-Newton of |x - c| = r - s e over (cx, cy, r, e), then once more without the events off by more
    than 3 robust sigmas. Returns (ok, theta (4,), J (2,) = dc/de with (c, r) re-optimised at a fixed e)."""
    theta = np.array([c0[0], c0[1], float(np.median(np.linalg.norm(x - c0, axis=1))), 0.0])
    keep = np.ones(len(x), bool)
    for rnd in range(2):
        theta, H, good = _gauss_newton(x, s, theta, keep, iterations)
        if not good or not np.all(np.isfinite(theta)) or theta[2] <= 0 or np.linalg.cond(H) > 1e8:
            return False, theta, np.zeros(2)
        if rnd == 0:
            res = np.linalg.norm(x - theta[:2], axis=1) - theta[2] + s * theta[3]
            mad = 1.4826 * float(np.median(np.abs(res - np.median(res))))
            keep = np.abs(res) <= max(3.0 * mad, 0.3)
            if (s[keep] > 0).sum() < MIN_EVENTS_PER_SIDE or (s[keep] < 0).sum() < MIN_EVENTS_PER_SIDE:
                return False, theta, np.zeros(2)
    # the regression of c on e of the inverse normal matrix: dc/de with (c, r) re-optimised at a fixed e
    Hi = np.linalg.inv(H)
    return True, theta, Hi[:2, 3] / Hi[3, 3]


def offset_free_centres(c_free: np.ndarray, e_free: np.ndarray, J: np.ndarray, e: float) -> np.ndarray:
    """(..., 2) centres at the common offset ``e``: ``c_free + J (e - e_free)``."""
    return c_free + J * (float(e) - e_free)[..., None]


__all__ = ["fit_disc_offsets", "offset_free_centres"]
