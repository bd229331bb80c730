"""The event front end: raw events -> board observations (pipeline.md §2.1-2.9).

Stages per extraction window (one every ``decay_s`` of event time, after ``start_delay_s``):
SAE with refractory rule -> normal flows (batched RANSAC plane fits) -> per-polarity dilation clustering ->
RUN/CHASE/OTHER classification -> cluster pairing -> pixel-unique pair events. Then, across all windows at once:
batched time-varying circle fits -> radius and overlap filters -> grid recognition per window
(``cv2.findCirclesGrid`` on the point set) -> incomplete-grid tracking -> batched time-varying ellipse
refinement of every grid circle -> ``GridDetections`` with centre, centre velocity and event span per point.

Windows go through normal flows, clustering and pair events in batches of ``window_batch`` (their time surfaces
stacked in one image); pairing runs per window. Those per-event and per-pixel loops are compiled (numba, nogil)
and the batches run on ``FrontEndConfig.threads`` worker threads; only the SAE updates (with the refractory
rule) run on the calling thread, in batch order, and each batch draws its RANSAC numbers at its offset in the
seeded stream, so results do not depend on the thread count. The ellipse refinement models the edge offset between the
leading and trailing arcs of a moving disc (``ekalibr_torch.events._fit``), estimated once per stream.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from ekalibr_torch._threads import resolve_threads, torch_threads
from ekalibr_torch.data import CalibrationBoard, EventStream, GridDetections
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.events._clusters import Clusters, cluster_flows, gather_pair_events, match_clusters_per_window
from ekalibr_torch.events._config import FrontEndConfig, FrontEndDiagnostics, WindowImages, WindowStatus
from ekalibr_torch.events._curvature import correct_curvature, line_end_alpha, pair_time_stats
from ekalibr_torch.events._fit import fit_circles_grouped, fit_ellipses_grouped, gather_groups
from ekalibr_torch.events._grid import drop_overlapping, find_grid_in_points, match_to_prediction
from ekalibr_torch.events._normal_flow import (normal_flows_at_seeds, ransac_uniforms_at, select_seeds,
                                              uniforms_per_seed)
from ekalibr_torch.events._sae import (RefractoryFilter, SurfaceOfActiveEvents, decayed_surface, stack_time_surfaces,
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
    common = dict(device=config.device, threads=resolve_threads(config.threads), chunk=config.fit_chunk)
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
        refractory, trig = _refractory_and_triggers(events, config, diag)
    G = trig.shape[0]
    if G == 0:
        refractory.mask(events.x, events.y, events.t_ns, events.polarity)
        diag.num_accepted_events = refractory.num_accepted
        diag.messages.append(
            f"{events.name}: the stream spans {(events.t_ns[-1] - events.t_ns[0]) * 1e-9:.3f} s, shorter than the "
            f"start delay {config.start_delay_s} s; no extraction window")
        return _empty_detections(events, board), diag
    img_pos: dict[int, int] = {}  # window index -> position in diag.images
    ps = _pair_events_of_windows(events, refractory, trig, config, diag, img_pos, progress)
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


def _refractory_and_triggers(events: EventStream, config: FrontEndConfig, diag: FrontEndDiagnostics
                             ) -> tuple[RefractoryFilter, np.ndarray]:
    """The SAE refractory rule's state (applied while the windows' events are inserted) and the trigger event
    indices (G,) (pipeline.md §2.1-2.2); sets the per-window diagnostics arrays."""
    refractory = RefractoryFilter(int(events.width), int(events.height), int(round(config.refractory_s * 1e9)))
    trig = trigger_indices(events.t_ns, int(round(config.start_delay_s * 1e9)), config.decay_ns)
    G = trig.shape[0]
    diag.window_t_ns = events.t_ns[trig].copy()
    diag.num_flows = np.zeros(G, np.int64)
    diag.num_clusters = np.zeros(G, np.int64)
    diag.num_pairs = np.zeros(G, np.int64)
    diag.num_circles = np.zeros(G, np.int64)
    diag.window_status = np.full(G, WindowStatus.NO_GRID, np.int8)
    return refractory, trig


def _tile_period(height: int, config: FrontEndConfig) -> int:
    """Rows between the stacked time surfaces of a window batch: the image height plus a blank gap wide enough
    that neither the dilation of the clustering nor a plane-fit window reaches the next image, rounded up to
    the seed lattice (2 ws) so that every image sees the same seed classes (``select_seeds``)."""
    gap = max(int(config.cluster_dilate_size), 2 * int(config.win_size_in_plane_fit)) + 1
    step = 2 * int(config.win_size_in_plane_fit)
    return -(-(height + gap) // step) * step


def _pair_events_of_windows(events: EventStream, refractory: RefractoryFilter, trig: np.ndarray,
                            config: FrontEndConfig, diag: FrontEndDiagnostics, img_pos: dict[int, int],
                            progress) -> _PairSet:
    """SAE -> normal flows -> clusters -> pairs -> pair events of every window (pipeline.md §2.2-2.6).

    Windows are processed in batches of ``window_batch``: their time surfaces (relative to their own trigger
    times) are stacked every ``_tile_period`` rows (blank rows between), so that normal flows, clustering and
    pair events run once per batch instead of once per window; pairing stays per window. Window k adds the
    events in (trigger k-1, trigger k] that the refractory rule accepts (applied while inserting them).

    The SAE updates (sequential) run here in batch order; the rest of a batch (``_batch_pairs``: compiled nogil
    kernels, OpenCV) runs on ``threads`` worker threads. A batch's RANSAC draws are the seeded generator's
    numbers after those of the earlier batches (``_DrawOffsets``); results are collected in batch order: they do
    not depend on the thread count.
    """
    timings = diag.timings_s
    W, H = int(events.width), int(events.height)
    G = trig.shape[0]
    sae = SurfaceOfActiveEvents(W, H)
    period = _tile_period(H, config)
    keep_every = int(config.keep_images_every)  # images of every `keep_every`-th window only (0.5-1 MB each)
    nb = max(1, int(config.window_batch))
    t_trig = events.t_ns[trig]
    ends = trig + 1  # window k adds the events up to its trigger event, inclusive
    parts = _PairSetBuilder()
    threads = resolve_threads(config.threads)
    pool = ThreadPoolExecutor(threads) if threads > 1 else None
    pending: deque = deque()
    draws = _DrawOffsets()

    def collect(batch: _BatchResult) -> None:
        k0, nk = batch.k0, batch.nk
        diag.num_flows[k0:k0 + nk] = batch.num_flows
        diag.num_clusters[k0:k0 + nk] = batch.num_clusters
        diag.num_pairs[k0:k0 + nk] = batch.num_pairs
        for k, im in batch.images:
            img_pos[k] = len(diag.images)
            diag.images.append(im)
        parts.add(batch)
        for stage, sec in batch.timings.items():
            timings[stage] += sec

    try:
        e0 = 0
        for k0 in range(0, G, nb):
            if progress is not None and k0 > 0:
                progress(k0, G)
            ks = range(k0, min(G, k0 + nb))
            keep_js = [j for j, k in enumerate(ks) if k % keep_every == 0] if diag.images is not None else []
            with _timed(timings, "sae"):
                # the whole surfaces only for the images; the kernels read them at active pixels only
                T_all, pol_all, act_all = stack_time_surfaces(sae, events.x, events.y, events.t_ns, events.polarity,
                                                              refractory, e0, ends[k0:ks.stop], t_trig[k0:ks.stop],
                                                              period, config.decay_ns, full=bool(keep_js))
                e0 = int(ends[ks.stop - 1])
            args = (T_all, pol_all, act_all, draws, k0 // nb, ks, t_trig[k0:ks.stop], keep_js, period, H, W, config)
            if pool is None:
                collect(_batch_pairs(*args))
                continue
            pending.append(pool.submit(_batch_pairs, *args))
            while len(pending) > 2 * threads:  # bounded memory: ~1 MB per window in flight
                collect(pending.popleft().result())
        while pending:
            collect(pending.popleft().result())
        with _timed(timings, "sae"):  # the events after the last trigger, for the accepted-event count
            refractory.mask(events.x[e0:], events.y[e0:], events.t_ns[e0:], events.polarity[e0:])
            diag.num_accepted_events = refractory.num_accepted
    finally:
        if pool is not None:
            draws.abort()  # a batch waiting for a failed or cancelled earlier one gives up
            for f in pending:
                f.cancel()
            pool.shutdown(wait=True)
    return parts.build()


class _DrawOffsets:
    """Where each window batch's RANSAC uniforms start in the seeded generator's stream: after those of all
    earlier batches, as if one generator drew batch after batch. Batch b learns its offset once batches < b have
    taken theirs (they started earlier: the pool runs tasks in submission order)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._next = 0  # the batch whose offset is known
        self._offset = 0
        self._aborted = False

    def take(self, batch: int, num_draws: int) -> int:
        """The offset of ``batch``, which consumes ``num_draws`` uniforms (waits for the earlier batches)."""
        with self._cond:
            while self._next != batch:
                if self._aborted:
                    raise RuntimeError("extract_grids: an earlier window batch failed")
                self._cond.wait()
            off = self._offset
            self._offset += int(num_draws)
            self._next += 1
            self._cond.notify_all()
            return off

    def abort(self) -> None:
        with self._cond:
            self._aborted = True
            self._cond.notify_all()


@dataclass
class _BatchResult:
    """What one window batch contributes (``_batch_pairs``)."""

    k0: int
    nk: int
    num_flows: np.ndarray  # (nk,)
    num_clusters: np.ndarray
    num_pairs: np.ndarray
    images: list  # [(window index, WindowImages)]
    pair_win: np.ndarray  # (Qb,) window of each pair (global index)
    center0: np.ndarray  # (Qb, 2) initial circle of each pair, window pixels
    radius0: np.ndarray  # (Qb,)
    ev_pair: np.ndarray  # (Eb,) pair of each event, batch-local
    ev_x: np.ndarray
    ev_y: np.ndarray
    ev_t: np.ndarray
    ev_s: np.ndarray
    timings: dict


def _batch_pairs(T_all, pol_all, act_all, draws: _DrawOffsets, batch: int, ks: range, t_nows, keep_js, period: int,
                 H: int, W: int, config: FrontEndConfig) -> _BatchResult:
    """Normal flows, clusters, per-window pairs and pair events of one window batch (runs on a worker thread)."""
    timings = {"normal_flow": 0.0, "clusters": 0.0}
    nk = len(ks)
    win, iters = int(config.win_size_in_plane_fit), int(config.ransac_max_iterations)
    with _timed(timings, "normal_flow"):
        seeds = select_seeds(act_all, win, max(int((2 * win + 1) ** 2 * config.ransac_inlier_ratio_thd), 3), period,
                             H)
        off = draws.take(batch, iters * seeds.shape[0] * uniforms_per_seed(win))
        u = ransac_uniforms_at(config.seed, off, seeds.shape[0], win, iters)
        flows = normal_flows_at_seeds(T_all, act_all, seeds, u, 0, config.win_size_in_plane_fit,
                                      config.ransac_inlier_ratio_thd, config.event_to_plane_time_dist_thd_s,
                                      config.max_normal_flow_px_s)
    with _timed(timings, "clusters"):
        # the label image is for visualisation only: built only for batches holding a kept window
        cl = cluster_flows(flows, pol_all, config.cluster_dilate_size, config.valid_cluster_area_thd,
                           label_image=bool(keep_js))
        cl_win = (cl.center[:, 1] // period).astype(np.int64) if len(cl) else np.zeros(0, np.int64)
        fl_win = flows.xy[:, 1] // period
        n_cl = np.bincount(cl_win, minlength=nk)[:nk]
        pairs, n_pr = match_clusters_per_window(cl, cl_win, nk, config.circle_cluster_pair_dir_thd_deg)
        pid, x, y, t, side = gather_pair_events(flows, cl, pairs, W)
        pwin = np.repeat(np.arange(nk), n_pr)
        cc, cr = cl.center[pairs[:, 0]].copy(), cl.center[pairs[:, 1]].copy()
        cc[:, 1] -= pwin * period
        cr[:, 1] -= pwin * period
    images = [(ks[j], _window_images(flows, fl_win, cl, cl_win, T_all, pol_all, j, ks[j], int(t_nows[j]), period, H,
                                     config)) for j in keep_js]
    # the initial circle of a pair (pipeline.md §2.7): centre midway between the two cluster centres, radius half
    # their distance
    return _BatchResult(ks.start, nk, np.bincount(fl_win, minlength=nk)[:nk], n_cl, n_pr, images, ks.start + pwin,
                        0.5 * (cc + cr), 0.5 * np.linalg.norm(cc - cr, axis=1), pid,
                        x.astype(np.float32),  # integer pixels: exact in float32, half the memory
                        (y - pwin[pid] * period).astype(np.float32), t,
                        (2 * side.astype(np.int8) - 1).astype(np.int8), timings)


class _PairSetBuilder:
    """Collects the pair events of window batches into one ``_PairSet`` (global pair ids, per-window rows)."""

    def __init__(self):
        self.win, self.c0, self.r0 = [], [], []
        self.evp, self.evx, self.evy, self.evt, self.evs = [], [], [], [], []
        self.n_pairs = 0

    def add(self, b: _BatchResult) -> None:
        if not b.pair_win.shape[0]:
            return
        self.win.append(b.pair_win)
        self.c0.append(b.center0)
        self.r0.append(b.radius0)
        self.evp.append(b.ev_pair + self.n_pairs)
        self.evx.append(b.ev_x)
        self.evy.append(b.ev_y)
        self.evt.append(b.ev_t)
        self.evs.append(b.ev_s)
        self.n_pairs += b.pair_win.shape[0]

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
