"""Configuration and diagnostics of the event front end."""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from ekalibr_torch.errors import ConfigError


@dataclass(frozen=True)
class FrontEndConfig:
    """Parameters of the event front end. Defaults are eKalibr's (dataset configs, pipeline.md §1.1, §10).

    Attributes:
        decay_s: ``DecayTimeOfActiveEvents``: active window of the time surface and trigger period, seconds.
        refractory_s: SAE same-polarity refractory period (eKalibr's FILTER_THD), seconds.
        start_delay_s: no extraction before this long after the first event (eKalibr: 0.05 s), seconds.
        cluster_dilate_size: ``ClusterDilateSize``: side of the square dilation that merges clusters, pixels.
        valid_cluster_area_thd: ``ValidClusterAreaThd``: minimum pixel count of a cluster.
        circle_cluster_pair_dir_thd_deg: ``CircleClusterPairDirThd``: max angle between the two clusters'
            directions and the centre-to-centre vector, degrees.
        point_to_circle_dist_thd_px: ``PointToCircleDistThd``: Huber scale; squared for the circle residual
            (px^2) and to the fourth power for the ellipse residual.
        win_size_in_plane_fit: ``WinSizeInPlaneFit``: half window of the local plane fit, pixels.
        ransac_max_iterations: ``RansacMaxIterations``.
        ransac_inlier_ratio_thd: ``RansacInlierRatioThd``. Default 0.6, eKalibr's config template value (its
            dataset configs use 0.8): a plane fit then needs 5 instead of 7 active pixels of its 3x3 window, so
            edges moving at < ~150 px/s still give flows; on the project simulator's 30 s default scenario this
            raises the grid rate from 0.85 to 0.98 (0.30 to 0.89 at 0.5 rad/s), with the same centre accuracy,
            for ~20% more CPU (docs/frontend.md).
        event_to_plane_time_dist_thd_s: ``EventToPlaneTimeDistThd``: RANSAC inlier threshold, seconds.
        max_normal_flow_px_s: normal flows faster than this are rejected (plane parallel to the time axis).
        circle_fit_iterations: LM iterations of the time-varying circle fit (eKalibr: 30).
        ellipse_fit_iterations: LM iterations of the time-varying ellipse refinement (eKalibr: 50; the radial
            model converges in < 8 on the synthetic and simulator tests: 10 gives the same centres to 1e-4 px).
        ellipse_model: "radial" (default: distance along the ray from the centre, with the edge offset below) or
            "algebraic" (eKalibr's residual v_x^2 r_y^2 + v_y^2 r_x^2 - r_x^2 r_y^2, no edge offset).
        ellipse_huber_px: Huber scale of the radial ellipse residual, px.
        edge_offset_px: e, the radial offset between the leading (RUN) and trailing (CHASE) edges of a moving
            disc in the event surface (see ``ekalibr_torch.events._fit``): the leading arc is fitted at r + e,
            the trailing one at r - e. None (default): estimated from the stream (median of per-ellipse
            estimates); a number fixes it (0: no correction, eKalibr's single ellipse).
        edge_offset_circles: at most this many grid circles (evenly spread over the stream) estimate e.
        edge_offset_grazing_px: the estimate leaves out trailing-edge events of pixels the disc only grazed
            (farther than radius - this from the line of the centre's motion), which never reached full
            coverage and follow another offset.
        min_radius_px, max_radius_px: accepted circle radii.
        grid_prior: try the previous window's grid, moved by its fitted velocities, before the OpenCV grid
            finder (our addition; see ``ekalibr_torch.events._grid``). False gives eKalibr's behaviour.
        track_incomplete: run the incomplete-grid tracker (eKalibr-Stereo, pipeline.md §2.9).
        refine_ellipses: refine grid circles into time-varying ellipses (pipeline.md §2.8).
        curvature_correction: move each centre from its window's straight-line fit to the curved trajectory,
            with the acceleration from the neighbouring observations (our addition, ``_curvature.py``: removes
            the -q T^2 / 12 error of the linear centre model at the window's end). False: eKalibr's behaviour.
        keep_images: keep per-window intermediate images (time surface, polarity, flows, cluster labels and
            types, circles) in ``FrontEndDiagnostics.images``, for visualisation (``ekalibr_torch.viz``). Costs
            memory: 6 bytes per pixel (uint8 surface, bool polarity, int32 labels) plus 32 bytes per normal flow,
            ~0.6 MB per kept window at 346x260. Detections do not depend on it.
        keep_images_every: keep the images of every N-th extraction window only (window indices 0, N, 2N, ...),
            so that a long stream fits in memory (30 s = 1500 windows: N = 50 keeps 30 windows, ~17 MB).
        seed: seed of the RANSAC sampler (results are deterministic for a given seed).
        max_fit_events: at most this many events per circle/ellipse fit, evenly spaced in time (None: all, as
            eKalibr). The fits cost O(events); 64 costs ~0.003 px RMS on the synthetic tests.
        max_circle_fit_events: the same for the circle fits of every pair (they only propose grid candidates
            and start the ellipse refinement, which uses ``max_fit_events``).
        fit_chunk: maximum number of circles per batched torch fit call (a device other than the CPU; bounds
            memory). 1024 (64 events each: 4 MB per Jacobian column set) keeps the LM's temporaries in cache: ~20%
            less CPU than 4096, same results (the fits are independent per circle). The CPU kernels need no chunks.
        window_batch: extraction windows whose normal flows, clusters and pair events are computed in one
            vectorised pass (their time surfaces stacked; same results as one window at a time, up to the RANSAC
            draws). 1: window by window. Memory ~ 1 MB per window.
        fit_threads: threads of the circle and ellipse fits: on the CPU the compiled per-circle kernels split the
            circles over this many threads (results do not depend on it); on a torch device (and for the algebraic
            ellipse model) torch's intra-op threads (None: leave torch's setting; 1 is much faster for these small
            batched problems on small or shared CPUs).
        device: None / "cpu": the fits run in the compiled kernels (``events._fit_kernels``); a torch device
            (e.g. "cuda"): in the batched torch solver on that device.
    """

    decay_s: float = 0.02
    refractory_s: float = 0.01
    start_delay_s: float = 0.05
    cluster_dilate_size: int = 3
    valid_cluster_area_thd: int = 10
    circle_cluster_pair_dir_thd_deg: float = 30.0
    point_to_circle_dist_thd_px: float = 2.0
    win_size_in_plane_fit: int = 1
    ransac_max_iterations: int = 2
    ransac_inlier_ratio_thd: float = 0.6
    event_to_plane_time_dist_thd_s: float = 2e-3
    max_normal_flow_px_s: float = 4000.0
    circle_fit_iterations: int = 30
    ellipse_fit_iterations: int = 10
    ellipse_model: str = "radial"
    ellipse_huber_px: float = 0.1
    edge_offset_px: float | None = None
    edge_offset_circles: int = 1024
    edge_offset_grazing_px: float = 1.5
    min_radius_px: float = 1.0
    max_radius_px: float = 500.0
    grid_prior: bool = True
    track_incomplete: bool = True
    refine_ellipses: bool = True
    curvature_correction: bool = True
    keep_images: bool = False
    keep_images_every: int = 1
    seed: int = 0
    max_fit_events: int | None = 64
    max_circle_fit_events: int | None = 64
    fit_chunk: int = 1024
    window_batch: int = 16
    fit_threads: int | None = 1
    device: str | None = None

    def __post_init__(self) -> None:
        def positive(name):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"FrontEndConfig.{name} must be a finite number > 0, got {v!r}")

        for name in ("decay_s", "refractory_s", "valid_cluster_area_thd", "circle_cluster_pair_dir_thd_deg",
                     "point_to_circle_dist_thd_px", "event_to_plane_time_dist_thd_s", "max_normal_flow_px_s",
                     "min_radius_px", "max_radius_px"):
            positive(name)
        if self.decay_s < 1e-6:
            raise ConfigError(f"FrontEndConfig.decay_s must be >= 1e-6 s, got {self.decay_s}")
        if self.start_delay_s < 0:
            raise ConfigError(f"FrontEndConfig.start_delay_s must be >= 0, got {self.start_delay_s}")
        for name in ("cluster_dilate_size", "win_size_in_plane_fit", "ransac_max_iterations",
                     "circle_fit_iterations", "ellipse_fit_iterations", "fit_chunk", "window_batch",
                     "keep_images_every"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ConfigError(f"FrontEndConfig.{name} must be an integer >= 1, got {v!r}")
        if not 0.0 < self.ransac_inlier_ratio_thd < 1.0:
            raise ConfigError(
                f"FrontEndConfig.ransac_inlier_ratio_thd must be in (0, 1), got {self.ransac_inlier_ratio_thd}")
        if self.circle_cluster_pair_dir_thd_deg >= 90.0:
            raise ConfigError("FrontEndConfig.circle_cluster_pair_dir_thd_deg must be < 90 degrees, got "
                              f"{self.circle_cluster_pair_dir_thd_deg}")
        if self.ellipse_model not in ("radial", "algebraic"):
            raise ConfigError(f"FrontEndConfig.ellipse_model must be 'radial' or 'algebraic', got {self.ellipse_model!r}")
        for name in ("ellipse_huber_px", "edge_offset_grazing_px"):
            positive(name)
        if self.edge_offset_px is not None and not (isinstance(self.edge_offset_px, (int, float))
                                                    and math.isfinite(self.edge_offset_px)
                                                    and abs(self.edge_offset_px) < 2.0):
            raise ConfigError(f"FrontEndConfig.edge_offset_px must be None or a finite number in (-2, 2) px, got "
                              f"{self.edge_offset_px!r}")
        if int(self.edge_offset_circles) != self.edge_offset_circles or self.edge_offset_circles < 1:
            raise ConfigError(f"FrontEndConfig.edge_offset_circles must be an integer >= 1, got "
                              f"{self.edge_offset_circles!r}")
        if self.min_radius_px >= self.max_radius_px:
            raise ConfigError(f"FrontEndConfig: min_radius_px ({self.min_radius_px}) must be < max_radius_px "
                              f"({self.max_radius_px})")

    @property
    def decay_ns(self) -> int:
        return int(round(self.decay_s * 1e9))


@dataclass
class WindowImages:
    """Intermediate results of one extraction window (kept when ``FrontEndConfig.keep_images``).

    Attributes:
        t_ns: trigger time.
        time_surface: (H, W) uint8 decayed time surface 255 exp(-(t - T)/decay) (0 where no event).
        polarity: (H, W) bool, True where the latest accepted event is positive.
        flows: (S, 4) float64 rows (x, y, nf_x, nf_y) of the accepted normal flows, px and px/s.
        cluster_labels: (H, W) int32, cluster id of each normal-flow inlier pixel, -1 elsewhere.
        cluster_types: (K,) int8, 0 RUN, 1 CHASE, 2 OTHER, per cluster id.
        circles: (M, 3) float64 rows (cx, cy, r) at t_ns of the circles kept for grid search.
        grid_found: whether the full grid was recognised in this window.
        window: index of the window in ``FrontEndDiagnostics.window_t_ns`` (images are kept for every
            ``keep_images_every``-th window only, so the position in ``FrontEndDiagnostics.images`` differs);
            -1 when unknown.
    """

    t_ns: int
    time_surface: np.ndarray
    polarity: np.ndarray
    flows: np.ndarray
    cluster_labels: np.ndarray
    cluster_types: np.ndarray
    circles: np.ndarray
    grid_found: bool
    window: int = -1


class WindowStatus(enum.IntEnum):
    """``FrontEndDiagnostics.window_status`` of an extraction window (stored as int8)."""

    NO_GRID = 0  # no circle was kept in the window
    COMPLETE = 1  # the full grid was recognised (grid finder or temporal prior)
    TRACKED = 2  # an incomplete grid, tracked from complete neighbours (pipeline.md §2.9)
    DROPPED = 3  # circles found, no full grid, and the tracker could not place them


@dataclass
class FrontEndDiagnostics:
    """What the front end did, for logs, reports and tests.

    Attributes:
        num_events: events in the input stream.
        num_accepted_events: events kept by the SAE refractory rule.
        window_t_ns: (W,) trigger times of the extraction windows.
        num_flows, num_clusters, num_pairs, num_circles: (W,) per-window counts.
        window_status: (W,) int8 ``WindowStatus``: 0 no grid, 1 complete grid, 2 incomplete grid later
            tracked, 3 incomplete grid dropped (not trackable).
        num_complete, num_tracked, num_dropped: grid counts.
        num_grids_from_prior: complete grids recognised by the temporal prior instead of the OpenCV finder.
        edge_offset_px: the edge offset used by the radial ellipse refinement (estimated or configured); None
            when no ellipse was refined.
        messages: human-readable warnings (empty stream, no board found, wrong board size suspected, ...).
        timings_s: seconds spent per stage.
        images: intermediate results of every ``keep_images_every``-th window (``WindowImages.window`` is
            the window index) when ``keep_images`` was set, else None.
    """

    num_events: int = 0
    num_accepted_events: int = 0
    window_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    num_flows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    num_clusters: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    num_pairs: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    num_circles: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    window_status: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    num_complete: int = 0
    num_tracked: int = 0
    num_dropped: int = 0
    num_grids_from_prior: int = 0
    edge_offset_px: float | None = None
    messages: list[str] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
    images: list[WindowImages] | None = None

    @property
    def num_windows(self) -> int:
        return int(self.window_t_ns.shape[0])
