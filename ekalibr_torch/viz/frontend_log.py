"""The event front end's intermediate images in a rerun recording (``FrontEndConfig(keep_images=True)``).

Entity tree, one 2-D space per camera (pixel units, the image as background; every entity on the ``time``
timeline at the window's trigger time ``WindowImages.t_ns``, one row per kept window):
    cams/<camera>/frontend/time_surface   rr.Image RGB: decayed time surface 255 exp(-(t - T)/decay), red-orange
                                          where the latest event is positive, blue where negative, black: none
    cams/<camera>/frontend/clusters       rr.SegmentationImage (opacity 0.5) of the cluster type per pixel:
                                          0 none (transparent), 1 RUN (amber), 2 CHASE (cyan), 3 OTHER (grey);
                                          the AnnotationContext naming the classes is static on this entity
    cams/<camera>/frontend/normal_flow    rr.Arrows2D from each flow's pixel along nf * ``flow_scale_s``
                                          (default 0.01 s: the displacement in 10 ms), hue = flow direction
    cams/<camera>/frontend/circles        rr.Ellipses2D (closed rr.LineStrips2D where rerun lacks Ellipses2D) of
                                          the window's fitted circles (cx, cy, r): green when the full grid was
                                          recognised in the window, red otherwise
    cams/<camera>/frontend/grid/points    rr.Points2D: the observation of ``detections`` nearest to the window
    cams/<camera>/frontend/grid/rows      rr.LineStrips2D joining consecutive valid points of each board row
                                          (board point order); green: complete grid, orange: tracked incomplete
                                          grid; empty when no observation lies within ``grid_tolerance_s``

Pixels follow the project's OpenCV convention (centre of the top-left pixel at (0, 0)); rerun draws pixel
(u, v) of an image over [u, u+1] x [v, v+1], so every 2-D position is logged shifted by +0.5 px to land on the
pixel centres of the images.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ekalibr_torch._atomic import file_stem

if TYPE_CHECKING:
    from ekalibr_torch.data import GridDetections
    from ekalibr_torch.events import WindowImages

#: rerun's pixel (u, v) covers [u, u+1] x [v, v+1]; OpenCV pixel centres are at integer coordinates
PIXEL_OFFSET = 0.5
#: RGB factors of the time surface: the brightest channel equals the decayed surface value (R for positive,
#: B for negative polarity)
POSITIVE_RGB = np.array([1.0, 0.3, 0.1])
NEGATIVE_RGB = np.array([0.15, 0.5, 1.0])
#: segmentation classes of ``cluster_class_image``: (class id, label, RGBA)
CLUSTER_CLASSES = ((0, "none", (0, 0, 0, 0)), (1, "RUN", (255, 176, 0, 255)), (2, "CHASE", (0, 200, 255, 255)),
                   (3, "OTHER", (170, 170, 170, 255)))
GRID_FOUND_RGB = (0, 220, 0)
GRID_NOT_FOUND_RGB = (255, 60, 60)
COMPLETE_RGB = (0, 200, 0)
TRACKED_RGB = (255, 140, 0)


def time_surface_rgb(im: WindowImages) -> np.ndarray:
    """(H, W, 3) uint8 colour image of the decayed time surface: value ``time_surface`` (recency) times
    ``POSITIVE_RGB`` where ``polarity`` is True, ``NEGATIVE_RGB`` elsewhere (0, black, where no event)."""
    ts = im.time_surface.astype(np.float64)[..., None]
    rgb = np.where(im.polarity[..., None], POSITIVE_RGB, NEGATIVE_RGB)
    return np.rint(ts * rgb).astype(np.uint8)


def cluster_class_image(im: WindowImages) -> np.ndarray:
    """(H, W) uint8 segmentation class per pixel: 0 not in a cluster, else 1 + cluster type (1 RUN, 2 CHASE,
    3 OTHER) of the pixel's cluster."""
    lab = im.cluster_labels
    types = np.asarray(im.cluster_types, np.uint8)
    if types.shape[0] == 0:
        return np.zeros(lab.shape, np.uint8)
    return np.where(lab >= 0, types[np.clip(lab, 0, types.shape[0] - 1)] + 1, 0).astype(np.uint8)


def _hue_rgb(angle: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 fully saturated colour of hue angle/(2 pi) (HSV with s = v = 1)."""
    h6 = (np.mod(angle / (2.0 * np.pi), 1.0) * 6.0)[:, None]
    k = np.mod(np.array([5.0, 3.0, 1.0]) + h6, 6.0)
    return np.rint(255.0 * (1.0 - np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0))).astype(np.uint8)


def _circle_strips(circles: np.ndarray, n: int = 32) -> np.ndarray:
    """(M, n + 1, 2) closed polygons of the circles (M, 3) rows (cx, cy, r)."""
    a = np.linspace(0.0, 2.0 * np.pi, n + 1)
    ring = np.stack([np.cos(a), np.sin(a)], 1)
    return circles[:, None, 0:2] + circles[:, None, 2:3] * ring[None]


def board_rows(board_points: np.ndarray) -> np.ndarray:
    """(P,) int64 row index of each board point: a new row starts where the board y coordinate changes
    between consecutive points (``CalibrationBoard.points`` is row-major)."""
    y = np.asarray(board_points)[:, 1]
    return np.concatenate([[0], np.cumsum(np.abs(np.diff(y)) > 1e-12)]).astype(np.int64)


def row_strips(pixels: np.ndarray, valid: np.ndarray, rows: np.ndarray) -> list[np.ndarray]:
    """Line strips (each (n >= 2, 2)) through consecutive valid points of each board row, in board point order;
    a missing point splits its row (no line across it).

    Args:
        pixels: (P, 2) observed points; valid: (P,) bool; rows: (P,) row index (``board_rows``).
    """
    start = np.ones(rows.shape[0], bool)
    start[1:] = (rows[1:] != rows[:-1]) | ~valid[:-1]
    run = (np.cumsum(start) - 1)[valid]
    pts = pixels[valid]
    cuts = np.nonzero(np.diff(run))[0] + 1
    return [s for s in np.split(pts, cuts) if s.shape[0] >= 2]


def nearest_observation(detections: GridDetections, t_ns: int, tolerance_ns: int) -> int | None:
    """Index of the observation nearest to ``t_ns``, or None when none lies within ``tolerance_ns``."""
    if len(detections) == 0:
        return None
    j = int(np.clip(np.searchsorted(detections.t_ns, t_ns), 1, len(detections) - 1)) if len(detections) > 1 else 0
    if j > 0 and abs(int(detections.t_ns[j - 1]) - t_ns) <= abs(int(detections.t_ns[j]) - t_ns):
        j -= 1
    return j if abs(int(detections.t_ns[j]) - t_ns) <= tolerance_ns else None


def log_frontend(rec, camera: str, images: list[WindowImages], detections: GridDetections | None = None,
                 flow_scale_s: float = 0.01, grid_tolerance_s: float = 0.005) -> None:
    """Log the front end's intermediate images of one camera (entity tree in the module docstring).

    Args:
        rec: an ``rr.RecordingStream``.
        camera: camera name (sanitised into the entity path as in ``log_calibration``).
        images: the kept windows, ``FrontEndDiagnostics.images`` (``keep_images_every`` subsamples them).
        detections: the camera's observations; the grid of the observation nearest to each window's time
            (within ``grid_tolerance_s``) is drawn. None: no grid entity.
        flow_scale_s: arrows are nf * flow_scale_s pixels long (nf in px/s): the motion of the edge in that time.
        grid_tolerance_s: largest |observation time - window time| for a grid to be drawn, seconds.

    Every entity gets one row per window (an empty batch where the window has no flow, circle or grid), so a
    window's entities never show leftovers of an earlier window. The ``time`` cursor of ``rec`` is reset
    afterwards.
    """
    import rerun as rr

    base = f"cams/{file_stem(camera)}/frontend"
    rec.log(f"{base}/clusters", rr.AnnotationContext([rr.AnnotationInfo(id=i, label=lab, color=col)
                                                        for i, lab, col in CLUSTER_CLASSES]), static=True)
    rows = board_rows(detections.board_points) if detections is not None else None
    tol_ns = int(round(grid_tolerance_s * 1e9))
    has_ellipses = hasattr(rr, "Ellipses2D")
    for im in images:
        t = int(im.t_ns)
        rec.set_time("time", duration=np.timedelta64(t, "ns"))
        rec.log(f"{base}/time_surface", rr.Image(time_surface_rgb(im)))
        rec.log(f"{base}/clusters", rr.SegmentationImage(cluster_class_image(im), opacity=0.5))
        fl = np.asarray(im.flows, np.float64).reshape(-1, 4)
        rec.log(f"{base}/normal_flow", rr.Arrows2D(origins=fl[:, 0:2] + PIXEL_OFFSET, vectors=fl[:, 2:4] * flow_scale_s,
                                                   colors=_hue_rgb(np.arctan2(fl[:, 3], fl[:, 2])), radii=0.25))
        c = np.asarray(im.circles, np.float64).reshape(-1, 3)
        colour = GRID_FOUND_RGB if im.grid_found else GRID_NOT_FOUND_RGB
        if has_ellipses:
            rec.log(f"{base}/circles", rr.Ellipses2D(centers=c[:, 0:2] + PIXEL_OFFSET, half_sizes=c[:, [2, 2]],
                                                     colors=colour, line_radii=0.3))
        else:  # older rerun versions have no Ellipses2D
            rec.log(f"{base}/circles", rr.LineStrips2D(list(_circle_strips(c) + PIXEL_OFFSET), colors=colour,
                                                       radii=0.3))
        if detections is not None:
            g = nearest_observation(detections, t, tol_ns)
            if g is None:
                pts, strips, colour = np.zeros((0, 2)), [], COMPLETE_RGB
            else:
                px, ok = detections.pixels[g] + PIXEL_OFFSET, detections.valid[g]
                pts, strips = px[ok], row_strips(px, ok, rows)
                colour = COMPLETE_RGB if detections.complete[g] else TRACKED_RGB
            rec.log(f"{base}/grid/points", rr.Points2D(pts, colors=colour, radii=1.5))
            rec.log(f"{base}/grid/rows", rr.LineStrips2D(strips, colors=colour, radii=0.4))
    rec.reset_time()
