"""Numerical helpers for tests (ours and users'): manifold central differences, rotation samplers."""
from ekalibr_torch.testing.numerics import (
    central_difference,
    central_difference_so3,
    random_rotations,
    rotation_angle_error,
    sample_rotvecs,
)

__all__ = ["central_difference", "central_difference_so3", "random_rotations", "rotation_angle_error",
           "sample_rotvecs"]
