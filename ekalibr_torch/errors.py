"""Typed errors raised by ekalibr_torch.

Every error names the thing that is wrong (argument, file, topic, sensor, config field) and what was
expected, so a user never has to read a traceback from deep inside torch.
"""
from __future__ import annotations


class EkalibrError(Exception):
    """Base class of every error ekalibr_torch raises on purpose."""


class ShapeError(EkalibrError, ValueError):
    """A tensor argument has the wrong shape; the message names the argument and the expected shape."""


class InvalidValueError(EkalibrError, ValueError):
    """An argument or config field has an impossible value (non-finite, negative rate, order < 2, ...)."""


class OutOfRangeError(EkalibrError, ValueError):
    """A query lies outside the valid domain (e.g. a spline time outside [t_min, t_max))."""


class ConfigError(EkalibrError, ValueError):
    """An inconsistent configuration: unknown sensor, duplicate names, missing reference IMU, ..."""


class DataFormatError(EkalibrError, ValueError):
    """An input file is malformed, truncated or of an unexpected type; the message names file and topic."""


class UnobservableError(EkalibrError, RuntimeError):
    """A calibration problem is degenerate (too little motion, too few blocks, rank deficiency).

    ``diagnostics`` carries the numbers behind the verdict (singular values, counts) for reports.
    """

    def __init__(self, message: str, diagnostics: dict | None = None):
        super().__init__(message)
        self.diagnostics = dict(diagnostics or {})


class ConvergenceError(EkalibrError, RuntimeError):
    """An iterative solve did not converge (undistortion, Gauss-Newton); the message says by how much."""
