"""Scenario description of a simulated rig: board, IMUs, cameras, trajectory (plain dataclasses).

Every field is plain data (floats, ints, strings, tuples) so that a scenario round-trips through YAML
(``configs/sim/*.yaml`` mirror these classes; see :func:`scenario_from_dict` / :func:`scenario_to_dict`).
:func:`validate_scenario` checks a scenario before anything is simulated and raises
:class:`~ekalibr_torch.errors.ConfigError` naming the offending field.

Conventions (docs/conventions.md): rotations of extrinsics are unit quaternions (w, x, y, z) named
``q_br_bi_wxyz`` (maps vectors in the IMU frame ``bi`` into the reference-IMU frame ``br``), positions
``p_br_bi`` are the origin of ``bi`` in ``br`` (metres), time offsets ``dt_bi_to_br`` are seconds with
``t_br = t_bi + dt_bi_to_br``. Cameras use ``cj`` in place of ``bi``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ekalibr_torch.data.board import BoardType, CalibrationBoard
from ekalibr_torch.errors import ConfigError

TRAJECTORY_MODES = ("handheld", "pure_rotation", "single_axis", "constant_velocity", "near_static", "static")
VIEW_MODES = ("full", "partial", "leave")
CAMERA_KINDS = ("event", "frame")
CAMERA_MODELS = ("pinhole_radtan", "kb4")
SCENE_KINDS = ("board", "texture")
IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)


@dataclass
class ImuSpec:
    """One IMU: extrinsics to the reference IMU, time offset, intrinsics and noise.

    Attributes:
        name: unique sensor name (also its topic stem in bags).
        rate_hz: sample rate, Hz (> 0).
        q_br_bi_wxyz, p_br_bi: rotation (w, x, y, z) and position (m) of the IMU in the reference frame br.
            The reference IMU must have the identity and zero.
        dt_bi_to_br: time offset, seconds (t_br = t_bi + dt); 0 for the reference IMU.
        gyro_noise_density: white-noise density sigma_g, rad/s/sqrt(Hz) (> 0).
        accel_noise_density: white-noise density sigma_a, m/s^2/sqrt(Hz) (> 0).
        gyro_random_walk, accel_random_walk: bias random-walk densities, rad/s^2/sqrt(Hz), m/s^3/sqrt(Hz) (>= 0).
        gyro_bias, accel_bias: biases at the start of the recording, rad/s and m/s^2.
        gyro_map, accel_map: eKalibr MAP_COEFF (v1..v6) of the upper-triangular scale/misalignment matrix.
        q_g_a_wxyz: eKalibr SO3_AtoG, rotation from the accelerometer to the gyroscope triad.
        add_noise: False gives exact model outputs (white noise and bias random walk switched off; the
            densities are still declared in the ImuSamples container).
    """

    name: str = "imu0"
    rate_hz: float = 200.0
    q_br_bi_wxyz: tuple = IDENTITY_Q
    p_br_bi: tuple = (0.0, 0.0, 0.0)
    dt_bi_to_br: float = 0.0
    gyro_noise_density: float = 1.87e-4
    accel_noise_density: float = 1.86e-3
    gyro_random_walk: float = 2.66e-5
    accel_random_walk: float = 4.33e-4
    gyro_bias: tuple = (0.0, 0.0, 0.0)
    accel_bias: tuple = (0.0, 0.0, 0.0)
    gyro_map: tuple = (1.0, 1.0, 1.0, 0.0, 0.0, 0.0)
    accel_map: tuple = (1.0, 1.0, 1.0, 0.0, 0.0, 0.0)
    q_g_a_wxyz: tuple = IDENTITY_Q
    add_noise: bool = True


@dataclass
class EventSpec:
    """Event-sensor model (ESIM-like, on log intensity).

    Attributes:
        threshold_pos, threshold_neg: mean contrast thresholds C+ / C- on log intensity (> 0).
        threshold_sigma: standard deviation of the per-pixel thresholds (fixed per pixel), log units (>= 0).
        refractory_s: after an event a pixel drops events for this long, seconds (>= 0).
        background_rate_hz: rate of background-noise events per pixel, Hz (>= 0), random polarity.
        hot_pixels: number of hot pixels (>= 0); each fires at ``hot_pixel_rate_hz``.
        hot_pixel_rate_hz: event rate of a hot pixel, Hz (>= 0).
        max_pixel_motion: the adaptive render step keeps every board point's image motion below this many
            pixels between two render steps (0 < value <= 1).
        max_step_s: upper bound of the render step, seconds (> 0).
        log_eps: intensities are mapped to log(I + log_eps), I in [0, 1] (> 0).
        random_initial_reference: start every pixel's reference level at a random fraction of its thresholds
            (real sensors are not in phase); False starts at the rendered log intensity.
    """

    threshold_pos: float = 0.3
    threshold_neg: float = 0.3
    threshold_sigma: float = 0.03
    refractory_s: float = 1e-4
    background_rate_hz: float = 0.05
    hot_pixels: int = 0
    hot_pixel_rate_hz: float = 50.0
    max_pixel_motion: float = 0.25
    max_step_s: float = 2e-3
    log_eps: float = 1e-3
    random_initial_reference: bool = True


@dataclass
class FrameSpec:
    """Frame-camera model: rate, exposure (motion blur), gain and noise.

    Attributes:
        rate_hz: frame rate, Hz (> 0).
        exposure_s: exposure time, seconds (>= 0; 0 renders an instantaneous image without blur).
            Stamps are at mid-exposure.
        gain_dn: digital number of a white (I = 1) pixel (0 < gain <= 255 for no clipping of white).
        offset_dn: black level, DN (>= 0).
        read_noise_dn: Gaussian noise standard deviation, DN (>= 0).
        shot_noise: True adds Poisson-like noise with variance = signal (DN) (>= 0).
        max_blur_step_px: sub-exposure renders keep the image motion below this many pixels (> 0).
        color: True writes bgr8 images (three equal channels), False mono8.
    """

    rate_hz: float = 20.0
    exposure_s: float = 0.004
    gain_dn: float = 220.0
    offset_dn: float = 8.0
    read_noise_dn: float = 1.5
    shot_noise: bool = True
    max_blur_step_px: float = 0.5
    color: bool = False


@dataclass
class CameraSpec:
    """One camera (event or frame), its intrinsics and extrinsics to the reference IMU.

    Attributes:
        name: unique sensor name.
        kind: "event" or "frame".
        model: "pinhole_radtan" (dist = k1, k2, p1, p2, k3, OpenCV order) or "kb4" (dist = k1..k4).
        width, height: image size in pixels.
        fx, fy, cx, cy: pinhole intrinsics, pixels (OpenCV convention: pixel centres at integers).
        dist: distortion coefficients of the model.
        q_br_cj_wxyz, p_br_cj: rotation (w, x, y, z) and position (m) of the camera in br.
        dt_cj_to_br: time offset, seconds (t_br = t_cj + dt).
        events, frames: sensor models (the one matching ``kind`` is used).
    """

    name: str = "cam0"
    kind: str = "event"
    model: str = "pinhole_radtan"
    width: int = 346
    height: int = 260
    fx: float = 300.0
    fy: float = 300.0
    cx: float = 172.5
    cy: float = 129.5
    dist: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    q_br_cj_wxyz: tuple = IDENTITY_Q
    p_br_cj: tuple = (0.0, 0.0, 0.0)
    dt_cj_to_br: float = 0.0
    events: EventSpec = field(default_factory=EventSpec)
    frames: FrameSpec = field(default_factory=FrameSpec)


@dataclass
class TrajectorySpec:
    """Design of the ground-truth motion (see ``_trajectory.py`` for the formulas).

    The designed frame is the *view* frame v (camera axes: z towards the board): the first camera if the rig
    has cameras (so camera 0 follows the design exactly), else the reference IMU.

    Attributes:
        mode: "handheld" (default smooth 6-DoF), "pure_rotation" (position fixed), "single_axis" (rotation
            about ``axis_v`` only, position fixed), "constant_velocity" (fixed orientation, constant velocity
            ``velocity_w``), "near_static" (tiny motion), "static" (no motion at all).
        view: "full" keeps the whole board in view of the view camera, "partial" sweeps it partly out of the
            image, "leave" pans away from the board for a while in the middle of the recording.
        distance_m: mean distance from the view camera to the board centre, metres (> 0).
        roll_deg: nominal rotation of the view camera about its optical axis, degrees (90 puts the long side
            of an 11-row grid along the image width).
        angular_rate_rms: target RMS angular rate of the view frame, rad/s (>= 0; handheld and rotation modes).
        acceleration_rms: target RMS linear acceleration of the view frame, m/s^2 (>= 0; handheld).
        rotation_amplitude_deg: amplitude of the orientation wobble, degrees (>= 0).
        position_amplitude_m: maximum amplitude of the translation along (x, y, z) of the board frame, metres.
        num_harmonics: sinusoids per axis (>= 1).
        axis_v: rotation axis in the view frame for "single_axis".
        velocity_w: velocity in the board frame for "constant_velocity", m/s.
        knot_dt_s: knot spacing of the ground-truth splines, seconds (0 < value <= 0.01).
        seed: seed of the random phases/frequencies; None uses the simulation seed.
    """

    mode: str = "handheld"
    view: str = "full"
    distance_m: float = 1.0
    roll_deg: float = 90.0
    angular_rate_rms: float = 0.5
    acceleration_rms: float = 1.0
    rotation_amplitude_deg: float = 12.0
    position_amplitude_m: tuple = (0.15, 0.12, 0.2)
    num_harmonics: int = 3
    axis_v: tuple = (0.0, 0.0, 1.0)
    velocity_w: tuple = (0.004, 0.002, 0.01)
    knot_dt_s: float = 0.01
    seed: int | None = None


@dataclass
class TextureSpec:
    """Random smooth texture at infinity (scene kind "texture"; rendered by ``_texture.py``).

    The texture is painted on the sphere of directions of the board frame w (an environment map at infinite
    distance), so the images depend on the camera rotation only: the pure-rotation warp of contrast
    maximisation is then exact. A smooth Gaussian random field F (unit variance, correlation length
    ``feature_deg``) is stored on a longitude/latitude grid (poles on the w y axis, i.e. up/down) and the
    intensity is ``low + (high - low) * sigmoid(sharpness * F)``: blobs with soft edges.

    Attributes:
        feature_deg: standard deviation of the Gaussian smoothing of the white noise, degrees (> 0).
        resolution_deg: grid spacing of F, degrees (0 < value <= feature_deg / 2).
        sharpness: slope of the sigmoid (> 0); larger gives sharper edges (150: about 0.4 px at f = 200 px).
            Soft edges bias contrast maximisation: the level-crossing events of a soft edge lag behind it
            (in texture_scenario, about -2.5 ms of apparent time offset at sharpness 6, -0.5 ms at 60,
            -0.2 ms at 150).
        low, high: intensities in [0, 1] of the dark and bright parts (low < high).
    """

    feature_deg: float = 2.5
    resolution_deg: float = 0.25
    sharpness: float = 150.0
    low: float = 0.1
    high: float = 0.7


@dataclass
class Scenario:
    """A complete simulated recording.

    Attributes:
        name: scenario name (written into the ground truth).
        duration_s: recording length, seconds (> 0). Every sensor records on its own clock over
            [start_s, start_s + duration_s]; the splines cover [0, duration_s + 2 start_s) on the br clock.
        start_s: first stamp of every sensor, seconds; also the padding of the splines (> max |dt| + 0.05).
        board: the calibration board (asymmetric/symmetric circle grid or chessboard).
        board_margin_m: white paper around the outermost circle centres / corners, metres (> radius).
        board_white, board_black, background: relative intensities in [0, 1] of the paper, the circles
            (or black squares) and the background.
        gravity_w: gravity in the board frame w, m/s^2 (the board frame has y down on an upright board).
        imus: IMU specs; the reference IMU is ``reference_imu`` (default: the first one).
        cameras: camera specs.
        reference_imu: name of the reference IMU, or None for the first IMU.
        detection_rate_hz: rate of the ground-truth grid detections per camera, Hz (> 0).
        detection_noise_px: standard deviation of the pixel noise added to the rig's detections (the truth
            keeps the exact centres), pixels (>= 0).
        min_visible_fraction: a camera whose board is completely visible in less than this fraction of
            the detection times is refused (0 disables the check except for "never visible").
        scene: "board" (the calibration board, with detections) or "texture" (a random smooth texture at
            infinity, ``texture``; event cameras only, no detections; for targetless refinement).
        texture: the texture of the "texture" scene.
    """

    name: str = "davis346_stereo_imu"
    duration_s: float = 30.0
    start_s: float = 0.5
    board: CalibrationBoard = field(default_factory=CalibrationBoard)
    board_margin_m: float = 0.04
    board_white: float = 0.85
    board_black: float = 0.12
    background: float = 0.35
    gravity_w: tuple = (0.35, 9.79, 0.45)
    imus: list = field(default_factory=list)
    cameras: list = field(default_factory=list)
    reference_imu: str | None = None
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)
    detection_rate_hz: float = 50.0
    detection_noise_px: float = 0.3
    min_visible_fraction: float = 0.0
    scene: str = "board"
    texture: TextureSpec = field(default_factory=TextureSpec)

    @property
    def reference_imu_name(self) -> str | None:
        if self.reference_imu is not None:
            return self.reference_imu
        return self.imus[0].name if self.imus else None


def _q_from_rotvec_deg(rx: float, ry: float, rz: float) -> tuple:
    v = np.radians([rx, ry, rz])
    a = float(np.linalg.norm(v))
    if a < 1e-15:
        return IDENTITY_Q
    s = math.sin(a / 2) / a
    return (math.cos(a / 2), float(v[0] * s), float(v[1] * s), float(v[2] * s))


def default_scenario(duration_s: float = 30.0) -> Scenario:
    """A DAVIS346-like stereo event rig with two IMUs looking at the 4x11 asymmetric 50 mm circle grid.

    Two event cameras 346x260 (pinhole + radtan, f about 300 px), two IMUs at 200 Hz with
    sigma_a = 1.86e-3 m/s^2/sqrt(Hz), sigma_g = 1.87e-4 rad/s/sqrt(Hz), non-zero extrinsics and time
    offsets of a few ms to tens of ms, 30 s of hand-held motion at 1 rad/s RMS (the excitation of a real
    calibration recording: EuRoC's imu_april has 1.19 rad/s RMS), orientation wobble 20 deg. The wobble is
    what separates accelerometer biases from the gravity direction (at 12 deg the initial gravity error
    is up to 1.1 deg, at 20 deg <= 0.35 deg); the price is that the board is whole in the images only
    75-85 % of the time (partly visible otherwise).

    The IMUs carry biases and upper-triangular scale/misalignment maps (estimated by the batch stage 2) but
    aligned accelerometer and gyroscope triads (SO3_AtoG = I), the model eKalibr fits (it never frees
    SO3_AtoG). ``configs/sim/misaligned_triads.yaml`` is the variant with 0.1 deg triad misalignments.
    """
    imu0 = ImuSpec(
        name="imu_left", gyro_bias=(2e-3, -1.5e-3, 1e-3), accel_bias=(0.04, -0.03, 0.05),
        gyro_map=(1.002, 0.998, 1.001, 0.0008, -0.0005, 0.0006),
        accel_map=(0.997, 1.003, 1.001, -0.0007, 0.0004, 0.0009),
    )
    imu1 = ImuSpec(
        name="imu_right", q_br_bi_wxyz=_q_from_rotvec_deg(1.5, -2.0, 1.0), p_br_bi=(0.06, 0.004, -0.003),
        dt_bi_to_br=0.004, gyro_bias=(-1e-3, 2.5e-3, -0.5e-3), accel_bias=(-0.05, 0.02, 0.03),
        gyro_map=(0.999, 1.001, 1.002, -0.0004, 0.0007, -0.0003),
        accel_map=(1.002, 0.998, 0.999, 0.0005, -0.0006, 0.0003),
    )
    # camera axes vs IMU axes: DAVIS IMU is nearly aligned with the sensor; add small mounting errors
    cam0 = CameraSpec(
        name="cam_left", fx=301.2, fy=300.4, cx=175.3, cy=128.1, dist=(-0.32, 0.11, 4e-4, -3e-4, 0.0),
        q_br_cj_wxyz=_q_from_rotvec_deg(0.8, -1.1, 0.5), p_br_cj=(0.004, -0.006, 0.012), dt_cj_to_br=0.012,
    )
    cam1 = CameraSpec(
        name="cam_right", fx=298.7, fy=298.1, cx=170.2, cy=131.6, dist=(-0.30, 0.095, -2e-4, 5e-4, 0.0),
        q_br_cj_wxyz=_q_from_rotvec_deg(-1.2, 2.4, -0.7), p_br_cj=(0.068, -0.003, 0.009), dt_cj_to_br=-0.008,
    )
    return Scenario(duration_s=float(duration_s), imus=[imu0, imu1], cameras=[cam0, cam1],
                    trajectory=TrajectorySpec(angular_rate_rms=1.0, rotation_amplitude_deg=20.0))


# ------------------------------------------------------------------------------------------------ validation
def _finite(name: str, value, *, lo=None, lo_strict=False, hi=None, size=None) -> None:
    arr = np.asarray(value, dtype=np.float64) if not isinstance(value, str) else None
    if arr is None:
        raise ConfigError(f"{name}: expected a number, got {value!r}")
    if size is not None and arr.shape != (size,):
        raise ConfigError(f"{name}: expected {size} numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name}: must be finite, got {value!r}")
    if lo is not None and (np.any(arr <= lo) if lo_strict else np.any(arr < lo)):
        raise ConfigError(f"{name}: must be {'>' if lo_strict else '>='} {lo}, got {value!r}")
    if hi is not None and np.any(arr > hi):
        raise ConfigError(f"{name}: must be <= {hi}, got {value!r}")


def _quat(name: str, q) -> None:
    _finite(name, q, size=4)
    n = float(np.linalg.norm(np.asarray(q, dtype=np.float64)))
    if abs(n - 1.0) > 1e-3:  # small rounding in hand-written YAML is normalised away
        raise ConfigError(f"{name}: must be a unit quaternion (w, x, y, z), got norm {n:.6g}")


def validate_scenario(sc: Scenario) -> None:
    """Check every field of a scenario; raise ConfigError naming the first bad field.

    Geometric checks that need the trajectory (board never visible) run in :func:`simulate`, before any
    sensor data is generated.
    """
    if not isinstance(sc.board, CalibrationBoard):
        raise ConfigError(f"board: expected a CalibrationBoard, got {type(sc.board).__name__}")
    if sc.board.type == BoardType.CHARUCO:
        raise ConfigError(f"board: the simulator renders circle grids, chessboards and AprilGrids, not "
                          f"{sc.board.type.value!r}")
    _finite("duration_s", sc.duration_s, lo=0, lo_strict=True)
    _finite("start_s", sc.start_s, lo=0, lo_strict=True)
    _finite("board_margin_m", sc.board_margin_m, lo=0, lo_strict=True)
    if sc.board.is_circle_grid and not sc.board_margin_m > sc.board.radius:
        raise ConfigError(f"board_margin_m: must exceed the circle radius {sc.board.radius} m, got {sc.board_margin_m}")
    for f in ("board_white", "board_black", "background"):
        _finite(f, getattr(sc, f), lo=0, hi=1)
    if not sc.board_white > sc.board_black:
        raise ConfigError("board_white: must be brighter than board_black")
    _finite("gravity_w", sc.gravity_w, size=3)
    _finite("detection_rate_hz", sc.detection_rate_hz, lo=0, lo_strict=True)
    _finite("detection_noise_px", sc.detection_noise_px, lo=0)
    _finite("min_visible_fraction", sc.min_visible_fraction, lo=0, hi=1)

    tr = sc.trajectory
    if tr.mode not in TRAJECTORY_MODES:
        raise ConfigError(f"trajectory.mode: unknown mode {tr.mode!r}; expected one of {list(TRAJECTORY_MODES)}")
    if tr.view not in VIEW_MODES:
        raise ConfigError(f"trajectory.view: unknown view {tr.view!r}; expected one of {list(VIEW_MODES)}")
    _finite("trajectory.distance_m", tr.distance_m, lo=0, lo_strict=True)
    _finite("trajectory.roll_deg", tr.roll_deg)
    _finite("trajectory.angular_rate_rms", tr.angular_rate_rms, lo=0)
    _finite("trajectory.acceleration_rms", tr.acceleration_rms, lo=0)
    _finite("trajectory.rotation_amplitude_deg", tr.rotation_amplitude_deg, lo=0, hi=60)
    _finite("trajectory.position_amplitude_m", tr.position_amplitude_m, lo=0, size=3)
    if int(tr.num_harmonics) < 1:
        raise ConfigError(f"trajectory.num_harmonics: must be >= 1, got {tr.num_harmonics}")
    _finite("trajectory.axis_v", tr.axis_v, size=3)
    if np.linalg.norm(np.asarray(tr.axis_v, dtype=float)) < 1e-9:
        raise ConfigError("trajectory.axis_v: must be a non-zero vector")
    _finite("trajectory.velocity_w", tr.velocity_w, size=3)
    _finite("trajectory.knot_dt_s", tr.knot_dt_s, lo=0, lo_strict=True, hi=0.01)
    if abs(round(tr.knot_dt_s * 1e9) - tr.knot_dt_s * 1e9) > 1e-3:
        raise ConfigError(f"trajectory.knot_dt_s: must be a whole number of nanoseconds, got {tr.knot_dt_s}")

    names: dict[str, str] = {}
    for i, imu in enumerate(sc.imus):
        p = f"imus[{i}]"
        if not isinstance(imu, ImuSpec):
            raise ConfigError(f"{p}: expected an ImuSpec, got {type(imu).__name__}")
        _name(p, imu.name, names)
        _finite(f"{p}.rate_hz", imu.rate_hz, lo=0, lo_strict=True)
        _quat(f"{p}.q_br_bi_wxyz", imu.q_br_bi_wxyz)
        _finite(f"{p}.p_br_bi", imu.p_br_bi, size=3)
        _finite(f"{p}.dt_bi_to_br", imu.dt_bi_to_br)
        for f in ("gyro_noise_density", "accel_noise_density"):
            _finite(f"{p}.{f}", getattr(imu, f), lo=0, lo_strict=True)
        for f in ("gyro_random_walk", "accel_random_walk"):
            _finite(f"{p}.{f}", getattr(imu, f), lo=0)
        for f in ("gyro_bias", "accel_bias"):
            _finite(f"{p}.{f}", getattr(imu, f), size=3)
        for f in ("gyro_map", "accel_map"):
            _finite(f"{p}.{f}", getattr(imu, f), size=6)
            if min(getattr(imu, f)[:3]) <= 0:
                raise ConfigError(f"{p}.{f}: diagonal scale factors (v1, v2, v3) must be > 0")
        _quat(f"{p}.q_g_a_wxyz", imu.q_g_a_wxyz)
        if abs(imu.dt_bi_to_br) > sc.start_s - 0.05:
            raise ConfigError(f"{p}.dt_bi_to_br: |{imu.dt_bi_to_br}| s exceeds start_s - 0.05 = {sc.start_s - 0.05} s")
        if imu.rate_hz * sc.duration_s < 2:
            raise ConfigError(f"{p}.rate_hz: {imu.rate_hz} Hz gives fewer than 2 samples in duration_s")
    if sc.imus:
        ref = sc.reference_imu_name
        idx = [i for i, m in enumerate(sc.imus) if m.name == ref]
        if not idx:
            raise ConfigError(f"reference_imu: {ref!r} is not one of the IMUs {[m.name for m in sc.imus]}")
        r = sc.imus[idx[0]]
        if (np.abs(np.asarray(r.q_br_bi_wxyz) / np.linalg.norm(r.q_br_bi_wxyz) - IDENTITY_Q).max() > 1e-12 or np.abs(r.p_br_bi).max() > 0
                or r.dt_bi_to_br != 0):
            raise ConfigError(f"imus[{idx[0]}]: the reference IMU {ref!r} defines frame br: its q_br_bi_wxyz must be "
                              "the identity, p_br_bi zero and dt_bi_to_br 0")
    elif sc.reference_imu is not None:
        raise ConfigError(f"reference_imu: {sc.reference_imu!r} given but the scenario has no IMU")

    for j, cam in enumerate(sc.cameras):
        p = f"cameras[{j}]"
        if not isinstance(cam, CameraSpec):
            raise ConfigError(f"{p}: expected a CameraSpec, got {type(cam).__name__}")
        _name(p, cam.name, names)
        if cam.kind not in CAMERA_KINDS:
            raise ConfigError(f"{p}.kind: unknown camera kind {cam.kind!r}; expected one of {list(CAMERA_KINDS)}")
        if cam.model not in CAMERA_MODELS:
            raise ConfigError(f"{p}.model: unknown camera model {cam.model!r}; expected one of {list(CAMERA_MODELS)}")
        for f in ("width", "height"):
            v = getattr(cam, f)
            if int(v) != v or int(v) < 8 or int(v) > 32767:
                raise ConfigError(f"{p}.{f}: must be an integer in [8, 32767], got {v!r}")
        for f in ("fx", "fy"):
            _finite(f"{p}.{f}", getattr(cam, f), lo=0, lo_strict=True)
        for f in ("cx", "cy"):
            _finite(f"{p}.{f}", getattr(cam, f))
        _finite(f"{p}.dist", cam.dist, size=5 if cam.model == "pinhole_radtan" else 4)
        _quat(f"{p}.q_br_cj_wxyz", cam.q_br_cj_wxyz)
        _finite(f"{p}.p_br_cj", cam.p_br_cj, size=3)
        _finite(f"{p}.dt_cj_to_br", cam.dt_cj_to_br)
        if abs(cam.dt_cj_to_br) > sc.start_s - 0.05:
            raise ConfigError(f"{p}.dt_cj_to_br: |{cam.dt_cj_to_br}| s exceeds start_s - 0.05 = {sc.start_s - 0.05} s")
        if cam.kind == "event":
            e = cam.events
            q = f"{p}.events"
            for f in ("threshold_pos", "threshold_neg", "max_step_s", "log_eps"):
                _finite(f"{q}.{f}", getattr(e, f), lo=0, lo_strict=True)
            for f in ("threshold_sigma", "refractory_s", "background_rate_hz", "hot_pixel_rate_hz"):
                _finite(f"{q}.{f}", getattr(e, f), lo=0)
            _finite(f"{q}.max_pixel_motion", e.max_pixel_motion, lo=0, lo_strict=True, hi=1)
            if int(e.hot_pixels) < 0 or int(e.hot_pixels) > cam.width * cam.height:
                raise ConfigError(f"{q}.hot_pixels: must be in [0, width*height], got {e.hot_pixels}")
        else:
            fr = cam.frames
            q = f"{p}.frames"
            _finite(f"{q}.rate_hz", fr.rate_hz, lo=0, lo_strict=True)
            _finite(f"{q}.exposure_s", fr.exposure_s, lo=0)
            if fr.exposure_s >= 1.0 / fr.rate_hz:
                raise ConfigError(f"{q}.exposure_s: {fr.exposure_s} s must be shorter than the frame period")
            _finite(f"{q}.gain_dn", fr.gain_dn, lo=0, lo_strict=True, hi=1e4)
            _finite(f"{q}.offset_dn", fr.offset_dn, lo=0, hi=255)
            _finite(f"{q}.read_noise_dn", fr.read_noise_dn, lo=0)
            _finite(f"{q}.max_blur_step_px", fr.max_blur_step_px, lo=0, lo_strict=True)
    if not sc.imus and not sc.cameras:
        raise ConfigError("imus/cameras: the scenario has no sensor")
    if sc.scene not in SCENE_KINDS:
        raise ConfigError(f"scene: unknown scene kind {sc.scene!r}; expected one of {list(SCENE_KINDS)}")
    if sc.scene == "texture":
        tx = sc.texture
        _finite("texture.feature_deg", tx.feature_deg, lo=0, lo_strict=True, hi=90)
        _finite("texture.resolution_deg", tx.resolution_deg, lo=0, lo_strict=True, hi=0.5 * tx.feature_deg)
        _finite("texture.sharpness", tx.sharpness, lo=0, lo_strict=True)
        _finite("texture.low", tx.low, lo=0, hi=1)
        _finite("texture.high", tx.high, lo=0, hi=1)
        if not tx.low < tx.high:
            raise ConfigError(f"texture.low: must be below texture.high, got {tx.low} >= {tx.high}")
        for j, c in enumerate(sc.cameras):
            if c.kind != "event":
                raise ConfigError(f"cameras[{j}].kind: the texture scene renders event cameras only, got {c.kind!r}")


def _name(path: str, name, names: dict) -> None:
    if not isinstance(name, str) or not name or any(c.isspace() for c in name):
        raise ConfigError(f"{path}.name: must be a non-empty string without spaces, got {name!r}")
    if name in names:
        raise ConfigError(f"{path}.name: sensor name {name!r} is already used by {names[name]}")
    names[name] = path


# ------------------------------------------------------------------------------------------------ dict / YAML
def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, BoardType):
        return v.value
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


def scenario_to_dict(sc: Scenario) -> dict:
    """Plain nested dict (floats, ints, strings, lists) of a scenario, for YAML."""
    d = _plain(sc)
    d["board"] = {"type": sc.board.type.value, "cols": int(sc.board.cols), "rows": int(sc.board.rows),
                  "spacing": float(sc.board.spacing), "radius_rate": float(sc.board.radius_rate)}
    if sc.board.type == BoardType.APRILGRID:
        d["board"]["tag_spacing"] = float(sc.board.tag_spacing)
    return d


def _build(cls, d: Any, path: str):
    if d is None:
        return cls()
    if isinstance(d, cls):
        return d
    if not hasattr(d, "keys"):
        raise ConfigError(f"{path or 'scenario'}: expected a mapping, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for k in d.keys():
        if k not in fields:
            raise ConfigError(f"{path + '.' if path else ''}{k}: unknown field of {cls.__name__}; "
                              f"expected one of {sorted(fields)}")
        v = d[k]
        sub = {"events": EventSpec, "frames": FrameSpec, "trajectory": TrajectorySpec,
               "texture": TextureSpec}.get(k)
        if sub is not None and cls in (CameraSpec, Scenario):
            v = _build(sub, v, f"{path + '.' if path else ''}{k}")
        elif isinstance(v, list) or (hasattr(v, "__iter__") and not isinstance(v, (str, bytes)) and not hasattr(v, "keys")):
            v = tuple(_tuple(x) for x in v)
        kwargs[k] = v
    try:
        return cls(**kwargs)
    except TypeError as e:  # pragma: no cover - dataclass constructor errors
        raise ConfigError(f"{path or 'scenario'}: {e}") from None


def _tuple(x):
    if isinstance(x, (list, tuple)):
        return tuple(_tuple(y) for y in x)
    return x


def scenario_from_dict(d: Any) -> Scenario:
    """Build a Scenario from a nested plain mapping (dicts and lists); unknown keys are refused.

    A Hydra/omegaconf config is converted to plain containers by the caller (pipeline/), not here."""
    if not hasattr(d, "keys"):
        raise ConfigError(f"scenario: expected a mapping, got {type(d).__name__}")
    d = dict(d)
    board = d.pop("board", None)
    imus = d.pop("imus", None) or []
    cams = d.pop("cameras", None) or []
    sc = _build(Scenario, d, "")
    if board is not None:
        if isinstance(board, CalibrationBoard):
            sc.board = board
        else:
            if not hasattr(board, "keys"):
                raise ConfigError("board: expected a mapping with type, cols, rows, spacing, radius_rate")
            allowed = {"type", "cols", "rows", "spacing", "radius_rate", "tag_spacing"}
            for k in board:
                if k not in allowed:
                    raise ConfigError(f"board.{k}: unknown field; expected one of {sorted(allowed)}")
            sc.board = CalibrationBoard(**dict(board))
    sc.imus = [_build(ImuSpec, m, f"imus[{i}]") for i, m in enumerate(imus)]
    sc.cameras = [_build(CameraSpec, c, f"cameras[{j}]") for j, c in enumerate(cams)]
    return sc


def load_scenario(path) -> Scenario:
    """Read a scenario YAML file (the layout of configs/sim/default.yaml)."""
    import yaml

    with open(path, "r", encoding="utf-8") as fh:
        d = yaml.safe_load(fh)
    if isinstance(d, dict) and d.get("kind") == "blinking":
        raise ConfigError(f"{path}: a blinking-board scenario (sim._blinking), not a rig scenario: run it with "
                          f"`ekalibr-torch data.scenario={path} stages.frontend.mode=blinking` or "
                          f"`python scripts/bench_blinking.py --sim {path}`")
    if isinstance(d, dict) and "scenario" in d and len(d) == 1:
        d = d["scenario"]
    return scenario_from_dict(d)
