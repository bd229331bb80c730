"""Blinking-board front end: a still event camera watching a pattern that flashes on a monitor.

How most event-camera users get intrinsics: the board (chessboard or circle grid) is shown on a monitor and
switched on and off; a still camera sees every edge of the pattern fire at each switch, so an accumulation of
one still period is an image of the board. Steps:

1. **Blink period** from the event rate: the rate in ``bin_ms`` bins, its autocorrelation, the first lag in
   [min_period_ms, max_period_ms] whose peak reaches ``0.5`` of the largest one (the fundamental, not a
   multiple), refined by a parabola through the peak; the signed (ON - OFF) rate's period where it is twice
   that (ON and OFF bursts apart: the full cycle). ``period_ms`` fixes it instead.
2. **Period images**: ON and OFF counts per pixel for every period; period boundaries at the phase of
   lowest mean rate, so no switch is cut in two.
3. **Still segments**: consecutive period images whose normalised cross-correlation exceeds
   ``still_correlation`` belong to one segment; a drop (the camera moved) or a period with few events (under
   a quarter of the 90th percentile: a gap, the recording's cut ends) ends it; segments of fewer than ``min_periods`` periods are dropped. One view per
   segment, accumulated polarity-aware: ``min(sum ON, sum OFF)`` per pixel -- a pixel on the flashing pattern
   fires both polarities (on and off switch), background noise, hot pixels and moving edges mostly one.
4. **Board detection** on the view image: normalised to its 99th percentile, non-local-means denoised, divided
   by a local maximum (uneven monitor brightness / sensor response), upsampled to at least
   ``min_detect_size`` pixels, then ``frames.detect_points`` (OpenCV, sub-pixel) on the image and on its
   inverse (a flashing chessboard is bright squares on a dark surround; inverted it is a printed board on
   white paper). Chessboards that are not whole in view (``partial_chessboards``): the largest sub-grid of
   at least ``min_partial_fraction`` of the corners found by OpenCV. A chessboard is translation invariant
   and a mirrored or rotated labelling of a planar grid is a rotation of the board frame, so a sub-grid of
   m x n corners with ids ``r * cols + c`` (r < n, c < m) is an exact, if partial, view for intrinsics
   (``complete = False``: not for extrinsics, which need the physical board frame). Every chessboard
   detection must pass a saddle test (:func:`saddle_contrast`): OpenCV's search for a smaller pattern can
   return a row of points along the board's outer edge, which has no alternating squares.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ekalibr_torch.data import BoardType, CalibrationBoard, EventStream, GridDetections
from ekalibr_torch.errors import ConfigError, UnobservableError


@dataclass(frozen=True)
class BlinkingConfig:
    """Settings of :func:`extract_blinking_views`.

    Attributes:
        period_ms: the blink period (one on + off cycle) when known; None: from the event rate.
        bin_ms: event-rate bin for the period search.
        min_period_ms, max_period_ms: the period search range.
        still_correlation: NCC of consecutive period images above which the camera is still.
        min_periods: fewer periods in a still segment drop it.
        max_gap_s: a pause without events longer than this splits the stream into runs treated separately
            (recordings joined one after the other, a paused camera).
        min_detect_size: the view image is upsampled until its smaller side has at least this many pixels.
        denoise_h: strength of cv2.fastNlMeansDenoising on the 8-bit view image (0 = off).
        partial_chessboards: accept the largest chessboard sub-grid when the whole board is not found.
        min_partial_fraction: smallest sub-grid kept, as a fraction of the board's corners.
        min_saddle_contrast: chessboards: at most 10 % of the detected corners, and no row or column on
            average, may have a lower contrast of alternating squares around them (:func:`saddle_contrast`).
        keep_images: keep the view images (uint8) in the diagnostics.
    """

    period_ms: float | None = None
    bin_ms: float = 1.0
    min_period_ms: float = 4.0
    max_period_ms: float = 500.0
    still_correlation: float = 0.6
    min_periods: int = 1
    max_gap_s: float = 0.25
    min_detect_size: int = 360
    denoise_h: float = 15.0
    partial_chessboards: bool = True
    min_partial_fraction: float = 0.5
    min_saddle_contrast: float = 0.15
    keep_images: bool = False

    def __post_init__(self) -> None:
        if self.period_ms is not None and not float(self.period_ms) > 0:
            raise ConfigError(f"blinking.period_ms must be > 0 ms or None, got {self.period_ms}")
        if not 0 < float(self.bin_ms) <= float(self.min_period_ms) < float(self.max_period_ms):
            raise ConfigError("blinking: need 0 < bin_ms <= min_period_ms < max_period_ms, got "
                              f"{self.bin_ms}, {self.min_period_ms}, {self.max_period_ms}")
        if not -1 <= float(self.still_correlation) < 1:
            raise ConfigError(f"blinking.still_correlation must be in [-1, 1), got {self.still_correlation}")
        if int(self.min_periods) < 1:
            raise ConfigError(f"blinking.min_periods must be >= 1, got {self.min_periods}")
        if not float(self.max_gap_s) * 1e3 > float(self.max_period_ms) / 4:
            raise ConfigError(f"blinking.max_gap_s must exceed a quarter of max_period_ms, got {self.max_gap_s} s")
        if not 0 < float(self.min_partial_fraction) <= 1:
            raise ConfigError(f"blinking.min_partial_fraction must be in (0, 1], got {self.min_partial_fraction}")


@dataclass
class BlinkingDiagnostics:
    """What the blinking front end saw: the period, the segments, and per view whether the board was found."""

    period_ms: float = float("nan")
    num_events: int = 0
    num_periods: int = 0
    segments: list = field(default_factory=list)  # [(t_begin_ns, t_end_ns, periods)]
    found: list = field(default_factory=list)  # per segment: "complete", "partial m x n", or "not found"
    images: list = field(default_factory=list)  # per segment: uint8 view image (keep_images)
    messages: list = field(default_factory=list)


def _rate_period_bins(rate: np.ndarray, lo: int, hi: int) -> tuple[float, float]:
    """(period in bins, autocorrelation peak) of a rate signal: the first autocorrelation peak in [lo, hi)
    reaching half the largest one (the fundamental, not a multiple), refined by a parabola; (nan, 0) if none."""
    rate = rate - rate.mean()
    if not np.any(rate):
        return float("nan"), 0.0
    n = len(rate)
    spec = np.fft.rfft(rate, 2 * n)
    ac = np.fft.irfft(spec * np.conj(spec))[:hi + 1]
    ac /= ac[0]
    peaks = [k for k in range(lo, hi) if ac[k] >= ac[k - 1] and ac[k] >= ac[k + 1] and ac[k] > 0]
    if not peaks:
        return float("nan"), 0.0
    best = max(ac[k] for k in peaks)
    k = next(k for k in peaks if ac[k] >= 0.5 * best)
    a, b, c = ac[k - 1], ac[k], ac[k + 1]
    den = a - 2 * b + c
    return k + (0.5 * (a - c) / den if den < 0 else 0.0), float(best)


def blink_period_ns(t_ns: np.ndarray, cfg: BlinkingConfig = BlinkingConfig(), polarity: np.ndarray | None = None) -> int:
    """The blink period (pattern on + off) of an event stream from the autocorrelation of its event rate.

    The total rate peaks at both switches; where the ON and OFF bursts are separate (a slow blink) the
    signed rate (ON - OFF, with ``polarity``) has twice that period, the full cycle, and is taken.

    Args:
        t_ns: (N,) int64 sorted event stamps.
        polarity: optional (N,) bool.

    Raises:
        UnobservableError: the recording is shorter than two periods or its rate shows no periodicity.
    """
    if cfg.period_ms is not None:
        return int(round(float(cfg.period_ms) * 1e6))
    bin_ns = float(cfg.bin_ms) * 1e6
    if len(t_ns) < 2:
        raise UnobservableError("blinking front end: fewer than 2 events")
    b = ((t_ns - t_ns[0]) // int(bin_ns)).astype(np.int64)
    n = int(b[-1]) + 1
    lo = max(1, int(math.floor(cfg.min_period_ms / cfg.bin_ms)))
    hi = min(n // 2 + 1, int(math.ceil(cfg.max_period_ms / cfg.bin_ms)) + 1)
    if hi <= lo + 2:
        raise UnobservableError(f"blinking front end: {n * cfg.bin_ms:.0f} ms of events is too short to find a "
                                f"blink period >= {cfg.min_period_ms} ms (need two periods)")
    k_tot, best = _rate_period_bins(np.bincount(b, minlength=n).astype(np.float64), lo, hi)
    if not best >= 0.2:
        raise UnobservableError(f"blinking front end: the event rate is not periodic in [{cfg.min_period_ms}, "
                                f"{cfg.max_period_ms}] ms (autocorrelation peak {best:.2f} < 0.2; is the camera "
                                "still and the pattern flashing?)")
    k = k_tot
    if polarity is not None:
        sign = np.where(np.asarray(polarity, bool), 1.0, -1.0)
        k_sgn, best_sgn = _rate_period_bins(np.bincount(b, weights=sign, minlength=n), lo, hi)
        if best_sgn >= 0.2 and abs(k_sgn / k_tot - 2.0) < 0.1:
            k = k_sgn
    return int(round(k * bin_ns))


def period_images(ev: EventStream, period_ns: int, bin_ms: float = 1.0):
    """ON and OFF event counts of every blink period.

    Returns:
        on, off (K, H, W) float32 counts, t_begin_ns (K,) int64 (period k spans [t_begin, t_begin + period)),
        events (K,) int64 events per period.
    """
    t = ev.t_ns - ev.t_ns[0]
    # the phase of lowest mean rate: boundaries there do not split a switch
    nb = max(4, int(round(period_ns / (bin_ms * 1e6))))
    phase = ((t % period_ns) * nb // period_ns).astype(np.int64)
    prof = np.bincount(phase, minlength=nb)
    t0 = int(ev.t_ns[0]) + int(np.argmin(prof)) * period_ns // nb - period_ns
    k = ((ev.t_ns - t0) // period_ns).astype(np.int64)
    K = int(k.max()) + 1
    H, W = int(ev.height), int(ev.width)
    pix = ev.y.astype(np.int64) * W + ev.x.astype(np.int64)
    pol = ev.polarity.astype(bool)
    on = np.bincount(k[pol] * (H * W) + pix[pol], minlength=K * H * W).reshape(K, H, W).astype(np.float32)
    off = np.bincount(k[~pol] * (H * W) + pix[~pol], minlength=K * H * W).reshape(K, H, W).astype(np.float32)
    return on, off, t0 + np.arange(K, dtype=np.int64) * period_ns, np.bincount(k, minlength=K)


def still_segments(on: np.ndarray, off: np.ndarray, counts: np.ndarray, cfg: BlinkingConfig) -> list[tuple[int, int]]:
    """[(k_begin, k_end)) runs of consecutive still periods.

    Still: the NCC of consecutive period images (ON + OFF, blurred by 2 px against shot noise) above
    ``still_correlation``. Periods with fewer than half the median events (the recording's cut ends, gaps)
    end a segment and are left out.
    """
    K = on.shape[0]
    flat = np.stack([cv2.GaussianBlur(a, (0, 0), 2.0) for a in on + off]).reshape(K, -1).astype(np.float64)
    flat -= flat.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(flat, axis=1)
    # gaps (the camera moving between views, noise only) and the cut ends have far fewer events
    active = (counts >= 0.25 * np.percentile(counts, 90)) & (norm > 0)
    segs, start = [], None
    for k in range(K):
        if not active[k]:
            if start is not None:
                segs.append((start, k))
            start = None
        elif start is None:
            start = k
        elif float(flat[k] @ flat[k - 1] / (norm[k] * norm[k - 1])) < cfg.still_correlation:
            segs.append((start, k))
            start = k
    if start is not None:
        segs.append((start, K))
    return [(a, b) for a, b in segs if b - a >= int(cfg.min_periods)]


def segment_image(on: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Polarity-aware accumulation of a still segment's periods (K, H, W): ``min(sum ON, sum OFF)`` per pixel.

    A pixel on the flashing pattern fires both polarities (at the on and at the off switch) in equal
    numbers, while background noise, hot pixels and the edges of anything moving give mostly one polarity.
    """
    return np.minimum(on.sum(axis=0), off.sum(axis=0))


def view_image(acc: np.ndarray, cfg: BlinkingConfig) -> tuple[np.ndarray, int]:
    """The detector's image of one still segment: (uint8 image upsampled by ``up``, up)."""
    hi = float(np.percentile(acc[acc > 0], 99)) if np.any(acc > 0) else 1.0
    img = np.clip(acc * (255.0 / max(hi, 1e-9)), 0, 255).astype(np.uint8)
    if cfg.denoise_h > 0:
        img = cv2.fastNlMeansDenoising(img, None, float(cfg.denoise_h), 5, 11)
    # divide by a local maximum: evens out monitor brightness and the sensor's uneven response
    k = max(5, int(round(min(img.shape) / 12)) | 1)
    f = img.astype(np.float32)
    m = cv2.GaussianBlur(cv2.dilate(f, np.ones((k, k), np.uint8)), (0, 0), k / 3.0)
    img = np.clip(f / np.maximum(m, 0.15 * max(float(f.max()), 1.0)) * 255.0, 0, 255).astype(np.uint8)
    up = max(1, int(math.ceil(cfg.min_detect_size / min(img.shape))))
    if up > 1:
        img = cv2.resize(img, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC)
    return img, up


def _sub_boards(board: CalibrationBoard, min_fraction: float):
    """Chessboard sub-grids (m, n) with m <= cols, n <= rows, largest first, >= min_fraction of the corners."""
    P = board.num_points
    sizes = [(m, n) for m in range(board.cols, 2, -1) for n in range(board.rows, 2, -1)
             if (m, n) != (board.cols, board.rows) and m * n >= min_fraction * P]
    return sorted(sizes, key=lambda s: -s[0] * s[1])


def saddle_contrast(img: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Chessboard check of a detected corner lattice: per corner, the alternation of the four squares around it.

    Args:
        img: (H, W) uint8 image the corners were found in.
        grid: (n, m, 2) corner pixels of an m x n lattice (row by row).

    Returns:
        (n, m) ``(-1)^(r+c) min(I++ - I+-, I++ - I-+, I-- - I+-, I-- - I-+) / 255`` (up to one global sign) at
        the four square centres ``corner +- e_c / 2 +- e_r / 2`` (e_c, e_r: the lattice steps along a row and
        down a column): near 1 on a true chessboard, near 0 on a
        row of points along the board's outer edge (dark squares on a dark surround), which OpenCV's
        sub-grid search can return.
    """
    e_c = np.gradient(grid, axis=1)
    e_r = np.gradient(grid, axis=0)
    f = img.astype(np.float32)

    def at(q):
        q = q.reshape(-1, 2).astype(np.float32)
        return cv2.remap(f, q[:, :1], q[:, 1:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(
            grid.shape[:2])

    pp, mm = at(grid + 0.5 * (e_c + e_r)), at(grid - 0.5 * (e_c + e_r))
    pm, mp = at(grid + 0.5 * (e_c - e_r)), at(grid - 0.5 * (e_c - e_r))
    n, m = grid.shape[:2]
    parity = 1.0 - 2.0 * (np.add.outer(np.arange(n), np.arange(m)) % 2)  # the colours swap corner to corner
    # a same-coloured diagonal pair against the other pair: all four differences (an edge row, whose outer
    # squares are both the dark surround, fails two of them)
    d = np.stack([pp - pm, pp - mp, mm - pm, mm - mp]) * parity
    sign = np.sign(np.median(d))
    return sign * (sign * d).min(axis=0) / 255.0


def _is_chessboard(img: np.ndarray, pix: np.ndarray, m: int, n: int, min_contrast: float) -> bool:
    """At most 10 % of the corners below ``min_contrast`` and every row and column of the lattice above it on
    average (a few weak corners on an unevenly lit board pass; a spurious row along the board's edge does not)."""
    c = saddle_contrast(img, pix.reshape(n, m, 2))
    c = c * np.sign(np.median(c))
    return bool((c < min_contrast).mean() <= 0.1 and c.mean(axis=1).min() > min_contrast
                and c.mean(axis=0).min() > min_contrast)


def detect_in_view(img: np.ndarray, up: int, board: CalibrationBoard, cfg: BlinkingConfig):
    """Board points in an upsampled view image.

    Returns:
        (pixels (P, 2) in original-sensor pixels, invalid -1; valid (P,); label) or None.
    """
    from ekalibr_torch.frames import detect_points

    def back(uv):  # upsampled pixel centres -> sensor pixel centres
        return (uv + 0.5) / up - 0.5

    chess = board.type == BoardType.CHESSBOARD
    for cand in (255 - img, img):
        got = detect_points(cand, board)
        if got is not None and (not chess or _is_chessboard(img, got[0], board.cols, board.rows,
                                                            cfg.min_saddle_contrast)):
            pix, valid = got
            pix = np.where(valid[:, None], back(pix), -1.0)
            return pix, valid, "complete" if valid.all() else f"partial {int(valid.sum())} points"
    if board.type != BoardType.CHESSBOARD or not cfg.partial_chessboards:
        return None
    for m, n in _sub_boards(board, cfg.min_partial_fraction):
        sub = CalibrationBoard(BoardType.CHESSBOARD, m, n, board.spacing)
        for cand in (255 - img, img):
            got = detect_points(cand, sub)
            pts = got[0] if got is not None else _sb_exhaustive(cand, m, n)
            if pts is None or not _is_chessboard(img, pts, m, n, cfg.min_saddle_contrast):
                continue
            ids = (np.arange(n)[:, None] * board.cols + np.arange(m)[None, :]).ravel()
            pix = np.full((board.num_points, 2), -1.0)
            valid = np.zeros(board.num_points, bool)
            pix[ids] = back(pts)
            valid[ids] = True
            return pix, valid, f"partial {m} x {n}"
    return None


def _sb_exhaustive(img: np.ndarray, m: int, n: int) -> np.ndarray | None:
    """OpenCV's sector-based detector in its exhaustive, sub-pixel-accurate setting (slower; the last try)."""
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    try:
        ok, corners = cv2.findChessboardCornersSB(img, (m, n), flags=flags)
    except cv2.error:
        return None
    return corners.reshape(-1, 2).astype(np.float64) if ok and corners is not None else None


def extract_blinking_views(events: EventStream, board: CalibrationBoard,
                           config: BlinkingConfig | None = None) -> tuple[GridDetections, BlinkingDiagnostics]:
    """Board views of a still event camera watching a flashing pattern: one view per still segment.

    Args:
        events: one camera's events (several recordings may be concatenated with gaps between them).
        board: chessboard or circle grid shown on the monitor (AprilGrid / ChArUco work too where their
            detector finds them in the accumulated image).
        config: BlinkingConfig.

    Returns:
        GridDetections (one observation per still segment where the board was found, stamp = the segment's
        middle; partial chessboard sub-grids have ``complete = False``) and BlinkingDiagnostics.

    Raises:
        UnobservableError: no blink period in the event rate.
    """
    cfg = config or BlinkingConfig()
    diag = BlinkingDiagnostics(num_events=len(events))
    P = board.num_points
    empty = GridDetections(np.zeros(0, np.int64), np.zeros((0, P, 2)), np.zeros((0, P), bool), board.points(),
                           events.width, events.height, events.name, np.zeros(0, bool))
    if len(events) == 0:
        diag.messages.append("no events")
        return empty, diag
    # recordings joined with pauses between them (or a paused camera): each run of events on its own
    cut = np.nonzero(np.diff(events.t_ns) > int(cfg.max_gap_s * 1e9))[0] + 1
    bounds = np.r_[0, cut, len(events)]
    ts, pix, val, periods = [], [], [], []
    for i0, i1 in zip(bounds[:-1], bounds[1:]):
        chunk = events.slice_time(int(events.t_ns[i0]), int(events.t_ns[i1 - 1]) + 1)
        try:
            period = blink_period_ns(chunk.t_ns, cfg, chunk.polarity)
        except UnobservableError as exc:
            if len(bounds) == 2:
                raise
            diag.messages.append(f"events {i0}..{i1}: {exc}")
            continue
        periods.append(period / 1e6)
        on, off, t_begin, counts = period_images(chunk, period, cfg.bin_ms)
        diag.num_periods += int(on.shape[0])
        for a, b in still_segments(on, off, counts, cfg):
            acc = segment_image(on[a:b], off[a:b])
            img, up = view_image(acc, cfg)
            got = detect_in_view(img, up, board, cfg)
            t0, t1 = int(t_begin[a]), int(t_begin[b - 1]) + period
            diag.segments.append((t0, t1, b - a))
            diag.found.append(got[2] if got is not None else "not found")
            if cfg.keep_images:
                diag.images.append(img)
            if got is not None:
                ts.append((t0 + t1) // 2)
                pix.append(got[0])
                val.append(got[1])
    diag.period_ms = float(np.median(periods)) if periods else float("nan")
    n_found = len(ts)
    diag.messages.append(f"blink period {diag.period_ms:.2f} ms (median of {len(periods)} event runs), "
                         f"{diag.num_periods} periods, "
                         f"{len(diag.segments)} still segments, board found in {n_found} "
                         f"({sum(f == 'complete' for f in diag.found)} complete)")
    if not n_found:
        return empty, diag
    valid = np.stack(val)
    return GridDetections(np.asarray(ts, np.int64), np.stack(pix), valid, board.points(), events.width,
                          events.height, events.name, valid.all(axis=1)), diag
