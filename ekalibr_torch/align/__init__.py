"""Initialisation as differentiable layers (eKalibr pipeline §5.1-5.6; derivation: docs/alignment.md).

Stages: gyro-fitted SO(3) spline, IMU and camera rotation extrinsics and time offsets (FFT
cross-correlation, Kabsch / quaternion hand-eye, Gauss-Newton refinement), inertial alignment and
visual-inertial alignment (closed-form linear solves with the velocities eliminated by Schur
complements), composed by :func:`initialize`.
"""
from ekalibr_torch.align._camera import CameraPoses as CameraPoses
from ekalibr_torch.align._camera import align_camera_rotation as align_camera_rotation
from ekalibr_torch.align._camera import board_poses as board_poses
from ekalibr_torch.align._camera import camera_angular_velocity as camera_angular_velocity
from ekalibr_torch.align._camera import refine_poses as refine_poses
from ekalibr_torch.align._camera import refine_world_spline as refine_world_spline
from ekalibr_torch.align._camera import rotate_spline as rotate_spline
from ekalibr_torch.align._camera import world_rotation as world_rotation
from ekalibr_torch.align._gyro import align_imu_rotation as align_imu_rotation
from ekalibr_torch.align._gyro import fit_gyro_spline as fit_gyro_spline
from ekalibr_torch.align._gyro import integrate_gyro as integrate_gyro
from ekalibr_torch.align._gyro import kabsch as kabsch
from ekalibr_torch.align._handeye import smallest_eigenvector as smallest_eigenvector
from ekalibr_torch.align._handeye import solve_handeye_rotation as solve_handeye_rotation
from ekalibr_torch.align._inertial import InertialAlignment as InertialAlignment
from ekalibr_torch.align._inertial import InertialAlignmentResult as InertialAlignmentResult
from ekalibr_torch.align._initialize import InitConfig as InitConfig
from ekalibr_torch.align._initialize import InitialEstimate as InitialEstimate
from ekalibr_torch.align._initialize import initialize as initialize
from ekalibr_torch.align._quadrature import quadrature_weights as quadrature_weights
from ekalibr_torch.align._visual_inertial import VisualInertialAlignment as VisualInertialAlignment
from ekalibr_torch.align._visual_inertial import VisualInertialAlignmentResult as VisualInertialAlignmentResult
from ekalibr_torch.align._xcorr import xcorr_time_offset as xcorr_time_offset

__all__ = [
    "CameraPoses", "InertialAlignment", "InertialAlignmentResult", "InitConfig", "InitialEstimate",
    "VisualInertialAlignment", "VisualInertialAlignmentResult", "align_camera_rotation", "align_imu_rotation",
    "board_poses", "camera_angular_velocity", "fit_gyro_spline", "initialize", "integrate_gyro", "kabsch",
    "quadrature_weights", "refine_poses", "refine_world_spline", "rotate_spline", "smallest_eigenvector", "solve_handeye_rotation",
    "world_rotation", "xcorr_time_offset",
]
