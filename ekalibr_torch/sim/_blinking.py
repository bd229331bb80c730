"""Simulated blinking board: a still event camera in front of a monitor that flashes a pattern, view after view.

Each view is a camera pose (random tilt up to ``max_tilt_deg`` about the board's x/y axes, random roll, the
board centre near the optical axis, every board point at least ``margin_px`` inside the image). The monitor
alternates between the pattern (``white`` squares, ``black`` squares) and all ``black``, ``periods_per_view``
times at ``blink_hz``; between views the camera moves for ``gap_s`` (only background noise is generated
then). Events follow the log-intensity contrast model of the main simulator: a pixel whose log intensity
changes by dL at a switch fires ``floor(|dL| / C)`` events of the sign of dL, C drawn per pixel from
N(contrast, contrast_sigma) (threshold mismatch), spread over ``latency_ms`` after the switch plus an
exponential jitter; intensities come from the library's anti-aliased board renderer through the camera's
distortion (sim._render), so edge pixels fire fewer events. Ground truth: the camera model and the board
poses.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import torch

from ekalibr_torch.data import BoardType, CalibrationBoard, EventStream
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.sim._config import CameraSpec
from ekalibr_torch.sim._geometry import make_camera_model, pixel_rays, project_np, rotvec_to_matrix_np, to_camera
from ekalibr_torch.sim._render import BoardScene, homography_inv, render_intensity


@dataclass
class BlinkingScenario:
    """A blinking-board recording (``kind: blinking`` in a configs/sim YAML file).

    Attributes:
        camera: the event camera (``kind`` ignored); extrinsics unused.
        board: chessboard or circle grid shown on the monitor.
        views, periods_per_view, blink_hz, gap_s: recording layout (one period = pattern on + all black).
        distance_m, max_tilt_deg, max_roll_deg, margin_px: view poses.
        white, black: monitor intensities of the pattern (relative, > 0).
        contrast, contrast_sigma: log-intensity event threshold and its per-pixel spread.
        latency_ms, jitter_ms: events of one switch are spread over latency_ms, plus an exponential jitter.
        background_rate_hz: per-pixel noise event rate.
    """

    name: str = "blinking"
    camera: CameraSpec = field(default_factory=lambda: CameraSpec(
        name="cam0", width=240, height=180, fx=210.0, fy=209.0, cx=121.3, cy=88.6, dist=(-0.28, 0.09, 0.0005,
                                                                                        -0.0003, 0.0)))
    board: CalibrationBoard = field(default_factory=lambda: CalibrationBoard(BoardType.CHESSBOARD, 9, 6, 0.03))
    views: int = 150  # the fewest that meet fx, fy 0.3 %, cx, cy 0.5 px on seeds 0-3 (configs/sim/blinking.yaml)
    periods_per_view: int = 3
    blink_hz: float = 15.0
    gap_s: float = 0.2
    distance_m: float = 0.45
    max_tilt_deg: float = 40.0
    max_roll_deg: float = 15.0
    margin_px: float = 6.0
    white: float = 1.0
    black: float = 0.08
    contrast: float = 0.5
    contrast_sigma: float = 0.05
    latency_ms: float = 2.0
    jitter_ms: float = 0.5
    background_rate_hz: float = 0.2

    def __post_init__(self) -> None:
        if self.board.partial_views:
            raise ConfigError(f"blinking scenario: board.type {self.board.type.value!r}: the renderer draws "
                              "chessboards and circle grids")
        for f in ("views", "periods_per_view"):
            if int(getattr(self, f)) < 1:
                raise ConfigError(f"blinking scenario: {f} must be >= 1, got {getattr(self, f)}")
        for f in ("blink_hz", "distance_m", "white", "black", "contrast"):
            if not float(getattr(self, f)) > 0:
                raise ConfigError(f"blinking scenario: {f} must be > 0, got {getattr(self, f)}")
        if not self.white > self.black:
            raise ConfigError(f"blinking scenario: white ({self.white}) must exceed black ({self.black})")


@dataclass
class BlinkingResult:
    events: EventStream
    camera: object  # the true CameraModel
    R_c_w: np.ndarray  # (V, 3, 3) board poses of the views
    p_c_w: np.ndarray  # (V, 3)
    view_span_ns: np.ndarray  # (V, 2) the still interval of each view
    scenario: BlinkingScenario


def blinking_from_dict(d: dict) -> BlinkingScenario:
    """BlinkingScenario from a YAML mapping (``kind: blinking``; camera and board as mappings)."""
    d = {k: v for k, v in dict(d).items() if k not in ("kind", "duration_s")}
    known = {f.name for f in fields(BlinkingScenario)}
    if set(d) - known:
        raise ConfigError(f"blinking scenario: unknown key(s) {sorted(set(d) - known)}; expected {sorted(known)}")
    if "camera" in d:
        cam = dict(d["camera"])
        for k in ("dist", "q_br_cj_wxyz", "p_br_cj"):
            if k in cam:
                cam[k] = tuple(cam[k])
        cam.pop("events", None), cam.pop("frames", None)
        d["camera"] = CameraSpec(**cam)
    if "board" in d:
        d["board"] = CalibrationBoard(**dict(d["board"]))
    return BlinkingScenario(**d)


def _poses(sc: BlinkingScenario, cam, rng: np.random.Generator):
    pts = sc.board.points()
    centre = 0.5 * (pts.min(0) + pts.max(0))
    W, H = int(sc.camera.width), int(sc.camera.height)
    R_all, p_all = [], []
    tries = 0
    while len(R_all) < sc.views:
        tries += 1
        if tries > 200 * sc.views:
            raise ConfigError("blinking scenario: cannot place the board fully in view; reduce distance_m / tilt")
        tilt = np.deg2rad(sc.max_tilt_deg) * rng.uniform(-1, 1, 2)
        roll = np.deg2rad(sc.max_roll_deg) * rng.uniform(-1, 1)
        R_w_c = rotvec_to_matrix_np(np.array([tilt[0], tilt[1], 0.0])) @ rotvec_to_matrix_np(np.array([0, 0, roll]))
        d = sc.distance_m * rng.uniform(0.8, 1.25)
        shift = rng.uniform(-0.25, 0.25, 2) * d * np.array([W / sc.camera.fx, H / sc.camera.fy])
        p_w_c = centre - R_w_c @ np.array([shift[0], shift[1], d])
        R_c_w = R_w_c.T
        p_c = (pts - p_w_c) @ R_w_c  # board points in the camera
        uv, ok = project_np(cam, p_c)
        m = sc.margin_px
        if ok.all() and (uv[:, 0] > m).all() and (uv[:, 0] < W - 1 - m).all() and (uv[:, 1] > m).all() \
                and (uv[:, 1] < H - 1 - m).all():
            R_all.append(R_w_c)
            p_all.append(p_w_c)
    R_w_c = np.stack(R_all)
    p_w_c = np.stack(p_all)
    return R_w_c, p_w_c


def simulate_blinking(sc: BlinkingScenario, seed: int = 0) -> BlinkingResult:
    """Events of a blinking-board recording and its ground truth (module docstring)."""
    rng = np.random.default_rng([seed, 0xB11C])
    cam = make_camera_model(sc.camera)
    W, H = int(sc.camera.width), int(sc.camera.height)
    R_w_c, p_w_c = _poses(sc, cam, rng)
    rays, ok = pixel_rays(cam)
    scene = BoardScene(sc.board, 1e-4 if sc.board.type == BoardType.CHESSBOARD else sc.board.radius * 1.05,
                       float(sc.white), float(sc.black), float(sc.black))
    with torch.no_grad():
        I_on = render_intensity(scene, torch.as_tensor(rays, dtype=torch.float32), torch.as_tensor(ok),
                                homography_inv(R_w_c, p_w_c), float(sc.camera.fx), float(sc.camera.fy)).numpy()
    dL = np.log(np.maximum(I_on, 1e-6)) - np.log(float(sc.black))  # (V, N): off -> on
    C = np.maximum(rng.normal(sc.contrast, sc.contrast_sigma, W * H), 0.2 * sc.contrast)
    period = 1.0 / float(sc.blink_hz)
    view_len = sc.periods_per_view * period
    xs, ys, ts, ps, spans = [], [], [], [], []
    t0 = 0.05
    for v in range(sc.views):
        n = np.floor(np.abs(dL[v]) / C).astype(np.int64)
        pix = np.repeat(np.arange(W * H), n)
        rank = np.arange(pix.size) - np.repeat(np.cumsum(n) - n, n)  # 0..n-1 within a pixel
        frac = (rank + rng.random(pix.size)) / np.repeat(np.maximum(n, 1), n)
        for k in range(sc.periods_per_view):
            for sw, pol in ((0.0, True), (0.5, False)):  # pattern on (ON events), pattern off (OFF events)
                t_sw = t0 + k * period + sw * period
                t = t_sw + frac * sc.latency_ms * 1e-3 + rng.exponential(sc.jitter_ms * 1e-3, pix.size)
                xs.append(pix % W), ys.append(pix // W), ts.append(t), ps.append(np.full(pix.size, pol))
        spans.append((t0, t0 + view_len))
        t0 += view_len + sc.gap_s
    t_end = t0
    n_bg = int(rng.poisson(sc.background_rate_hz * W * H * t_end))
    pix = rng.integers(0, W * H, n_bg)
    xs.append(pix % W), ys.append(pix // W), ts.append(rng.uniform(0, t_end, n_bg)), ps.append(rng.random(n_bg) < 0.5)
    t = np.concatenate(ts)
    o = np.argsort(t, kind="stable")
    ev = EventStream(np.concatenate(xs)[o].astype(np.int16), np.concatenate(ys)[o].astype(np.int16),
                     np.rint(t[o] * 1e9).astype(np.int64), np.concatenate(ps)[o], W, H, sc.camera.name)
    R_c_w = np.swapaxes(R_w_c, 1, 2)
    p_c_w = -np.einsum("kij,kj->ki", R_c_w, p_w_c)
    return BlinkingResult(ev, cam, R_c_w, p_c_w, np.rint(np.asarray(spans) * 1e9).astype(np.int64), sc)
