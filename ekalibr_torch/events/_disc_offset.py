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

MIN_EVENTS_PER_SIDE = 12


def fit_disc_offsets(uv: np.ndarray, off: np.ndarray, centres: np.ndarray, valid: np.ndarray,
                     iterations: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-disc offset-free centres of one frame.

    Args:
        uv: (N, 2) event pixels of the frame (warped to its reference time).
        off: (N,) bool, True for OFF (brightness decrease) events.
        centres: (P, 2) detected disc centres, pixels. valid: (P,) bool.

    Returns:
        (c_free (P, 2), e_free (P,), J (P, 2) = dc/de, ok (P,) bool); the events of a disc are those nearer to
        its centre than 0.45 of the distance to the nearest other centre (the disc radius is ~0.28 of it on
        eKalibr's asymmetric grid).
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
    s_all = np.where(off, 1.0, -1.0)
    for m, p in enumerate(idx):
        near = np.nonzero(np.sum((uv - C[m]) ** 2, axis=1) < r_search[m] ** 2)[0]
        x, s = uv[near], s_all[near]
        if (s > 0).sum() < MIN_EVENTS_PER_SIDE or (s < 0).sum() < MIN_EVENTS_PER_SIDE:
            continue
        got = _fit(x, s, C[m], iterations)
        if got is not None:
            c_out[p], e_out[p], J_out[p] = got
            ok[p] = True
    return c_out, e_out, J_out, ok


def _fit(x: np.ndarray, s: np.ndarray, c0: np.ndarray, iterations: int):
    """Gauss-Newton of |x - c| = r - s e over (cx, cy, r, e), then once more without the outlying events."""
    keep = np.ones(len(x), bool)
    theta = np.array([c0[0], c0[1], 0.0, 0.0])
    theta[2] = float(np.median(np.linalg.norm(x - c0, axis=1)))
    for rnd in range(2):
        xs, ss = x[keep], s[keep]
        for _ in range(iterations):
            d = xs - theta[:2]
            rho = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
            res = rho - theta[2] + ss * theta[3]
            A = np.stack([-d[:, 0] / rho, -d[:, 1] / rho, -np.ones_like(rho), ss], axis=1)
            H = A.T @ A
            if np.linalg.cond(H) > 1e8:
                return None
            theta = theta - np.linalg.solve(H, A.T @ res)
        if rnd == 0:
            res_all = np.linalg.norm(x - theta[:2], axis=1) - theta[2] + s * theta[3]
            mad = 1.4826 * float(np.median(np.abs(res_all - np.median(res_all))))
            keep = np.abs(res_all) <= max(3.0 * mad, 0.3)
            if (s[keep] > 0).sum() < MIN_EVENTS_PER_SIDE or (s[keep] < 0).sum() < MIN_EVENTS_PER_SIDE:
                return None
    # dc/de at fixed r re-optimised: the (c, r) block against e of the normal equations
    Hi = np.linalg.inv(H)
    J = Hi[:2, 3] / Hi[3, 3]
    if not np.all(np.isfinite(theta)) or theta[2] <= 0:
        return None
    return theta[:2].copy(), float(theta[3]), J


def offset_free_centres(c_free: np.ndarray, e_free: np.ndarray, J: np.ndarray, e: float) -> np.ndarray:
    """(..., 2) centres at the common offset ``e``: ``c_free + J (e - e_free)``."""
    return c_free + J * (float(e) - e_free)[..., None]


__all__ = ["fit_disc_offsets", "offset_free_centres"]
