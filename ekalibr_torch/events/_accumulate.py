"""Accumulated event frames of a moving camera, fed to the frame detectors (``stages.frontend.mode=accumulate``).

What DV's and e2calib-style tools do for a board that the circle-grid front end cannot extract (a chessboard,
an AprilGrid, a circle grid whose extraction fails): turn the events into images and run the frame detectors
(:mod:`ekalibr_torch.frames`) on them. Steps, per frame k with reference time ``t_k`` (int64 ns, camera clock):

1. **Events of the frame**: fixed time (``window_ms`` centred on ``t_k``) or fixed count (the
   ``events_per_frame`` events nearest ``t_k``); ``t_k`` every ``1 / rate_hz``.
2. **Gyro motion compensation** (an IMU present): every event is moved to where its scene point was at ``t_k``
   by the camera rotation between its stamp and ``t_k``: pixel -> bearing (undistorted, intrinsics K, dist) ->
   ``R_ck_c(t) = R_c_i R_i(t_k)^T R_i(t) R_i_c`` -> project -> distort -> pixel. ``R_i(t)``: the integrated gyro
   (midpoint rule between samples, linear in the rotation vector within a sample interval); the camera
   clock maps to the IMU clock by ``dt_c_to_i_s``. Translation is not compensated (it needs the depth); a
   rotation-dominated hand-held motion leaves a residual blur of ``|v_translation| window / depth``.
   Where the camera-from-IMU rotation ``R_c_i`` or the intrinsics are not given, they come from a first,
   uncompensated pass over the same frames: its detections give OpenCV intrinsics (``cv2.calibrateCamera``)
   and per-frame PnP orientations, whose relative rotations between consecutive detections are aligned with
   the integrated gyro's (rotation-vector Kabsch: ``rotvec(dR_c) = R_c_i rotvec(dR_i)``). Without an IMU, or
   when that alignment fails, the frames are uncompensated (said in the messages).
3. **Edge image**: the warped events are splatted bilinearly (both polarities) into an (H, W) count image,
   blurred by ``edge_sigma_px``: the board's edges at ``t_k``, a ridge along every edge.
4. **Pattern image**: the detectors need filled squares, discs and tags, not edges. Every board pattern is
   two-coloured, and every edge separates a dark and a light region, so: threshold the edge image
   (``edge_threshold`` x its 99th percentile; a closing of radius ``close_px`` bridges short gaps), label the
   connected regions between the ridges (dropping regions under ``min_region_px``), build the region
   adjacency (shared boundary >= ``min_boundary_px``: squares meeting at a corner only are not neighbours)
   and two-colour it along the longest shared boundaries first (a maximum spanning tree, so a leak through a
   missing edge flips as little as possible). The dark/light boundary runs along the ridges' *crests*: a
   watershed of the edge image from the regions gives every ridge pixel to the region on its side of the
   crest, and the pixels next to the boundary take their sub-pixel distance to the crest (parabola across
   it); the image is a ramp of that signed distance. The global sign is unknown: the detectors run on the
   image and its inverse.
5. **Detection**: ``frames.detect_points`` (OpenCV circle grids / chessboards with sub-pixel refinement, the
   ``aprilgrid`` package) on the pattern image upsampled to ``min_detect_size`` pixels; a point off the affine
   prediction of its board neighbours by more than ``max_point_residual_px`` is dropped (a leak through a
   missing edge moves one disc's centroid by pixels).
6. **Circle centres without the polarity edge offset** (circle grids, ``polarity_offset``): a dark-going
   edge's events fire deeper in the dark than a bright-going edge's, which shifts every disc against its
   motion; each centre is refitted to the frame's events with the OFF and ON arcs at ``r - e`` and ``r + e``
   (:mod:`ekalibr_torch.events._disc_offset`, ``e`` the recording's median).

Measured on the simulator's 10 s recording (scripts/bench_accumulate.py, docs/recording.md section 4), with the
true intrinsics and camera-IMU rotation, points against the projected circle centres at ``t_k``: the earlier
boundaries (each ridge pixel to its nearest region; then the midline of the thresholded ridge) left
0.215 / 0.137 px RMS and fx 1.7 % long (ridges of the outer discs merge with the paper edge's and move the
midline outwards), the crest boundary 0.115 px and fx -0.2 %; the remaining error was a shift of 0.09 px
against the image motion whatever the speed (not a time lag: regressed on the velocity, the lag is 0.00 ms),
read as a 0.5 ms time offset; the disc refit leaves 0.043 px RMS, 0.025 px against the motion.

Chessboards and symmetric grids are 180-degree symmetric, and an event frame has no absolute colour:
their labelling is kept consistent from frame to frame (:func:`consistent_labelling`).

The detections carry ``t_k`` (int64 ns): the frame is the board at ``t_k`` (centred windows blur
symmetrically about it). Edges parallel to the image motion fire no events; a window whose motion is along
one direction gives open regions, and its board is not found (the summary says how many frames found it).
"""
from __future__ import annotations

import dataclasses
import heapq
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from ekalibr_torch._jit import njit
from ekalibr_torch.data import BoardType, CalibrationBoard, EventStream, GridDetections, ImuSamples
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.events._disc_offset import fit_disc_offsets, offset_free_centres
from ekalibr_torch.lie.so3 import quat_to_matrix

COMPENSATION = ("auto", "gyro", "none")


@dataclass(frozen=True)
class AccumulateConfig:
    """Settings of :func:`extract_accumulated` (``stages.frontend.accumulate.<field>``).

    Attributes:
        rate_hz: frames per second (reference times ``t_k``).
        window_ms: fixed-time frames: the events within +- window_ms / 2 of ``t_k``.
        events_per_frame: fixed-count frames instead (the events nearest ``t_k``); None: fixed time.
        compensation: ``auto`` (gyro when an IMU is given), ``gyro`` (an IMU is required), ``none``.
        q_c_i_wxyz: camera-from-IMU rotation (w, x, y, z) when known; None: estimated from a first pass.
        dt_c_to_i_s: camera clock -> IMU clock offset guess, seconds (t_imu = t_cam + dt).
        intrinsics: (fx, fy, cx, cy) guess in pixels; None: from the first pass (cv2.calibrateCamera).
        dist: OpenCV distortion (k1, k2, p1, p2, k3) with ``intrinsics``; None: zero.
        edge_sigma_px: Gaussian blur of the edge image.
        edge_threshold: ridge pixels: edge image above this fraction of its 99th percentile.
        close_px: radius of the morphological closing that bridges gaps in the ridges (0: off).
        min_region_px: regions between ridges smaller than this are noise (merged into the ridge).
        min_boundary_px: regions sharing a shorter boundary are not neighbours.
        min_detect_size: the pattern image is upsampled until its smaller side has this many pixels.
        min_tags: AprilGrid: fewer tags in a frame give no detection.
        max_point_residual_px: a point further than this from the affine prediction of its board neighbours
            is dropped (``complete = False``); more than 20 % dropped drops the frame (0: off).
        min_pass_detections: the first pass needs this many detections to estimate R_c_i / intrinsics.
        polarity_offset: circle grids: centres without the OFF / ON edge offset (events._disc_offset).
        keep_images: keep the pattern images (uint8) in the diagnostics.
    """

    rate_hz: float = 20.0
    window_ms: float = 15.0
    events_per_frame: int | None = None
    compensation: str = "auto"
    q_c_i_wxyz: tuple | None = None
    dt_c_to_i_s: float = 0.0
    intrinsics: tuple | None = None
    dist: tuple | None = None
    edge_sigma_px: float = 0.8
    edge_threshold: float = 0.05
    close_px: int = 1
    min_region_px: int = 6
    min_boundary_px: int = 4
    min_detect_size: int = 480
    min_tags: int = 4
    max_point_residual_px: float = 1.0
    min_pass_detections: int = 8
    polarity_offset: bool = True
    keep_images: bool = False

    def __post_init__(self) -> None:
        where = "stages.frontend.accumulate"
        if not float(self.rate_hz) > 0:
            raise ConfigError(f"{where}.rate_hz must be > 0, got {self.rate_hz}")
        if not float(self.window_ms) > 0:
            raise ConfigError(f"{where}.window_ms must be > 0, got {self.window_ms}")
        if self.events_per_frame is not None and int(self.events_per_frame) < 100:
            raise ConfigError(f"{where}.events_per_frame must be >= 100 or null, got {self.events_per_frame}")
        if self.compensation not in COMPENSATION:
            raise ConfigError(f"{where}.compensation: expected one of {list(COMPENSATION)}, got {self.compensation!r}")
        if self.q_c_i_wxyz is not None and (len(self.q_c_i_wxyz) != 4 or not np.linalg.norm(self.q_c_i_wxyz) > 0):
            raise ConfigError(f"{where}.q_c_i_wxyz: expected a non-zero quaternion (w, x, y, z), got {self.q_c_i_wxyz}")
        if self.intrinsics is not None and (len(self.intrinsics) != 4 or not min(self.intrinsics[:2]) > 0):
            raise ConfigError(f"{where}.intrinsics: expected (fx, fy, cx, cy) with fx, fy > 0, got {self.intrinsics}")
        if self.dist is not None and (self.intrinsics is None or len(self.dist) not in (4, 5)):
            raise ConfigError(f"{where}.dist: 4 or 5 OpenCV coefficients, with intrinsics; got {self.dist}")
        if not 0 < float(self.edge_threshold) < 1:
            raise ConfigError(f"{where}.edge_threshold must be in (0, 1), got {self.edge_threshold}")


@dataclass
class AccumulateDiagnostics:
    """What the accumulate front end did: frames, detections, the compensation used and the first pass."""

    num_events: int = 0
    num_frames: int = 0
    compensation: str = "none"
    R_c_i: np.ndarray | None = None
    K: np.ndarray | None = None
    first_pass_detections: int = 0
    edge_offset_px: float | None = None
    found: list = field(default_factory=list)  # per frame: "complete", "partial n points" or "not found"
    images: list = field(default_factory=list)
    messages: list = field(default_factory=list)


# ----------------------------------------------------------------------------------------------- gyro rotation
def _rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(v, np.float64).reshape(-1, 3)).as_matrix()


def _matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, np.float64).reshape(-1, 3, 3)).as_rotvec()


class GyroRotation:
    """Orientation R_i0_i(t) of an IMU from its integrated gyro (relative to its first sample).

    Midpoint rule: between samples k and k+1 the rate is ``(w_k + w_{k+1}) / 2``; inside an interval the
    rotation is ``R_k exp(w_mid (t - t_k))``. Only relative rotations ``R(t_a)^T R(t_b)`` are used, so the
    start orientation and a constant gyro bias over a 10 ms window do not matter.
    """

    def __init__(self, imu: ImuSamples):
        if len(imu) < 2:
            raise ConfigError(f"accumulate front end: IMU {imu.name!r} has {len(imu)} samples; need >= 2 for the gyro")
        self.t_ns = imu.t_ns
        dt = np.diff(imu.t_ns) * 1e-9
        self.w_mid = 0.5 * (imu.gyro[1:] + imu.gyro[:-1])
        steps = _rotvec_to_matrix(self.w_mid * dt[:, None])
        R = np.empty((len(imu), 3, 3))
        R[0] = np.eye(3)
        for k in range(len(steps)):  # a cumulative product (numpy has no scan of matmuls)
            R[k + 1] = R[k] @ steps[k]
        self.R = R

    def at(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3, 3) R_i0_i at IMU-clock times (clamped to the recording)."""
        t = np.clip(np.asarray(t_ns, np.int64), self.t_ns[0], self.t_ns[-1])
        k = np.clip(np.searchsorted(self.t_ns, t, side="right") - 1, 0, len(self.t_ns) - 2)
        tau = (t - self.t_ns[k]) * 1e-9
        return self.R[k] @ _rotvec_to_matrix(self.w_mid[k] * tau[:, None])


# ---------------------------------------------------------------------------------------------------- warping
class EventWarper:
    """pixel -> bearing -> rotate -> project -> pixel for one camera (K (3, 3), OpenCV dist)."""

    def __init__(self, K: np.ndarray, dist: np.ndarray, width: int, height: int):
        self.K = np.asarray(K, np.float64)
        self.dist = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
        uv = np.stack(np.meshgrid(np.arange(width), np.arange(height)), -1).reshape(-1, 1, 2).astype(np.float64)
        xy = cv2.undistortPoints(uv, self.K, self.dist).reshape(-1, 2)
        self.bearing = np.concatenate([xy, np.ones((xy.shape[0], 1))], 1)  # (H W, 3), z = 1
        self.width = int(width)

    def warp(self, x: np.ndarray, y: np.ndarray, R: np.ndarray) -> np.ndarray:
        """(N, 2) pixels of events (x, y) rotated by R (N, 3, 3) (R_ck_c: event camera -> reference camera)."""
        b = self.bearing[y.astype(np.int64) * self.width + x.astype(np.int64)]
        q = np.einsum("nij,nj->ni", R, b)
        front = q[:, 2] > 1e-6
        q[~front, 2] = 1.0
        uv, _ = cv2.projectPoints(q, np.zeros(3), np.zeros(3), self.K, self.dist)
        uv = uv.reshape(-1, 2)
        uv[~front] = -1e6  # behind the camera: dropped by the splat
        return uv


def splat(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float32 bilinear count image of sub-pixel event positions (outside ones dropped)."""
    x0 = np.floor(uv[:, 0]).astype(np.int64)
    y0 = np.floor(uv[:, 1]).astype(np.int64)
    fx = uv[:, 0] - x0
    fy = uv[:, 1] - y0
    img = np.zeros(width * height, np.float64)
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xx, yy = x0 + dx, y0 + dy
        ok = (xx >= 0) & (xx < width) & (yy >= 0) & (yy < height)
        img += np.bincount(yy[ok] * width + xx[ok], weights=w[ok], minlength=width * height)
    return img.reshape(height, width).astype(np.float32)


# ------------------------------------------------------------------------------------------- pattern image
def pattern_image(edges: np.ndarray, cfg: AccumulateConfig) -> np.ndarray | None:
    """Two-coloured pattern (uint8, dark / light up to a global sign) of an edge image (module docstring, step 4);
    None when the edge image is empty."""
    pos = edges[edges > 0]
    if pos.size < 10:
        return None
    ridge = (edges > float(cfg.edge_threshold) * float(np.percentile(pos, 99))).astype(np.uint8)
    if cfg.close_px > 0:  # bridge short gaps in the ridges (edges nearly parallel to the motion fire few events)
        k = 2 * int(cfg.close_px) + 1
        ridge = cv2.morphologyEx(ridge, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(1 - ridge, connectivity=4)
    small = stats[:, cv2.CC_STAT_AREA] < int(cfg.min_region_px)
    small[0] = True  # label 0: the ridge itself
    keep = np.nonzero(~small)[0]
    if keep.size < 2:
        return None
    relabel = np.zeros(n, np.int64)
    relabel[keep] = np.arange(1, keep.size + 1)
    regions = relabel[lab]  # 0 = ridge (or a dropped speck)
    # every ridge pixel to its nearest region: the region map's boundaries run along the ridge midlines
    _, _, nearest = _nearest_label(regions)
    m = keep.size
    # adjacency: shared boundary length between 4-neighbours of different regions
    pairs = []
    for a, b in ((nearest[:, :-1], nearest[:, 1:]), (nearest[:-1, :], nearest[1:, :])):
        d = a != b
        pairs.append(np.stack([np.minimum(a[d], b[d]), np.maximum(a[d], b[d])], 1))
    pairs = np.concatenate(pairs)
    if pairs.size == 0:
        return None
    key, length = np.unique(pairs[:, 0] * (m + 1) + pairs[:, 1], return_counts=True)
    ok = length >= int(cfg.min_boundary_px)
    ia, ib, w = key[ok] // (m + 1), key[ok] % (m + 1), length[ok]
    colour = _two_colour(m, ia, ib, w)
    # The dark/light boundary runs along the ridges' crests: a watershed of the edge image from the regions
    # gives every ridge pixel to the region on its side of the crest, and the pixels next to the boundary
    # then take their sub-pixel distance to the crest (:func:`_subpixel_crest`). Measured on the simulator
    # (scripts/bench_accumulate.py, docs/recording.md section 4), against the two simpler boundaries:
    # * each ridge pixel to its nearest region (distance-transform labels): raster-order ties always go to the
    #   same side, 0.08, 0.18 px of shift in x, y of every disc centre of an ideal edge image;
    # * the midline of the thresholded ridge: where two edges are closer than the ridges are wide (outer discs
    #   next to the paper's edge) the ridges merge and the midline moves outwards by up to 0.4 px: the
    #   intrinsics come out 1.7 % long in fx (4 % from ideal edges).
    ws = watershed_crest(edges.astype(np.float32), regions.astype(np.int64))
    lab_c = colour[ws]
    d_dark = _distance_to(ws > 0, lab_c == 0)
    d_light = _distance_to(ws > 0, lab_c == 1)
    sd = (0.5 * (d_dark - d_light)).astype(np.float32)  # signed distance to the boundary, < 0 on the dark side
    sd = _subpixel_crest(edges.astype(np.float32), sd)
    sd = cv2.GaussianBlur(sd, (0, 0), 0.7)
    return np.clip(127.5 + 60.0 * sd, 0, 255).astype(np.uint8)


def _subpixel_crest(edges: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """``sd`` (H, W) float32, the signed distance to a pixel-quantised boundary, with the pixels within 1 px of
    it given their signed distance to the edge image's crest: the vertex of the parabola through the edge
    image at -1, 0, +1 px along the boundary normal (bilinear samples), where that vertex is a maximum
    within 1 px."""
    g = cv2.GaussianBlur(sd, (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    nrm = np.sqrt(gx * gx + gy * gy)
    near = (np.abs(sd) <= 1.0) & (nrm > 1e-6)
    yy, xx = np.nonzero(near)
    nx, ny = gx[near] / nrm[near], gy[near] / nrm[near]  # unit normal, dark -> light

    def sample(px, py):
        return cv2.remap(edges, px.astype(np.float32)[None], py.astype(np.float32)[None], cv2.INTER_LINEAR)[0]

    e0 = edges[near]
    ep, em = sample(xx + nx, yy + ny), sample(xx - nx, yy - ny)
    den = ep - 2.0 * e0 + em
    peak = den < 0
    o = np.full(e0.shape, np.nan, np.float32)
    o[peak] = -0.5 * (ep[peak] - em[peak]) / den[peak]  # the crest is at p + o n
    ok = np.abs(o) <= 1.0  # False for nan
    out = sd.copy()
    out[yy[ok], xx[ok]] = -o[ok]
    return out


@njit
def watershed_crest(elevation: np.ndarray, markers: np.ndarray) -> np.ndarray:
    """Labels of every pixel by a priority flood (Meyer's watershed, 4-neighbours) from ``markers``.

    Args:
        elevation: (H, W) float32, the edge image: the flood crosses its ridges last, so the borders between
            the labels run along the ridges' crests.
        markers: (H, W) int64, > 0 the seed regions, 0 the pixels to label.

    Returns:
        (H, W) int64 labels (0 only where no seed reaches).
    """
    H, W = markers.shape
    lab = markers.copy()
    heap = [(np.float32(0.0), np.int64(0), np.int64(0))]
    heap.pop()
    order = np.int64(0)  # FIFO among equal elevations: plateaus are split half-way
    for y in range(H):
        for x in range(W):
            if lab[y, x] > 0:
                for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    yy, xx = y + dy, x + dx
                    if 0 <= yy < H and 0 <= xx < W and lab[yy, xx] == 0:
                        heapq.heappush(heap, (elevation[yy, xx], order, np.int64(yy * W + xx)))
                        order += 1
    while len(heap) > 0:
        _, _, i = heapq.heappop(heap)
        y, x = i // W, i % W
        if lab[y, x] > 0:
            continue
        best, best_e = np.int64(0), np.float32(np.inf)
        for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):  # the label of the lowest labelled neighbour
            yy, xx = y + dy, x + dx
            if 0 <= yy < H and 0 <= xx < W and lab[yy, xx] > 0 and elevation[yy, xx] < best_e:
                best, best_e = lab[yy, xx], elevation[yy, xx]
        lab[y, x] = best
        for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            yy, xx = y + dy, x + dx
            if 0 <= yy < H and 0 <= xx < W and lab[yy, xx] == 0:
                heapq.heappush(heap, (max(elevation[yy, xx], elevation[y, x]), order, np.int64(yy * W + xx)))
                order += 1
    return lab


def _distance_to(labelled: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """(H, W) float32 exact Euclidean distance of every pixel to the nearest pixel of ``labelled & sel``."""
    src = (~(labelled & sel)).astype(np.uint8)  # zero pixels are the targets
    return cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def _nearest_label(regions: np.ndarray):
    """(distance, index, label) of the nearest labelled (non-zero) pixel for every pixel."""
    src = (regions == 0).astype(np.uint8)  # zero pixels are the sources of distanceTransformWithLabels
    dist, idx = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, cv2.DIST_MASK_5, labelType=cv2.DIST_LABEL_PIXEL)
    # idx numbers the zero pixels of src (the labelled pixels) in raster order, from 1
    lab_of_idx = np.concatenate([[0], regions[regions != 0]])
    return dist, idx, lab_of_idx[idx]


def _two_colour(m: int, ia: np.ndarray, ib: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Colours 0/1 of regions 1..m (index 0 unused): a maximum spanning forest of the adjacency (weights: shared
    boundary length), alternating colours along its edges."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree

    n = m + 1
    # maximum spanning tree = minimum spanning tree of (max + 1 - w)
    g = coo_matrix((float(w.max()) + 1.0 - w, (ia, ib)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(g)
    tree = tree + tree.T
    colour = np.full(n, -1, np.int64)
    for r in range(1, n):
        if colour[r] >= 0:
            continue
        order, pred = breadth_first_order(tree, r, directed=False, return_predecessors=True)
        colour[r] = 0
        for v in order[1:]:
            colour[v] = 1 - colour[pred[v]]
    colour[0] = 0
    return colour


# ------------------------------------------------------------------------------------------------- detection
def _detect(pattern: np.ndarray, board: CalibrationBoard, cfg: AccumulateConfig):
    from ekalibr_torch.frames import detect_points

    up = max(1, int(math.ceil(cfg.min_detect_size / min(pattern.shape))))
    img = cv2.resize(pattern, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC) if up > 1 else pattern
    for cand in (img, 255 - img):
        got = detect_points(cand, board, min_tags=cfg.min_tags)
        if got is not None:
            pix, valid = got
            return np.where(valid[:, None], (pix + 0.5) / up - 0.5, -1.0), valid
    return None


def reject_outlier_points(board_xy: np.ndarray, pix: np.ndarray, valid: np.ndarray, max_px: float,
                          neighbours: int = 6) -> np.ndarray:
    """Valid mask without the points that disagree with their board neighbours (a region of the pattern image
    coloured wrongly by a leak moves one disc's centroid or one corner by pixels).

    Every valid point is predicted by the affine map board -> image fitted to its ``neighbours`` nearest valid
    board points (leave one out; a lens distortion bends the map only slightly over two spacings); the worst
    point over ``max_px`` is dropped and the test repeated.

    Args:
        board_xy: (P, 2) board coordinates, metres. pix: (P, 2) pixels. valid: (P,) bool.

    Returns:
        (P,) bool, the kept points.
    """
    keep = valid.copy()
    while keep.sum() > neighbours + 2:
        idx = np.nonzero(keep)[0]
        X = board_xy[idx]
        d = np.linalg.norm(X[:, None] - X[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        nn = np.argsort(d, axis=1)[:, :neighbours]
        A = np.concatenate([X[nn], np.ones(nn.shape + (1,))], axis=-1)  # (n, k, 3)
        B = pix[idx][nn]  # (n, k, 2)
        AtA = np.einsum("nki,nkj->nij", A, A) + 1e-12 * np.eye(3)
        coef = np.linalg.solve(AtA, np.einsum("nki,nkj->nij", A, B))  # (n, 3, 2) per-point affine fits
        pred = np.einsum("nj,njk->nk", np.concatenate([X, np.ones((len(idx), 1))], 1), coef)
        res = np.linalg.norm(pred - pix[idx], axis=1)
        worst = int(np.argmax(res))
        if res[worst] <= max_px:
            break
        keep[idx[worst]] = False
    return keep


def frame_times(events: EventStream, cfg: AccumulateConfig) -> np.ndarray:
    """(K,) int64 reference times every 1 / rate_hz, half a window inside the recording."""
    half = int(cfg.window_ms * 5e5)
    step = int(round(1e9 / cfg.rate_hz))
    t0, t1 = int(events.t_ns[0]) + half, int(events.t_ns[-1]) - half
    return np.arange(t0, t1 + 1, step, dtype=np.int64) if t1 >= t0 else np.zeros(0, np.int64)


def _frame_slice(events: EventStream, t_ref: int, cfg: AccumulateConfig) -> slice:
    if cfg.events_per_frame is None:
        half = int(cfg.window_ms * 5e5)
        a, b = np.searchsorted(events.t_ns, [t_ref - half, t_ref + half])
        return slice(int(a), int(b))
    c = int(np.searchsorted(events.t_ns, t_ref))
    n = int(cfg.events_per_frame)
    a = max(0, min(c - n // 2, len(events) - n))
    return slice(a, min(len(events), a + n))


def accumulate_frames(events: EventStream, t_ref: np.ndarray, cfg: AccumulateConfig, warper: EventWarper | None = None,
                      gyro: GyroRotation | None = None, R_c_i: np.ndarray | None = None,
                      events_out: list | None = None):
    """Edge images (K, H, W) float32 of the events around each reference time, warped to it by the gyro rotation
    when ``warper``, ``gyro`` and ``R_c_i`` are given (module docstring, steps 1-3). ``events_out``: a list that
    gets each frame's (warped pixels (N, 2), OFF mask (N,))."""
    W, H = int(events.width), int(events.height)
    out = np.zeros((len(t_ref), H, W), np.float32)
    dt_i = int(round(float(cfg.dt_c_to_i_s) * 1e9))
    for k, tr in enumerate(t_ref):
        s = _frame_slice(events, int(tr), cfg)
        x, y, t = events.x[s], events.y[s], events.t_ns[s]
        if len(t) == 0:
            if events_out is not None:
                events_out.append((np.zeros((0, 2)), np.zeros(0, bool)))
            continue
        if gyro is None or warper is None or R_c_i is None:
            uv = np.stack([x, y], 1).astype(np.float64)
        else:
            # one rotation per 0.25 ms bin (the rotation changes by < 0.01 deg inside one at 1 rad/s)
            b = ((t - t[0]) // 250_000).astype(np.int64)
            t_bin = t[0] + np.arange(int(b.max()) + 1) * 250_000 + 125_000
            R_i = gyro.at(t_bin + dt_i)
            R_ref = gyro.at(np.array([int(tr) + dt_i]))[0]
            R_ck_c = R_c_i @ np.einsum("ji,njk->nik", R_ref, R_i) @ R_c_i.T
            uv = warper.warp(x, y, R_ck_c[b])
        out[k] = splat(uv, W, H)
        if events_out is not None:
            events_out.append((uv, ~events.polarity[s]))
    if cfg.edge_sigma_px > 0:
        for k in range(len(out)):
            out[k] = cv2.GaussianBlur(out[k], (0, 0), float(cfg.edge_sigma_px))
    return out


def _detect_frames(events, board, t_ref, cfg, diag=None, **warp):
    P = board.num_points
    ts, pix, val, found, images = [], [], [], [], []
    edges = None
    discs = cfg.polarity_offset and board.is_circle_grid
    fits, frame_events = [], []
    for k, tr in enumerate(t_ref):
        if k % 16 == 0:  # 16 frames at a time: bounded memory on large sensors and long recordings
            frame_events = [] if discs else None
            edges = accumulate_frames(events, t_ref[k:k + 16], cfg, events_out=frame_events, **warp)
        pat = pattern_image(edges[k % 16], cfg)
        got = None if pat is None else _detect(pat, board, cfg)
        if got is not None and cfg.max_point_residual_px > 0:
            kept = reject_outlier_points(board.points()[:, :2], got[0], got[1], cfg.max_point_residual_px)
            if kept.sum() < max(6, 0.8 * got[1].sum()):
                got = None
            elif not kept.all() or not got[1].all():
                got = (np.where(kept[:, None], got[0], -1.0), kept)
        found.append("not found" if got is None else
                     ("complete" if got[1].all() else f"partial {int(got[1].sum())} points"))
        if cfg.keep_images:  # one image per frame, aligned with ``found``
            images.append(pat if pat is not None else np.zeros(edges.shape[1:], np.uint8))
        if got is not None:
            ts.append(int(tr))
            pix.append(got[0])
            val.append(got[1])
            if discs:
                fits.append(fit_disc_offsets(*frame_events[k % 16], got[0], got[1]))
    if discs and ts:
        pix, val = _without_polarity_offset(pix, val, fits, diag)
    if board.type in (BoardType.CHESSBOARD, BoardType.SYMMETRIC_GRID):
        pix, val = consistent_labelling(pix, val)
    valid = np.stack(val) if ts else np.zeros((0, P), bool)
    det = GridDetections(np.asarray(ts, np.int64), np.stack(pix) if ts else np.zeros((0, P, 2)), valid,
                         board.points(), events.width, events.height, events.name, valid.all(axis=1))
    if diag is not None:
        diag.found, diag.images = found, images
    return det


def _without_polarity_offset(pix: list, val: list, fits: list, diag, min_discs: int = 50):
    """The circle centres moved to their offset-free fits at the recording's median polarity edge offset
    (:mod:`ekalibr_torch.events._disc_offset`); discs whose fit failed are dropped from their view."""
    ok_all = np.concatenate([f[3] for f in fits])
    if ok_all.sum() < min_discs:
        if diag is not None:
            diag.messages.append(f"polarity edge offset not estimated: {int(ok_all.sum())} disc fits, need "
                                 f"{min_discs}; centres as detected")
        return pix, val
    e = float(np.median(np.concatenate([f[1][f[3]] for f in fits])))
    out_p, out_v = [], []
    for p, v, (c_free, e_free, J, ok) in zip(pix, val, fits):
        v = v & ok
        out_p.append(np.where(v[:, None], offset_free_centres(c_free, e_free, J, e), -1.0))
        out_v.append(v)
    if diag is not None:
        diag.edge_offset_px = e
        diag.messages.append(f"polarity edge offset {e:+.3f} px (median of {int(ok_all.sum())} disc fits; OFF edges "
                             "fire deeper in the dark): centres corrected")
    return out_p, out_v


def consistent_labelling(pix: list, val: list) -> tuple[list, list]:
    """One labelling of a 180-degree symmetric board (chessboard, symmetric circle grid) across the frames.

    OpenCV may return such a board's points in reverse order, and an event frame cannot tell its colours
    apart (the pattern image's sign is unknown), so even an odd x even chessboard is ambiguous. Each
    detection takes the order (as found, or reversed) closer to the previous detection's points: the board
    moves a few pixels between frames, a flip moves every point by up to the board's size. The first
    detection fixes the board frame (either choice is a rigid board frame: the point set is symmetric).
    """
    out_p, out_v = [], []
    for p, v in zip(pix, val):
        if out_p:
            q, w = out_p[-1], out_v[-1]
            both, both_r = v & w, v[::-1] & w
            d = np.linalg.norm(p[both] - q[both], axis=1).mean() if both.any() else np.inf
            d_r = np.linalg.norm(p[::-1][both_r] - q[both_r], axis=1).mean() if both_r.any() else np.inf
            if d_r < d:
                p, v = p[::-1].copy(), v[::-1].copy()
        out_p.append(p)
        out_v.append(v)
    return out_p, out_v


# ------------------------------------------------------------------------------------ R_c_i from a first pass
def _first_pass_intrinsics(det: GridDetections, W: int, H: int):
    """(K, dist) from OpenCV's calibrateCamera on the complete detections, or None."""
    idx = np.nonzero(det.complete)[0]
    if idx.size < 4:
        return None
    sel = idx[np.linspace(0, idx.size - 1, min(idx.size, 40)).astype(int)]  # bounded cost
    obj = [det.board_points.astype(np.float32) for _ in sel]
    img = [det.pixels[g].astype(np.float32) for g in sel]
    try:  # k3 fixed: a guess for the warp, from few views
        rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, (W, H), None, None, flags=cv2.CALIB_FIX_K3)
    except cv2.error:
        return None
    return (K, dist.ravel()) if np.isfinite(rms) and rms < 5.0 else None


def estimate_R_c_i(det: GridDetections, K: np.ndarray, dist: np.ndarray, gyro: GyroRotation, dt_i_ns: int = 0,
                   max_gap_ns: int = 400_000_000) -> tuple[np.ndarray, float] | None:
    """Camera-from-IMU rotation from PnP orientations of consecutive detections and the integrated gyro.

    ``rotvec(R_c(t_a)^T R_c(t_b)) = R_c_i rotvec(R_i(t_a)^T R_i(t_b))`` for every pair of detections
    closer than ``max_gap_ns`` (the gyro's drift over it is negligible; longer pairs rotate more, so the PnP
    noise matters less) whose rotation angles agree, solved by Kabsch and refitted without the outlying pairs.

    Returns:
        (R_c_i (3, 3), RMS angle residual in degrees) or None (fewer than 5 pairs, or a degenerate motion).
    """
    R_c, t = [], []
    for g in range(len(det)):
        v = det.valid[g]
        if v.sum() < 6:
            continue
        ok, rvec, _ = cv2.solvePnP(det.board_points[v], det.pixels[g][v], K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if ok:
            R_c.append(_rotvec_to_matrix(rvec.ravel())[0].T)  # R_w_c (board -> camera inverse)
            t.append(int(det.t_ns[g]))
    if len(R_c) < 6:
        return None
    R_c, t = np.stack(R_c), np.asarray(t, np.int64)
    R_i = gyro.at(t + dt_i_ns)
    a_c, a_i = [], []
    pairs = [(g, h) for g in range(len(t)) for h in range(g + 1, len(t)) if t[h] - t[g] <= max_gap_ns]
    for g, h in pairs:
        rc = _matrix_to_rotvec(R_c[g].T @ R_c[h])[0]
        ri = _matrix_to_rotvec(R_i[g].T @ R_i[h])[0]
        # the angles must agree (a pair whose PnP flipped the board's labelling, or failed, does not)
        if np.linalg.norm(rc) > math.radians(0.5) and abs(np.linalg.norm(rc) - np.linalg.norm(ri)) < \
                max(math.radians(1.0), 0.25 * np.linalg.norm(ri)):
            a_c.append(rc)
            a_i.append(ri)
    if len(a_c) < 5:
        return None
    a_c, a_i = np.asarray(a_c), np.asarray(a_i)
    use = np.ones(len(a_c), bool)
    for _ in range(3):  # Kabsch, then again without the pairs far off the fit
        U, s, Vt = np.linalg.svd(a_c[use].T @ a_i[use])
        if s[1] < 1e-3 * s[0]:
            return None  # rotation about one axis only: R_c_i is not determined
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        res = np.linalg.norm(a_c - a_i @ R.T, axis=1)
        use = res <= max(3.0 * float(np.median(res[use])), math.radians(0.2))
        if use.sum() < 5:
            return None
    res = np.degrees(res[use])
    return R, float(np.sqrt(np.mean(res ** 2)))


# ---------------------------------------------------------------------------------------------- entry point
def extract_accumulated(events: EventStream, board: CalibrationBoard, config: AccumulateConfig | None = None,
                        imu: ImuSamples | None = None) -> tuple[GridDetections, AccumulateDiagnostics]:
    """Board observations from accumulated (gyro-compensated) event frames of a moving event camera.

    Args:
        events: one camera's events.
        board: circle grid, chessboard, AprilGrid or ChArUco (whatever ``frames.detect_points`` finds).
        config: AccumulateConfig.
        imu: the IMU whose gyro compensates the rotation (None: no compensation).

    Returns:
        GridDetections (one observation per frame in which the board was found, stamp = the frame's
        reference time in int64 ns on the camera clock; AprilGrid / ChArUco views may be partial) and
        AccumulateDiagnostics.

    Raises:
        ConfigError: ``compensation=gyro`` without an IMU.
    """
    cfg = config or AccumulateConfig()
    diag = AccumulateDiagnostics(num_events=len(events))
    mode = cfg.compensation
    if mode == "gyro" and imu is None:
        raise ConfigError(f"stages.frontend.accumulate.compensation=gyro: camera {events.name!r} has no IMU in the "
                          "recording (use compensation=none or auto)")
    if mode == "auto":
        mode = "gyro" if imu is not None else "none"
    t_ref = frame_times(events, cfg) if len(events) else np.zeros(0, np.int64)
    diag.num_frames = int(len(t_ref))
    W, H = int(events.width), int(events.height)
    if cfg.intrinsics is not None:
        fx, fy, cx, cy = (float(v) for v in cfg.intrinsics)
        K, dist = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), np.asarray(cfg.dist or (0.0,) * 5, np.float64)
    else:
        K, dist = None, None
    R_c_i = None if cfg.q_c_i_wxyz is None else quat_to_matrix(
        torch.tensor(cfg.q_c_i_wxyz, dtype=torch.float64)).numpy()
    if mode == "none" or len(t_ref) == 0:
        det = _detect_frames(events, board, t_ref, cfg, diag)
        diag.messages.append(f"{len(t_ref)} frames ({_layout(cfg)}), no motion compensation"
                             + ("" if imu is None else " (compensation=none)") + f": board found in {len(det)}")
        return det, diag
    gyro = GyroRotation(imu)
    dt_i = int(round(float(cfg.dt_c_to_i_s) * 1e9))
    if K is None or R_c_i is None:
        # guesses only: no polarity refit of the circle centres in this pass
        first = _detect_frames(events, board, t_ref, dataclasses.replace(cfg, polarity_offset=False))
        diag.first_pass_detections = int(len(first))
        if K is None:
            got = _first_pass_intrinsics(first, W, H) if len(first) >= cfg.min_pass_detections else None
            if got is not None:
                K, dist = got
        if K is not None and R_c_i is None and len(first) >= cfg.min_pass_detections:
            est = estimate_R_c_i(first, K, dist, gyro, dt_i)
            if est is not None:
                R_c_i = est[0]
                diag.messages.append(f"R_c_i from the uncompensated pass ({len(first)} detections): "
                                     f"{np.degrees(np.linalg.norm(_matrix_to_rotvec(R_c_i))):.2f} deg, "
                                     f"gyro/PnP residual {est[1]:.2f} deg RMS")
        if K is None or R_c_i is None:
            diag.messages.append(f"no motion compensation: the uncompensated pass found the board in {len(first)} of "
                                 f"{len(t_ref)} frames, too few for the intrinsics guess / camera-IMU rotation "
                                 "(give stages.frontend.accumulate.intrinsics and q_c_i_wxyz)")
            diag.found = []
            det = _detect_frames(events, board, t_ref, cfg, diag)
            diag.messages.append(f"{len(t_ref)} frames ({_layout(cfg)}), uncompensated: board found in {len(det)}")
            return det, diag
    diag.compensation, diag.R_c_i, diag.K = "gyro", R_c_i, K
    warper = EventWarper(K, dist, W, H)
    det = _detect_frames(events, board, t_ref, cfg, diag, warper=warper, gyro=gyro, R_c_i=R_c_i)
    diag.messages.append(f"{len(t_ref)} frames ({_layout(cfg)}), gyro-compensated with {imu.name!r}: board found in "
                         f"{len(det)}" + (f" (uncompensated pass: {diag.first_pass_detections})"
                                          if diag.first_pass_detections else ""))
    return det, diag


def _layout(cfg: AccumulateConfig) -> str:
    return (f"{cfg.events_per_frame} events each" if cfg.events_per_frame is not None
            else f"{cfg.window_ms:g} ms each") + f" at {cfg.rate_hz:g} Hz"
