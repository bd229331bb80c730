"""Compiled kernels: one place that says how numba compiles this package's hot loops.

Loops over events or clusters that numpy cannot vectorise without large temporaries (sequential rules such as the
refractory filter, per-cluster fits) are written as plain Python loops and compiled by numba. ``njit`` here fixes
the options every kernel shares:

- ``cache=True``: the machine code is kept on disk (next to the module, or in the user cache folder when the
  package folder is read-only), so only the first run after an install pays the compilation;
- ``nogil=True``: a kernel releases the GIL, so the front end may run windows on threads;
- ``error_model="numpy"``: division by zero gives inf/nan as numpy does, with no Python exception check per
  division (kernels guard their divisions themselves).

Kernels take and return numpy arrays only (no torch tensors): the callers convert at the boundary.
"""
from __future__ import annotations

import functools

import numba

njit = functools.partial(numba.njit, cache=True, nogil=True, error_model="numpy")
"""numba.njit with the package's options: decorate a kernel with ``@njit`` (or ``@njit(parallel=True)``)."""

__all__ = ["njit"]
