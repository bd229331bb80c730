"""IMU-only calibration of a rig of two or more IMUs and no camera (the seed's problem, §1-2).

    out = calibrate_multi_imu(rig)          # init + batch; out.result is a CalibrationResult with std devs
    init = initialize_multi_imu(rig, cfg)   # init only (gyro spline, rotations, offsets, lever arms)

Stages: SO(3) spline fitted to the reference gyro -> each further IMU's rotation R_br_bi, time offset
dt_bi_to_br and gyro bias relative to the reference (cross-correlation + Gauss-Newton, align._gyro) ->
inertial alignment of the lever arms p_br_bi (align.InertialAlignment, velocities eliminated) -> the
continuous-time batch (calib.camera_imu.batch_optimize) with gyro and accelerometer factors only.

What an IMU-only rig cannot determine, and how it is reported (``diagnostics["not_estimated"]``):
- gravity: accelerometers alone cannot separate gravity from a common acceleration of the rig (equivalence
  principle), so gravity is held at the alignment's prior (the mean specific force, |g| = gravity_norm) in
  the frame of the reference IMU at the first knot; the batch keeps it fixed;
- the reference IMU's biases and scale/misalignment maps: the rotation spline absorbs a constant gyro bias
  and the position spline any body-frame accelerometer error, so they stay at their prior (zero / identity);
  the other IMUs' biases and maps are estimated *relative* to the reference's;
- hence the rotations are those of the reference's *gyro triad*: the gyro factors determine only the product
  M_g,bi R_br_bi^T M_g,br^-1, and the batch splits it into an upper-triangular map times a rotation, as if the
  reference's map were the identity (:func:`reference_triad_rotation`). This differs from the body-frame
  R_br_bi at second order, about angle(R_br_bi) x the reference's scale / misalignment error (0.013 deg for a
  4 deg rotation and 1e-3 errors: 3 sigma of a 20 s, 400 Hz calibration); a camera, or a known reference map
  (a prior), is needed to resolve it.
The lever arms need rotation about at least two axes (the inertial alignment raises UnobservableError
with its singular values otherwise); how much motion is enough: docs/imu_only.md.

Frames: br = reference IMU; the world frame w of the splines is br at the first knot (no board).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ekalibr_torch.calib.camera_imu import (BatchOutput, CameraImuConfig, InitialState, batch_optimize,
                                            initialize)
from ekalibr_torch.data import RigData
from ekalibr_torch.errors import ConfigError

GRAVITY_NOTE = ("gravity is not observable without a camera: held at the alignment's prior (mean specific force, "
                "frame = reference IMU at the first knot)")
REFERENCE_NOTE = ("the reference IMU's biases and scale maps are absorbed by the splines without a camera: held "
                  "at their prior; the other IMUs' biases, maps and rotations are relative to it (its gyro triad)")
INIT_ACCEL_NOTE = "accelerometer biases are estimated by the batch only (the inertial alignment has none)"


# Without a camera the splines keep a gauge freedom the IMU factors do not see: a global rotation (gravity is held
# fixed, and the position spline absorbs the rotated gravity's constant difference), the start position and the
# start velocity. eKalibr's 1e-3 knot regularisation leaves these 9 directions with eigenvalues ~1e-12 of the
# largest, so the covariance's Cholesky fails (three-IMU rig); a weight of 1 (1 rad, 1 m per knot) conditions them
# while staying ~1e-6 of the IMU information per knot. The calibration parameters are gauge-invariant.
GAUGE_KNOT_REGULARIZATION = 1.0


def reference_triad_rotation(R_br_bi, gyro_map_bi, gyro_map_br) -> np.ndarray:
    """The rotation of IMU bi that an IMU-only calibration determines (module docstring): Q^T of the RQ
    decomposition M' Q = M_g,bi R_br_bi^T M_g,br^-1 (M' upper triangular with a positive diagonal).

    Args: R_br_bi (3, 3) body-frame rotation; gyro_map_bi, gyro_map_br (6,) upper-triangular map coefficients
    (sensors.imu.upper_triangular layout) of IMU bi and of the reference. Returns (3, 3); R_br_bi itself when
    the reference's map is the identity.
    """
    import scipy.linalg

    def tri(v):
        v = np.asarray(v, dtype=np.float64)
        return np.array([[v[0], v[3], v[4]], [0.0, v[1], v[5]], [0.0, 0.0, v[2]]])

    X = tri(gyro_map_bi) @ np.asarray(R_br_bi, dtype=np.float64).T @ np.linalg.inv(tri(gyro_map_br))
    M, Q = scipy.linalg.rq(X)
    Q = np.diag(np.sign(np.diag(M))) @ Q  # the sign convention of a positive-diagonal map
    return Q.T


def _imu_only_config(cfg: CameraImuConfig | None) -> CameraImuConfig:
    cfg = cfg or CameraImuConfig()
    return dataclasses.replace(cfg, knot_regularization=max(cfg.knot_regularization, GAUGE_KNOT_REGULARIZATION))


def check_imu_only_rig(rig: RigData) -> None:
    """Raise ConfigError unless ``rig`` has >= 2 IMUs, a reference IMU among them, and no camera detections."""
    if rig.detections:
        raise ConfigError(f"calibrate_multi_imu: the rig has camera detections {sorted(rig.detections)}; use "
                          "calib.camera_imu for camera-IMU rigs")
    if len(rig.imus) < 2:
        raise ConfigError(f"an IMU-only calibration needs two or more IMUs (got {sorted(rig.imus)}); one IMU and no "
                          "camera has no extrinsics to calibrate (data.cameras / data.imus)")
    if rig.reference_imu not in rig.imus:
        raise ConfigError(f"reference_imu: {rig.reference_imu!r} is not one of the IMUs {sorted(rig.imus)}")


def _mark_not_estimated(result, rig: RigData, init: bool) -> None:
    """Record which reported values are priors, not estimates (the report prints them as such)."""
    ref = rig.reference_imu
    ne = {"gravity": GRAVITY_NOTE}
    for n in rig.imus:
        what = {}
        if n == ref:
            what = {"gyro_bias": REFERENCE_NOTE, "accel_bias": REFERENCE_NOTE}
        elif init:
            what = {"accel_bias": INIT_ACCEL_NOTE}
        if what:
            ne[n] = what
    result.diagnostics = {**(result.diagnostics or {}), "not_estimated": ne,
                          "world_frame": f"{ref} at the first knot (no board)"}


def initialize_multi_imu(rig: RigData, cfg: CameraImuConfig | None = None) -> InitialState:
    """Initial estimate of an IMU-only rig (module docstring); raises UnobservableError on degenerate motion."""
    check_imu_only_rig(rig)
    state = initialize(rig, {}, cfg or CameraImuConfig())
    _mark_not_estimated(state.result, rig, init=True)
    return state


def batch_multi_imu(rig: RigData, init: InitialState, cfg: CameraImuConfig | None = None,
                    progress=None) -> BatchOutput:
    """The continuous-time batch of an IMU-only rig (gyro + accelerometer factors of every IMU)."""
    check_imu_only_rig(rig)
    out = batch_optimize(rig, {}, init, _imu_only_config(cfg), progress=progress)
    _mark_not_estimated(out.result, rig, init=False)
    return out


def calibrate_multi_imu(rig: RigData, cfg: CameraImuConfig | None = None, progress=None) -> BatchOutput:
    """Initialisation then batch of an IMU-only rig; ``out.result`` has the extrinsics with 1-sigma std devs
    (the initial estimate is in ``out.extras["initial"]``)."""
    cfg = cfg or CameraImuConfig()
    init = initialize_multi_imu(rig, cfg)
    out = batch_multi_imu(rig, init, cfg, progress)
    out.extras["initial"] = init.result
    return out
