"""SO(3) functions on plain tensors (any batch shape; float32/float64; exact at 0 and near pi)."""
from ekalibr_torch.lie.so3 import (
    hat,
    matrix_to_quat,
    quat_conjugate,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_rotate,
    quat_to_matrix,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    so3_compose,
    so3_exp,
    so3_inverse,
    so3_left_jacobian,
    so3_left_jacobian_inv,
    so3_log,
    so3_right_jacobian,
    so3_right_jacobian_inv,
    vee,
)

__all__ = [
    "hat", "vee", "so3_exp", "so3_log", "quat_exp", "quat_log", "quat_to_matrix", "matrix_to_quat",
    "quat_multiply", "quat_conjugate", "quat_rotate", "quat_xyzw_to_wxyz", "quat_wxyz_to_xyzw",
    "so3_compose", "so3_inverse", "so3_right_jacobian", "so3_right_jacobian_inv", "so3_left_jacobian",
    "so3_left_jacobian_inv",
]
