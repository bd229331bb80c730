"""Small validation helpers shared by the containers (typed errors that name the field)."""
from __future__ import annotations

import numpy as np

from ekalibr_torch.errors import InvalidValueError, ShapeError


def as_array(name: str, owner: str, value, dtype, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    """Convert ``value`` to a C-contiguous array of ``dtype`` with trailing shape ``shape_tail``.

    Raises ShapeError naming ``owner.name`` when the shape is wrong.
    """
    arr = np.ascontiguousarray(np.asarray(value), dtype=dtype)
    expected_ndim = 1 + len(shape_tail)
    if arr.ndim != expected_ndim or tuple(arr.shape[1:]) != tuple(shape_tail):
        tail = "".join(f", {d}" for d in shape_tail)
        raise ShapeError(f"{owner}.{name}: expected shape (N{tail}), got {tuple(arr.shape)}")
    return arr


def same_length(owner: str, **arrays: np.ndarray) -> int:
    """Check that every array has the same first dimension; return it."""
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ShapeError(f"{owner}: arrays must have equal length, got {lengths}")
    return next(iter(lengths.values())) if lengths else 0


def finite(owner: str, name: str, arr: np.ndarray) -> None:
    """Raise InvalidValueError if ``arr`` holds NaN/Inf, naming the first bad row."""
    bad = ~np.isfinite(arr)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise InvalidValueError(f"{owner}.{name}: non-finite value at row {row} ({int(bad.any(axis=tuple(range(1, arr.ndim))).sum()) if arr.ndim > 1 else int(bad.sum())} bad rows)")
