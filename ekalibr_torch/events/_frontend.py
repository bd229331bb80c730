"""The event front end: raw events -> board observations (pipeline.md §2.1-2.9).

Stages per extraction window (one every ``decay_s`` of event time, after ``start_delay_s``):
SAE with refractory rule -> normal flows (batched RANSAC plane fits) -> per-polarity dilation clustering ->
RUN/CHASE/OTHER classification -> cluster pairing -> pixel-unique pair events. Then, across all windows at once:
batched time-varying circle fits -> radius and overlap filters -> grid recognition per window
(``cv2.findCirclesGrid`` on the point set) -> incomplete-grid tracking -> batched time-varying ellipse
refinement of every grid circle -> ``GridDetections`` with centre, centre velocity and event span per point.

Windows go through normal flows, clustering and pair events in batches of ``window_batch`` (their time surfaces
stacked in one image); pairing runs per window. The ellipse refinement models the edge offset between the
leading and trailing arcs of a moving disc (``ekalibr_torch.events._fit``), estimated once per stream.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from ekalibr_torch.data import CalibrationBoard, EventStream, GridDetections
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.events._clusters import Clusters, cluster_flows, gather_pair_events, match_clusters
from ekalibr_torch.events._config import FrontEndConfig, FrontEndDiagnostics, WindowImages, WindowStatus
from ekalibr_torch.events._curvature import correct_curvature, line_end_alpha, pair_time_stats
from ekalibr_torch._threads import torch_threads
from ekalibr_torch.events._fit import fit_circles_grouped, fit_ellipses_grouped, gather_groups
from ekalibr_torch.events._grid import drop_overlapping, find_grid_in_points, match_to_prediction
from ekalibr_torch.events._normal_flow import estimate_normal_flows
from ekalibr_torch.events._sae import (NO_EVENT, SurfaceOfActiveEvents, decayed_surface, refractory_mask,
                                      trigger_indices)
from ekalibr_torch.events._tracking import track_incomplete

# A time-varying circle has 6 parameters (centre, centre velocity, root radius and its rate): a pair with fewer
# events leaves its fit underdetermined (our threshold; eKalibr hands Ceres whatever the pair has)
MIN_CIRCLE_FIT_EVENTS = 6
# columns of the fit results: fit_circles (cx, cy, r_root, vx, vy, r_root_rate), fit_ellipses (..., e)
_CIRCLE_COLS, _ELLIPSE_COLS, _ELLIPSE_EDGE_COL = 6, 10, 9
# a refined ellipse whose centre lies more than max(2 px, r / 2) from its circle's diverged (the circle is kept):
# both fit the same events and agree to a fraction of a pixel when they converge
_MAX_REFINE_SHIFT_PX, _MAX_REFINE_SHIFT_RADII = 2.0, 0.5
# observations farther apart than this many extraction periods are not neighbours of the curvature correction:
# consecutive windows are one period apart; 1.5 tolerates the trigger jitter (a trigger is the first event after
# its target time), not a missed window
_CURVATURE_MAX_GAP_PERIODS = 1.5


@dataclass
class _PairSet:
    """Pair events of all windows, concatenated (pair ids are global)."""

    window: np.ndarray  # (Q,) window of each pair
    center0: np.ndarray  # (Q, 2)
    radius0: np.ndarray  # (Q,)
    ev_pair: np.ndarray  # (E,) sorted ascending
    ev_x: np.ndarray
    ev_y: np.ndarray
    ev_t: np.ndarray  # seconds from the window's trigger time
    ev_s: np.ndarray  # (E,) int8 side: +1 RUN cluster (leading edge), -1 CHASE cluster (trailing edge)


def _empty_detections(events: EventStream, board: CalibrationBoard) -> GridDetections:
    P = board.num_points
    return GridDetections(np.zeros(0, np.int64), np.zeros((0, P, 2)), np.zeros((0, P), bool), board.points(),
                          events.width, events.height, events.name, np.zeros(0, bool), np.zeros((0, P, 2)),
                          np.zeros((0, 2), np.int64))


def _fit_pairs(fit, groups_sel: np.ndarray, ps: _PairSet, extra: np.ndarray | None, config: FrontEndConfig,
                   width_out: int, iterations: int, **fit_kw):
    """Run the grouped ``fit`` (``fit_circles_grouped`` / ``fit_ellipses_grouped``) on the pairs ``groups_sel``
    (global ids), at most ``max_fit_events`` / ``max_circle_fit_events`` events per pair."""
    if groups_sel.shape[0] == 0:
        return np.full((0, width_out), np.nan)
    cap = config.max_fit_events if extra is not None else config.max_circle_fit_events
    starts = np.searchsorted(ps.ev_pair, np.arange(ps.window.shape[0] + 1))  # ev_pair is sorted
    start, x, y, t, side = gather_groups(starts, groups_sel, cap, ps.ev_x, ps.ev_y, ps.ev_t, ps.ev_s)
    common = dict(device=config.device, threads=config.fit_threads, chunk=config.fit_chunk)
    with torch_threads(config.fit_threads):
        if extra is None:
            return fit(start, x, y, t, ps.center0[groups_sel], ps.radius0[groups_sel],
                       config.point_to_circle_dist_thd_px, iterations, **common)
        kw = dict(fit_kw)
        if "side" in kw:
            kw["side"] = side
        huber = (config.ellipse_huber_px if kw.get("model", "radial") == "radial"
                 else config.point_to_circle_dist_thd_px)
        return fit(start, x, y, t, extra, huber, iterations, **common, **kw)


def _estimate_edge_offset(uq: np.ndarray, ps: _PairSet, circles: np.ndarray, config: FrontEndConfig) -> float:
    """Edge offset e of the stream: median of per-ellipse estimates on (at most) ``edge_offset_circles``
    ellipses evenly spread over the stream (e is a property of the sensor and the board contrast)."""
    n = min(uq.shape[0], int(config.edge_offset_circles))
    sub = uq[np.linspace(0, uq.shape[0] - 1, n).round().astype(np.int64)] if n < uq.shape[0] else uq
    ell = _fit_pairs(fit_ellipses_grouped, sub, ps, circles[sub], config, _ELLIPSE_COLS, config.ellipse_fit_iterations,
                         side=True, edge_offset=None, model="radial", grazing_px=config.edge_offset_grazing_px)
    e = ell[:, _ELLIPSE_EDGE_COL]
    e = e[np.isfinite(e)]
    return float(np.median(e)) if e.shape[0] else 0.0


def extract_grids(events: EventStream, board: CalibrationBoard, config: FrontEndConfig | None = None,
                  progress=None) -> tuple[GridDetections, FrontEndDiagnostics]:
    """Extract circle-grid observations from raw events (eKalibr's event front end).

    Args:
        events: the event stream of one camera (time-sorted, in-bounds: guaranteed by ``EventStream``).
        board: the circle grid in view (asymmetric or symmetric).
        config: front-end parameters (default ``FrontEndConfig()``, eKalibr's defaults).
        progress: optional ``f(windows_done, windows_total)`` called after every batch of extraction windows.

    Returns:
        (detections, diagnostics). ``detections`` holds one observation per extraction window in which the
        full grid was recognised (``complete``) or an incomplete grid was tracked; for every valid point the
        time-varying ellipse centre at ``t_ns`` (pixels), its velocity (``center_velocity``, px/s) and the
        span of the events behind the observation (``span_ns``). Never raises on data (empty stream, no
        board, wrong board size): it returns zero observations and says why in ``diagnostics.messages``.

    Raises:
        ConfigError: ``board`` is a chessboard (events see circle grids only).
    """
    config = config or FrontEndConfig()
    if not board.is_circle_grid:
        raise ConfigError("extract_grids: board.type must be a circle grid for an event camera, got "
                          f"{board.type.value}")
    diag = FrontEndDiagnostics(num_events=len(events))
    diag.images = [] if config.keep_images else None
    diag.timings_s = {k: 0.0 for k in _STAGES}
    if len(events) == 0:
        diag.messages.append(f"{events.name}: the event stream is empty; no extraction window")
        return _empty_detections(events, board), diag
    with _timed(diag.timings_s, "sae"):
        acc, trig = _accepted_events_and_triggers(events, config, diag)
    G = trig.shape[0]
    if G == 0:
        diag.messages.append(
            f"{events.name}: the stream spans {(events.t_ns[-1] - events.t_ns[0]) * 1e-9:.3f} s, shorter than the "
            f"start delay {config.start_delay_s} s; no extraction window")
        return _empty_detections(events, board), diag
    img_pos: dict[int, int] = {}  # window index -> position in diag.images
    ps = _pair_events_of_windows(events, acc, trig, config, diag, img_pos, progress)
    with _timed(diag.timings_s, "circle_fit"):
        circ = _fit_pair_circles(ps, config)
    with _timed(diag.timings_s, "grid"):
        win_circles, complete, grid_ids = _recognise_grids(ps, circ, board, config, diag, img_pos)
    with _timed(diag.timings_s, "tracking"):
        tracked = _track_incomplete_grids(circ, win_circles, complete, grid_ids, config, diag)
    _set_window_status(diag, complete, tracked)
    if progress is not None:
        progress(G, G)
    sel = np.nonzero(tracked)[0]
    used = grid_ids[sel]  # (observations, P) global pair id of each board point, -1 where not valid
    with _timed(diag.timings_s, "ellipse_fit"):
        centers, vel = _refine_grid_ellipses(np.unique(used[used >= 0]), ps, circ, config, diag)
    _messages(diag, board, complete, tracked, events.name)
    if sel.shape[0] == 0:
        return _empty_detections(events, board), diag
    return _assemble_detections(events, board, config, diag, ps, circ, centers, vel, sel, used, complete), diag


_STAGES = ("sae", "normal_flow", "clusters", "circle_fit", "grid", "tracking", "ellipse_fit")


@contextmanager
def _timed(timings: dict[str, float], stage: str):
    """Add the wall time of the block to ``timings[stage]``."""
    tic = time.perf_counter()
    try:
        yield
    finally:
        timings[stage] += time.perf_counter() - tic


def _accepted_events_and_triggers(events: EventStream, config: FrontEndConfig, diag: FrontEndDiagnostics
                                  ) -> tuple[np.ndarray, np.ndarray]:
    """SAE refractory mask (N,) bool and trigger event indices (G,) (pipeline.md §2.1-2.2); sets the
    per-window diagnostics arrays."""
    W = int(events.width)
    acc = refractory_mask(events.x, events.y, events.t_ns, events.polarity, W, int(round(config.refractory_s * 1e9)))
    diag.num_accepted_events = int(acc.sum())
    trig = trigger_indices(events.t_ns, int(round(config.start_delay_s * 1e9)), config.decay_ns)
    G = trig.shape[0]
    diag.window_t_ns = events.t_ns[trig].copy()
    diag.num_flows = np.zeros(G, np.int64)
    diag.num_clusters = np.zeros(G, np.int64)
    diag.num_pairs = np.zeros(G, np.int64)
    diag.num_circles = np.zeros(G, np.int64)
    diag.window_status = np.full(G, WindowStatus.NO_GRID, np.int8)
    return acc, trig


def _tile_period(height: int, config: FrontEndConfig) -> int:
    """Rows between the stacked time surfaces of a window batch: the image height plus a blank gap wide enough
    that neither the dilation of the clustering nor a plane-fit window reaches the next image, rounded up to
    the seed lattice (2 ws) so that every image sees the same seed classes (``select_seeds``)."""
    gap = max(int(config.cluster_dilate_size), 2 * int(config.win_size_in_plane_fit)) + 1
    step = 2 * int(config.win_size_in_plane_fit)
    return -(-(height + gap) // step) * step


def _pair_events_of_windows(events: EventStream, acc: np.ndarray, trig: np.ndarray, config: FrontEndConfig,
                            diag: FrontEndDiagnostics, img_pos: dict[int, int], progress) -> _PairSet:
    """SAE -> normal flows -> clusters -> pairs -> pair events of every window (pipeline.md §2.2-2.6).

    Windows are processed in batches of ``window_batch``: their time surfaces (relative to their own trigger
    times) are stacked every ``_tile_period`` rows (blank rows between), so that normal flows, clustering and
    pair events run once per batch instead of once per window; pairing stays per window. Window k adds the
    accepted events in (trigger k-1, trigger k].
    """
    timings = diag.timings_s
    W, H = int(events.width), int(events.height)
    G = trig.shape[0]
    with _timed(timings, "sae"):
        acc_idx = np.nonzero(acc)[0]
        accepted = (events.x[acc_idx], events.y[acc_idx], events.t_ns[acc_idx], events.polarity[acc_idx])
        acc_end = np.searchsorted(acc_idx, trig, side="right")
    sae = SurfaceOfActiveEvents(W, H)
    rng = np.random.default_rng(config.seed)
    period = _tile_period(H, config)
    keep_every = int(config.keep_images_every)  # images of every `keep_every`-th window only (0.5-1 MB each)
    nb = max(1, int(config.window_batch))
    parts = _PairSetBuilder()
    a0 = 0
    for k0 in range(0, G, nb):
        if progress is not None and k0 > 0:
            progress(k0, G)
        ks = range(k0, min(G, k0 + nb))
        with _timed(timings, "sae"):
            T_all, pol_all, t_nows, a0 = _stacked_time_surfaces(sae, accepted, a0, acc_end, events.t_ns[trig], ks,
                                                                period)
        with _timed(timings, "normal_flow"):
            flows = estimate_normal_flows(T_all, 0, config.decay_ns, config.win_size_in_plane_fit,
                                          config.ransac_max_iterations, config.ransac_inlier_ratio_thd,
                                          config.event_to_plane_time_dist_thd_s, config.max_normal_flow_px_s, rng,
                                          tile_period=period, tile_height=H)
        with _timed(timings, "clusters"):
            keep_js = [j for j, k in enumerate(ks) if k % keep_every == 0] if diag.images is not None else []
            # the label image is for visualisation only: built only for batches holding a kept window
            cl = cluster_flows(flows, pol_all, config.cluster_dilate_size, config.valid_cluster_area_thd,
                               label_image=bool(keep_js))
            cl_win = (cl.center[:, 1] // period).astype(np.int64) if len(cl) else np.zeros(0, np.int64)
            fl_win = flows.xy[:, 1] // period
            pair_list = _pair_clusters_per_window(cl, cl_win, ks, config.circle_cluster_pair_dir_thd_deg, diag)
            diag.num_flows[k0:k0 + len(ks)] = np.bincount(fl_win, minlength=len(ks))[:len(ks)]
            parts.add_batch(flows, cl, pair_list, k0, period, W)
        for j in keep_js:
            img_pos[ks[j]] = len(diag.images)
            diag.images.append(_window_images(flows, fl_win, cl, cl_win, T_all, pol_all, j, ks[j], t_nows[j],
                                              period, H, config))
    return parts.build()


def _stacked_time_surfaces(sae: SurfaceOfActiveEvents, accepted: tuple, a0: int, acc_end: np.ndarray,
                           t_trig: np.ndarray, ks: range, period: int):
    """Insert each window's accepted events into ``sae`` and stack the trigger-relative time surfaces.

    Returns (T_all (nk * period, W) int64 ns relative to each window's trigger, ``NO_EVENT`` where empty,
    pol_all (nk * period, W) bool, trigger times (nk,), index of the next accepted event).
    """
    ax, ay, at, ap = accepted
    H, W = sae.height, sae.width
    nk = len(ks)
    T_all = np.full((nk * period, W), NO_EVENT, np.int64)
    pol_all = np.zeros((nk * period, W), bool)
    t_nows = []
    for j, k in enumerate(ks):
        a1 = int(acc_end[k])
        sae.update(ax[a0:a1], ay[a0:a1], at[a0:a1], ap[a0:a1])
        a0 = a1
        t_now = int(t_trig[k])
        t_nows.append(t_now)
        T, pol = sae.time_surface()
        tile = T_all[j * period:j * period + H]
        np.subtract(T, t_now, out=tile, where=T != NO_EVENT)
        pol_all[j * period:j * period + H] = pol
    return T_all, pol_all, t_nows, a0


def _pair_clusters_per_window(cl: Clusters, cl_win: np.ndarray, ks: range, dir_thd_deg: float,
                              diag: FrontEndDiagnostics) -> list[np.ndarray]:
    """(chase, run) cluster pairs of each window of the batch (batch cluster ids); records the counts.

    Per window: a batched version over the windows of a batch (padded distance blocks) was measured no faster
    (~90 clusters per window: the padding costs what the Python loop saves)."""
    pair_list = []
    for j, k in enumerate(ks):
        idx = np.nonzero(cl_win == j)[0]
        sub = Clusters(cl.flow_cluster[:0], cl.center[idx], cl.direction[idx], cl.polarity[idx], cl.kind[idx],
                       cl.label_image[:0, :0])
        pr = match_clusters(sub, dir_thd_deg)
        pair_list.append(idx[pr])
        diag.num_clusters[k] = idx.shape[0]
        diag.num_pairs[k] = pr.shape[0]
    return pair_list


class _PairSetBuilder:
    """Collects the pair events of window batches into one ``_PairSet`` (global pair ids, per-window rows)."""

    def __init__(self):
        self.win, self.c0, self.r0 = [], [], []
        self.evp, self.evx, self.evy, self.evt, self.evs = [], [], [], [], []
        self.n_pairs = 0

    def add_batch(self, flows, cl: Clusters, pair_list: list[np.ndarray], k0: int, period: int, width: int) -> None:
        pairs = np.concatenate(pair_list) if pair_list else np.zeros((0, 2), np.int64)
        pid, x, y, t, side = gather_pair_events(flows, cl, pairs, width)
        if not pairs.shape[0]:
            return
        pwin = np.repeat(np.arange(len(pair_list)), [len(p_) for p_ in pair_list])
        cc, cr = cl.center[pairs[:, 0]].copy(), cl.center[pairs[:, 1]].copy()
        cc[:, 1] -= pwin * period
        cr[:, 1] -= pwin * period
        # the initial circle of a pair (pipeline.md §2.7): centre midway between the two cluster centres,
        # radius half their distance
        self.win.append(k0 + pwin)
        self.c0.append(0.5 * (cc + cr))
        self.r0.append(0.5 * np.linalg.norm(cc - cr, axis=1))
        self.evp.append(pid + self.n_pairs)
        self.evx.append(x.astype(np.float32))  # integer pixels: exact in float32, half the memory
        self.evy.append((y - pwin[pid] * period).astype(np.float32))
        self.evt.append(t)
        self.evs.append((2 * side.astype(np.int8) - 1).astype(np.int8))
        self.n_pairs += pairs.shape[0]

    def build(self) -> _PairSet:
        def cat(lst, dt, shape=(0,)):
            return np.concatenate(lst) if lst else np.zeros(shape, dt)

        return _PairSet(cat(self.win, np.int64), cat(self.c0, np.float64, (0, 2)), cat(self.r0, np.float64),
                        cat(self.evp, np.int64), cat(self.evx, np.float32), cat(self.evy, np.float32),
                        cat(self.evt, np.float64), cat(self.evs, np.int8))


def _window_images(flows, fl_win: np.ndarray, cl: Clusters, cl_win: np.ndarray, T_all: np.ndarray,
                   pol_all: np.ndarray, j: int, k: int, t_now: int, period: int, H: int,
                   config: FrontEndConfig) -> WindowImages:
    """The visualisation images of window k (row j of its batch); circles are filled in by the grid stage."""
    fm = fl_win == j
    xy = flows.xy[fm].astype(np.float64)
    xy[:, 1] -= j * period
    fl = np.concatenate([xy, flows.nf[fm]], 1) if fm.any() else np.zeros((0, 4))
    idx = np.nonzero(cl_win == j)[0]
    lab = cl.label_image[j * period:j * period + H]
    lab = np.where(lab >= 0, np.searchsorted(idx, np.maximum(lab, 0)), -1).astype(np.int32)
    T_rel = T_all[j * period:j * period + H]
    return WindowImages(t_now, decayed_surface(T_rel, 0, config.decay_s), pol_all[j * period:j * period + H].copy(),
                        fl, lab, cl.kind[idx].copy(), np.zeros((0, 3)), False, window=k)


@dataclass
class _PairCircles:
    """Time-varying circle of every pair (Q rows, ``fit_circles`` layout, NaN where not fitted) and the event
    statistics the later stages use."""

    circles: np.ndarray  # (Q, 6)
    good: np.ndarray  # (Q,) fitted, finite, radii within [min_radius_px, max_radius_px]
    t_lo: np.ndarray  # (Q,) first and last event time, s from the window's trigger
    t_hi: np.ndarray
    t_mean: np.ndarray  # (Q,) mean event time
    r_mean: np.ndarray  # (Q,) radius at the mean event time, px
    time_stats: np.ndarray  # (6, Q) ``pair_time_stats`` of the pair events


def _fit_pair_circles(ps: _PairSet, config: FrontEndConfig) -> _PairCircles:
    """Batched time-varying circle fits over every pair of every window and eKalibr's radius test (§2.7)."""
    Q = ps.window.shape[0]
    counts = np.bincount(ps.ev_pair, minlength=Q)
    fit_ok = counts >= MIN_CIRCLE_FIT_EVENTS
    circ = _fit_pairs(fit_circles_grouped, np.nonzero(fit_ok)[0], ps, None, config, _CIRCLE_COLS,
                          config.circle_fit_iterations)
    circles = np.full((Q, _CIRCLE_COLS), np.nan)
    circles[fit_ok] = circ
    stats = pair_time_stats(ps.ev_pair, ps.ev_t, Q)
    t_lo, t_hi = stats[1], stats[2]
    t_mean = stats[3] / np.maximum(counts, 1)
    r_end = (circles[:, 2] + circles[:, 5] * t_hi) ** 2
    r_mean = (circles[:, 2] + circles[:, 5] * t_mean) ** 2
    good = (fit_ok & np.isfinite(circles).all(1) & (r_end >= config.min_radius_px) & (r_end <= config.max_radius_px)
            & (r_mean >= config.min_radius_px) & (r_mean <= config.max_radius_px))
    return _PairCircles(circles, good, t_lo, t_hi, t_mean, r_mean, stats)


def _recognise_grids(ps: _PairSet, circ: _PairCircles, board: CalibrationBoard, config: FrontEndConfig,
                     diag: FrontEndDiagnostics, img_pos: dict[int, int]
                     ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Per window: overlap filter, then the temporal prior or the grid finder (§2.8).

    Returns (global pair ids of the circles kept per window (G arrays), complete (G,) bool, grid_ids (G, P)
    global pair id of each board point of the complete grids, -1 elsewhere).
    """
    G, P = diag.num_windows, board.num_points
    win_circles: list[np.ndarray] = []
    complete = np.zeros(G, bool)
    grid_ids = np.full((G, P), -1, np.int64)
    n_prior = 0
    win_bounds = np.searchsorted(ps.window, np.arange(G + 1))  # pairs are stored window by window
    keep = drop_overlapping(circ.circles[:, 0:2], circ.r_mean, circ.good, win_bounds)
    for k in range(G):
        lo_k, hi_k = win_bounds[k], win_bounds[k + 1]
        ids = lo_k + np.nonzero(keep[lo_k:hi_k])[0]
        win_circles.append(ids)
        diag.num_circles[k] = ids.shape[0]
        if ids.shape[0] >= P:
            order = None
            if config.grid_prior and k > 0 and complete[k - 1]:
                prev = grid_ids[k - 1]
                dt_s = (diag.window_t_ns[k] - diag.window_t_ns[k - 1]) * 1e-9
                order = match_to_prediction(circ.circles[prev, 0:2] + circ.circles[prev, 3:5] * dt_s,
                                            circ.circles[ids, 0:2])
                n_prior += order is not None
            if order is None:
                order = find_grid_in_points(circ.circles[ids, 0:2], board)
            if order is not None:
                complete[k] = True
                grid_ids[k] = ids[order]
        if k in img_pos:
            im = diag.images[img_pos[k]]
            im.circles = np.concatenate([circ.circles[ids, 0:2], circ.r_mean[ids, None]], 1)
            im.grid_found = bool(complete[k])
    diag.num_grids_from_prior = int(n_prior)
    return win_circles, complete, grid_ids


def _track_incomplete_grids(circ: _PairCircles, win_circles: list[np.ndarray], complete: np.ndarray,
                            grid_ids: np.ndarray, config: FrontEndConfig, diag: FrontEndDiagnostics) -> np.ndarray:
    """Incomplete-grid tracking (§2.9): fills ``grid_ids`` of the tracked windows; returns tracked (G,) bool
    (complete or tracked)."""
    tracked = complete.copy()
    if not (config.track_incomplete and complete.any() and (~complete).any()):
        return tracked
    G, P = grid_ids.shape
    t_s = (diag.window_t_ns - diag.window_t_ns[0]) * 1e-9
    ordered = np.full((G, P, 2), -1.0)
    ordered[complete] = circ.circles[grid_ids[complete], 0:2]
    valid0 = complete[:, None] & np.ones((G, P), bool)
    cands = [circ.circles[ids, 0:2] for ids in win_circles]
    slot, tracked = track_incomplete(t_s, complete, ordered, valid0, cands)
    for k in np.nonzero(tracked & ~complete)[0]:
        s = slot[k]
        grid_ids[k] = np.where(s >= 0, win_circles[k][np.maximum(s, 0)], -1)
    return tracked


def _set_window_status(diag: FrontEndDiagnostics, complete: np.ndarray, tracked: np.ndarray) -> None:
    diag.window_status[complete] = WindowStatus.COMPLETE
    diag.window_status[tracked & ~complete] = WindowStatus.TRACKED
    incomplete_with_circles = (~complete) & (diag.num_circles > 0)
    diag.window_status[incomplete_with_circles & ~tracked] = WindowStatus.DROPPED
    diag.num_complete = int(complete.sum())
    diag.num_tracked = int((tracked & ~complete).sum())
    diag.num_dropped = int((incomplete_with_circles & ~tracked).sum())


def _refine_grid_ellipses(uq: np.ndarray, ps: _PairSet, circ: _PairCircles, config: FrontEndConfig,
                          diag: FrontEndDiagnostics) -> tuple[np.ndarray, np.ndarray]:
    """Time-varying ellipse refinement (§2.8) of the circles ``uq`` (global pair ids) used by an observation.

    Returns the centres (Q, 2) and centre velocities (Q, 2) of every pair: the ellipse's where it converged,
    the circle's elsewhere. Estimates the edge offset first when the radial model has none configured.
    """
    centers = circ.circles[:, 0:2].copy()
    vel = circ.circles[:, 3:5].copy()
    if not (config.refine_ellipses and uq.shape[0]):
        return centers, vel
    ell_kw = {}
    if config.ellipse_model == "radial":
        e = config.edge_offset_px
        if e is None:
            e = _estimate_edge_offset(uq, ps, circ.circles, config)
        diag.edge_offset_px = float(e)
        ell_kw = dict(side=True, edge_offset=float(e))
    ell_kw["model"] = config.ellipse_model
    ell = _fit_pairs(fit_ellipses_grouped, uq, ps, circ.circles[uq], config, _ELLIPSE_COLS, config.ellipse_fit_iterations,
                         **ell_kw)
    shift = np.linalg.norm(ell[:, 0:2] - circ.circles[uq, 0:2], axis=1)
    # a diverged refinement (non-finite, or centre moved too far from its circle) keeps the circle
    ok = np.isfinite(ell).all(1) & (shift < np.maximum(_MAX_REFINE_SHIFT_PX, _MAX_REFINE_SHIFT_RADII * circ.r_mean[uq]))
    centers[uq[ok]] = ell[ok, 0:2]
    vel[uq[ok]] = ell[ok, 4:6]
    return centers, vel


def _assemble_detections(events: EventStream, board: CalibrationBoard, config: FrontEndConfig,
                         diag: FrontEndDiagnostics, ps: _PairSet, circ: _PairCircles, centers: np.ndarray,
                         vel: np.ndarray, sel: np.ndarray, used: np.ndarray, complete: np.ndarray) -> GridDetections:
    """GridDetections of the windows ``sel`` (board point -> pair id ``used``), with the curvature correction
    and the event span of each observation."""
    valid = used >= 0
    u0 = np.maximum(used, 0)
    pixels = np.where(valid[..., None], centers[u0], -1.0)
    velocity = np.where(valid[..., None], vel[u0], 0.0)
    t_ns = diag.window_t_ns[sel]
    if config.curvature_correction:
        alpha, _ = line_end_alpha(ps.ev_pair, ps.ev_t, ps.window.shape[0], circ.time_stats)
        pixels, _ = correct_curvature((t_ns - t_ns[0]) * 1e-9, pixels, valid, velocity,
                                      np.where(valid, circ.t_mean[u0], 0.0), np.where(valid, alpha[u0], 0.0),
                                      max_gap_s=_CURVATURE_MAX_GAP_PERIODS * config.decay_s)
    lo = np.where(valid, circ.t_lo[u0], np.inf).min(1)
    hi = np.where(valid, circ.t_hi[u0], -np.inf).max(1)
    span = np.stack([t_ns + np.rint(lo * 1e9).astype(np.int64), t_ns + np.rint(hi * 1e9).astype(np.int64)], 1)
    return GridDetections(t_ns, pixels, valid, board.points(), int(events.width), int(events.height), events.name,
                          complete[sel], velocity, span)


def _messages(diag: FrontEndDiagnostics, board: CalibrationBoard, complete, tracked, name: str) -> None:
    P = board.num_points
    size = f"{board.cols}x{board.rows} {board.type.value}"
    if diag.num_circles.sum() == 0:
        diag.messages.append(f"{name}: no circle was found in any of {diag.num_windows} windows; is a circle "
                             "board in view and moving?")
        return
    if not complete.any():
        med = int(np.median(diag.num_circles[diag.num_circles > 0]))
        mx = int(diag.num_circles.max())
        diag.messages.append(
            f"{name}: no complete {size} grid ({P} circles) was recognised in {diag.num_windows} windows; windows "
            f"hold a median of {med} and at most {mx} circles. Check board.cols/rows/type (wrong board size?)")
        return
    frac = complete.mean()
    if frac < 0.5:
        diag.messages.append(f"{name}: the full grid was recognised in only {100 * frac:.0f}% of the windows")
