"""Uniform B-spline blending matrices (standard and cumulative) of any order k >= 2.

With u in [0, 1) the position inside a knot interval and U = [1, u, ..., u^(k-1)], the k basis values of
the active knots are ``U @ M`` and the cumulative ones (used by the SO(3) spline) ``U @ M_cum`` with
``M_cum[:, j] = sum_{l >= j} M[:, l]`` (so column 0 is [1, 0, ..., 0]).
"""
from __future__ import annotations

from functools import lru_cache
from math import comb, factorial

import numpy as np


@lru_cache(maxsize=None)
def blending_matrix(order: int) -> np.ndarray:
    """(k, k) matrix M, rows = powers of u, columns = active knots (Qin's closed form)."""
    k = order
    m = np.zeros((k, k))
    for i in range(k):  # power of u
        for j in range(k):  # knot
            s = 0.0
            for l in range(j, k):
                s += (-1) ** (l - j) * comb(k, l - j) * (k - 1 - l) ** (k - 1 - i)
            m[i, j] = comb(k - 1, i) * s / factorial(k - 1)
    return m


@lru_cache(maxsize=None)
def cumulative_blending_matrix(order: int) -> np.ndarray:
    """(k, k) cumulative matrix: column j is the sum of columns j..k-1 of ``blending_matrix``."""
    m = blending_matrix(order)
    return np.flip(np.cumsum(np.flip(m, axis=1), axis=1), axis=1).copy()


@lru_cache(maxsize=None)
def derivative_matrix(order: int, n: int) -> np.ndarray:
    """(k, k) matrix D_n with d^n/du^n of U equal to U @ D_n (so derivatives of the basis are U @ D_n @ M)."""
    k = order
    d = np.zeros((k, k))
    for i in range(n, k):  # d^n u^i = i!/(i-n)! u^(i-n)
        d[i - n, i] = factorial(i) / factorial(i - n)
    return d


@lru_cache(maxsize=None)
def poly_coeffs(order: int, n: int, dt_s: float, cumulative: bool) -> tuple:
    """coef[j][i]: the weight of local knot j for the n-th time derivative (units 1/s^n) is sum_i coef[j][i] u^i.

    ``cumulative`` picks the cumulative basis (SO(3) splines) instead of the plain one (R^n splines); n >= order
    gives all-zero coefficients. Cached: the solver asks for the same few tuples at every iteration."""
    m = cumulative_blending_matrix(order) if cumulative else blending_matrix(order)
    d = derivative_matrix(order, n) if n else np.eye(order)
    mm = d @ m / dt_s ** n
    return tuple(tuple(float(mm[i, j]) for i in range(order)) for j in range(order))


def horner(c, u):
    """sum_i c[i] u^i at the positions u (a tensor, any shape), skipping trailing zero coefficients (derivatives
    lower the degree). Always returns a tensor shaped like u."""
    last = len(c) - 1
    while last > 0 and c[last] == 0.0:
        last -= 1
    if last == 0:
        return c[0] + 0.0 * u
    acc = c[last] * u + c[last - 1]
    for i in range(last - 2, -1, -1):
        acc = acc * u + c[i]
    return acc
