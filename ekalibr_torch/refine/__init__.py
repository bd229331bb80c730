"""Targetless refinement: contrast maximisation of rotation-warped events (camera-IMU rotation, time offset).

    from ekalibr_torch.align import fit_gyro_spline
    from ekalibr_torch.refine import RefineConfig, refine_camera_imu_rotation, contrast_curve
    spline, _ = fit_gyro_spline(imu_t_ns, gyro, dt_ns=20_000_000)
    res = refine_camera_imu_rotation(events, spline, camera, R_br_cj_init, dt_init, RefineConfig())
    res.R_br_cj, res.dt_cj_to_br, res.loss_history

See docs/differentiable.md ("refine") for what carries gradients.
"""
from ekalibr_torch.refine._cmax import ContrastMaximization as ContrastMaximization
from ekalibr_torch.refine._cmax import RefineConfig as RefineConfig
from ekalibr_torch.refine._cmax import RefineResult as RefineResult
from ekalibr_torch.refine._cmax import accumulate_iwe as accumulate_iwe
from ekalibr_torch.refine._cmax import blur_images as blur_images
from ekalibr_torch.refine._cmax import contrast_curve as contrast_curve
from ekalibr_torch.refine._cmax import focus as focus
from ekalibr_torch.refine._cmax import refine_camera_imu_rotation as refine_camera_imu_rotation

__all__ = ["ContrastMaximization", "RefineConfig", "RefineResult", "accumulate_iwe", "blur_images",
           "contrast_curve", "focus", "refine_camera_imu_rotation"]
