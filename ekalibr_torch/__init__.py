"""ekalibr_torch: event-camera, frame-camera and IMU calibration in PyTorch.

Subpackages (one concept each): ``lie`` (SO(3) maths), ``spline`` (uniform cumulative B-splines),
``sensors`` (IMU and camera models), ``data`` (in-memory containers), ``io`` (readers/writers),
``events`` / ``frames`` (front ends), ``align`` (closed-form initialisers), ``optim`` (sparse batch
solver), ``calib`` (calibration procedures), ``sim`` (ground-truth simulator), ``refine`` (targetless contrast maximisation), ``viz`` (rerun,
matplotlib), ``pipeline`` (Hydra CLI), ``testing`` (numerical helpers for tests).
"""
from ekalibr_torch._device import resolve_device
from ekalibr_torch.errors import (
    ConfigError,
    ConvergenceError,
    DataFormatError,
    EkalibrError,
    InvalidValueError,
    OutOfRangeError,
    ShapeError,
    UnobservableError,
)

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "ConvergenceError",
    "DataFormatError",
    "EkalibrError",
    "InvalidValueError",
    "OutOfRangeError",
    "ShapeError",
    "UnobservableError",
    "__version__",
    "resolve_device",
]
