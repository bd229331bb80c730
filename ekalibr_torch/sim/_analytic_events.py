"""The simulator's analytic event generator: exact disc centres, for tests and benchmarks of the event front end.

A planar circle-grid board (dark discs on a white board filling the image) moves in front of the camera. The
board-to-image map is a homography ``H(t)`` (similarity with mild anisotropy and perspective), so a pixel's
board coordinate ``q(t) = H(t)^-1 x`` is known in closed form. Time is cut into short segments; inside one
segment ``q(t)`` is taken as linear in t (second-order error ~ |q''| dt^2 / 8, well below 1e-3 px here), and
the instant a pixel centre crosses a disc boundary ``|q - c_k| = R`` is the root of a quadratic. Entering a
dark disc is a brightness decrease (negative event), leaving it a brightness increase (positive event).

Optional realism: timestamp jitter, a second same-polarity event shortly after each crossing (the burst the
SAE refractory rule suppresses), and uniform background-activity noise.

Unlike :func:`ekalibr_torch.sim.simulate` (a rendered rig: lens, trajectory, IMUs, ESIM thresholds), the board
motion here is a homography chosen so that every disc centre in the image is known in closed form: what a
front-end test needs to score centre errors without interpolating a ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ekalibr_torch.data import BoardType, CalibrationBoard, EventStream


@dataclass(frozen=True)
class SyntheticMotion:
    """Board motion: circular translation (constant speed), oscillating rotation and scale, fixed perspective.

    Attributes:
        center_px: image position of the board centre at rest, pixels.
        px_per_m: image scale, pixels per board metre.
        circle_radius_px: radius of the circular translation path, pixels.
        circle_hz: revolutions per second of the translation path (speed = 2 pi radius hz).
        rot0_rad, rot_amp_rad, rot_hz: in-plane rotation theta(t) = rot0 + amp sin(2 pi hz t).
        scale_amp, scale_hz: relative scale oscillation.
        aniso: relative y/x scale difference (makes discs ellipses).
        persp: (g1, g2) perspective row of the homography, 1/m (0 = affine).
        phase_rad: phase of the circular path.
    """

    center_px: tuple[float, float] = (173.0, 130.0)
    px_per_m: float = 290.0
    circle_radius_px: float = 40.0
    circle_hz: float = 1.0
    rot0_rad: float = 0.0
    rot_amp_rad: float = 0.15
    rot_hz: float = 0.37
    scale_amp: float = 0.05
    scale_hz: float = 0.23
    aniso: float = 0.05
    persp: tuple[float, float] = (0.08, -0.05)
    phase_rad: float = 0.0


@dataclass
class SyntheticSequence:
    """Generated events plus the ground truth needed to score a front end."""

    events: EventStream
    board: CalibrationBoard
    motion: SyntheticMotion
    t0_ns: int
    duration_s: float
    _board_center: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(2))

    def homography(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 3, 3) board-metres -> pixels homographies at times t_s (seconds since t0_ns)."""
        return _homography(self.motion, self._board_center, np.asarray(t_s, dtype=np.float64))

    def true_centers(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, P, 2) projected circle centres (board point order) at stamps t_ns."""
        t_s = (np.asarray(t_ns, dtype=np.int64) - self.t0_ns) * 1e-9
        return _project(self.homography(t_s), self.board.points()[:, :2])

    def true_velocities(self, t_ns: np.ndarray, h_s: float = 1e-4) -> np.ndarray:
        """(N, P, 2) px/s, central differences of true_centers."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        h = int(h_s * 1e9)
        return (self.true_centers(t_ns + h) - self.true_centers(t_ns - h)) / (2 * h * 1e-9)

    def radius_px(self) -> float:
        """Nominal disc radius in pixels (at rest scale)."""
        return self.board.radius * self.motion.px_per_m


def _homography(m: SyntheticMotion, board_center: np.ndarray, t: np.ndarray) -> np.ndarray:
    w = 2 * np.pi
    tx = m.center_px[0] + m.circle_radius_px * np.cos(w * m.circle_hz * t + m.phase_rad)
    ty = m.center_px[1] + m.circle_radius_px * np.sin(w * m.circle_hz * t + m.phase_rad)
    th = m.rot0_rad + m.rot_amp_rad * np.sin(w * m.rot_hz * t)
    sc = m.px_per_m * (1.0 + m.scale_amp * np.sin(w * m.scale_hz * t))
    c, s = np.cos(th), np.sin(th)
    n = t.shape[0]
    H = np.zeros((n, 3, 3))
    sx, sy = sc, sc * (1.0 + m.aniso)
    H[:, 0, 0], H[:, 0, 1] = c * sx, -s * sy
    H[:, 1, 0], H[:, 1, 1] = s * sx, c * sy
    g1, g2 = m.persp
    # rows: [A | p] with a perspective row; applied to board coordinates centred on the board centre
    H[:, 2, 0], H[:, 2, 1], H[:, 2, 2] = g1, g2, 1.0
    H[:, 0, 2], H[:, 1, 2] = tx, ty
    # fold the perspective row into the translation so that the centre stays at (tx, ty)
    H[:, 0, :2] += np.stack([tx * g1, tx * g2], -1)
    H[:, 1, :2] += np.stack([ty * g1, ty * g2], -1)
    C = np.array([[1.0, 0.0, -board_center[0]], [0.0, 1.0, -board_center[1]], [0.0, 0.0, 1.0]])
    return H @ C


def _project(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N,3,3) x (P,2) -> (N,P,2)."""
    ph = np.concatenate([pts, np.ones((pts.shape[0], 1))], axis=1)
    q = np.einsum("nij,pj->npi", H, ph)
    return q[..., :2] / q[..., 2:3]


def generate_sequence(
    board: CalibrationBoard | None = None,
    motion: SyntheticMotion | None = None,
    duration_s: float = 1.0,
    width: int = 346,
    height: int = 260,
    t0_ns: int = 1_000_000_000,
    segment_s: float = 2e-3,
    jitter_s: float = 5e-5,
    burst_prob: float = 0.3,
    noise_rate_hz: float = 0.05,
    seed: int = 0,
    name: str = "synthetic_events",
    edge_lead_px: tuple[float, float] = (0.0, 0.0),
) -> SyntheticSequence:
    """Events of a moving circle-grid board with exact disc-centre ground truth.

    Args:
        board: circle grid (default 4x11 asymmetric, 5 cm, radius rate 2.5, as the eKalibr datasets).
        motion: board motion (default ``SyntheticMotion()``: ~250 px/s circular translation).
        duration_s: stream length, seconds.
        width, height: sensor size (default DAVIS346).
        t0_ns: stamp of the first instant.
        segment_s: length of the piecewise-linear segments of the pixel-to-board map.
        jitter_s: std of the Gaussian timestamp noise, seconds.
        burst_prob: probability that a crossing emits a second same-polarity event 0.2-3 ms later.
        noise_rate_hz: background-activity noise per pixel, events/s.
        seed: RNG seed.
        edge_lead_px: (a, b): a pixel fires when a disc's boundary is still a px (entering, darkening) or already
            b px (leaving, brightening) from its centre, i.e. the leading edge is seen at radius R + a and the
            trailing one at R - b, as a DVS does (``ekalibr_torch.events._fit``); (0, 0): crossings of the pixel
            centre.

    Returns:
        SyntheticSequence with the (time-sorted) events and ground-truth accessors.
    """
    board = board or CalibrationBoard(BoardType.ASYMMETRIC_GRID, 4, 11, 0.05, 2.5)
    motion = motion or SyntheticMotion()
    rng = np.random.default_rng(seed)
    pts = board.points()[:, :2]
    bc = 0.5 * (pts.min(0) + pts.max(0))
    R = board.radius
    n_seg = int(np.ceil(duration_s / segment_s))
    t_knots = np.arange(n_seg + 1) * segment_s
    Hs = _homography(motion, bc, t_knots)
    Hinv = np.linalg.inv(Hs)
    centers_img = _project(Hs, pts)  # (n_seg+1, P, 2)
    speed = np.linalg.norm(np.diff(centers_img, axis=0), axis=-1).max() if n_seg else 0.0
    scale_max = motion.px_per_m * (1 + abs(motion.scale_amp)) * (1 + abs(motion.aniso)) * 1.1
    half = int(np.ceil(R * scale_max + speed + 1.5))
    scale_min = motion.px_per_m * (1 - abs(motion.scale_amp)) * 0.8
    r_lo = R * motion.px_per_m * (1 - abs(motion.scale_amp)) * (1 - abs(motion.aniso)) * 0.85 - speed - 1.5
    r_hi = R * scale_max + speed + 1.5
    dq_max = 1.5 * speed / scale_min + 1e-4  # board-frame motion of a pixel within one segment, metres
    lead_a, lead_b = (float(v) / motion.px_per_m for v in edge_lead_px)  # board metres (approximately)
    dq_max += max(abs(lead_a), abs(lead_b))
    off = np.arange(-half, half + 1)
    oy, ox = np.meshgrid(off, off, indexing="ij")
    ox, oy = ox.ravel(), oy.ravel()

    xs, ys, ts, ps = [], [], [], []
    chunk = 16
    for j0 in range(0, n_seg, chunk):
        j = np.arange(j0, min(j0 + chunk, n_seg))
        base = np.rint(centers_img[j]).astype(np.int64)  # (J, P, 2)
        px = base[..., 0:1] + ox  # (J, P, B)
        py = base[..., 1:2] + oy
        dimg = np.hypot(px - centers_img[j][..., 0:1], py - centers_img[j][..., 1:2])
        inside = (px >= 0) & (px < width) & (py >= 0) & (py < height) & (dimg >= r_lo) & (dimg <= r_hi)
        jj, kk, bb = np.nonzero(inside)
        X = px[jj, kk, bb].astype(np.float64)
        Y = py[jj, kk, bb].astype(np.float64)
        seg = j[jj]

        def board_coords(Hi):
            q = Hi[:, :, 0] * X[:, None] + Hi[:, :, 1] * Y[:, None] + Hi[:, :, 2]
            return q[:, :2] / q[:, 2:3]

        q0 = board_coords(Hinv[seg])
        w = q0 - pts[kk]
        # only pixels near the disc boundary can cross it within one segment
        ring = np.abs(np.sqrt((w * w).sum(1)) - R) <= dq_max
        X, Y, seg, kk, q0, w = X[ring], Y[ring], seg[ring], kk[ring], q0[ring], w[ring]
        q1 = board_coords(Hinv[seg + 1])
        d = q1 - q0
        a = (d * d).sum(1)
        b = 2.0 * (w * d).sum(1)
        a_safe = np.where(a > 0, a, 1.0)
        for sign, pol, r_cross in ((-1.0, False, R + lead_a), (1.0, True, R - lead_b)):  # entering: negative
            c = (w * w).sum(1) - r_cross * r_cross
            disc = b * b - 4 * a * c
            ok = (disc > 0) & (a > 0)
            sq = np.sqrt(np.where(ok, disc, 0.0))
            u = (-b + sign * sq) / (2 * a_safe)
            hit = ok & (u >= 0) & (u < 1)
            t_hit = t_knots[seg[hit]] + u[hit] * segment_s
            xs.append(X[hit])
            ys.append(Y[hit])
            ts.append(t_hit)
            ps.append(np.full(int(hit.sum()), pol))
    x = np.concatenate(xs) if xs else np.zeros(0)
    y = np.concatenate(ys) if ys else np.zeros(0)
    t = np.concatenate(ts) if ts else np.zeros(0)
    p = np.concatenate(ps) if ps else np.zeros(0, bool)
    t = t + rng.normal(0.0, jitter_s, t.shape)
    # bursts: a second same-polarity event shortly after the first (suppressed by the refractory rule)
    burst = rng.random(t.shape[0]) < burst_prob
    xb, yb, pb = x[burst], y[burst], p[burst]
    tb = t[burst] + rng.uniform(2e-4, 3e-3, int(burst.sum()))
    # background noise
    n_noise = rng.poisson(noise_rate_hz * width * height * duration_s)
    xn = rng.integers(0, width, n_noise).astype(np.float64)
    yn = rng.integers(0, height, n_noise).astype(np.float64)
    tn = rng.uniform(0, duration_s, n_noise)
    pn = rng.random(n_noise) < 0.5
    x = np.concatenate([x, xb, xn])
    y = np.concatenate([y, yb, yn])
    t = np.concatenate([t, tb, tn])
    p = np.concatenate([p, pb, pn])
    keep = (t >= 0) & (t < duration_s)
    x, y, t, p = x[keep], y[keep], t[keep], p[keep]
    t_ns = t0_ns + np.rint(t * 1e9).astype(np.int64)
    order = np.argsort(t_ns, kind="stable")
    ev = EventStream(x[order].astype(np.int16), y[order].astype(np.int16), t_ns[order], p[order], width, height, name)
    return SyntheticSequence(ev, board, motion, int(t0_ns), float(duration_s), bc)
