"""Calibration procedures (composing init, batch and intrinsics); their result record is
:class:`ekalibr_torch.data.CalibrationResult`."""
from ekalibr_torch.calib.multi_camera import MultiCameraConfig as MultiCameraConfig
from ekalibr_torch.calib.multi_camera import MultiCameraResult as MultiCameraResult
from ekalibr_torch.calib.multi_camera import calibrate_multi_camera as calibrate_multi_camera

__all__ = ["MultiCameraConfig", "MultiCameraResult", "calibrate_multi_camera"]
