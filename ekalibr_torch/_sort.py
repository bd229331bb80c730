"""Stable index sorts as compiled kernels (numba's own sorts are unstable or slow to compile): sort an index
range in place by a key array, with caller-provided scratch space (no allocation inside loops)."""
from __future__ import annotations

from ekalibr_torch._jit import njit


@njit
def insertion_sort(t, order, s, e, max_moves):
    """Stable insertion sort of order[s:e] by t in place; False (order[s:e] left permuted) once it has moved
    elements more than ``max_moves`` places."""
    moves = 0
    for i in range(s + 1, e):
        v = order[i]
        tv = t[v]
        m = i
        while m > s and t[order[m - 1]] > tv:
            order[m] = order[m - 1]
            m -= 1
        order[m] = v
        moves += i - m
        if moves > max_moves:
            return False
    return True


@njit
def merge_argsort(t, order, buf, a, b):
    """order[a:b] = a + the stable argsort of t[a:b]: insertion sort of runs of 16, then bottom-up merges."""
    run = 16
    for i in range(a, b):
        order[i] = i
    for s in range(a, b, run):
        insertion_sort(t, order, s, min(s + run, b), run * run)
    width = run
    while width < b - a:
        for s in range(a, b, 2 * width):
            _merge_into(t, order, buf, s, min(s + width, b), min(s + 2 * width, b))
        for i in range(a, b):
            order[i] = buf[i]
        width *= 2


@njit
def _merge_into(t, src, dst, s, mid, e):
    """dst[s:e] = the stable merge by t of the sorted index runs src[s:mid] and src[mid:e] (ties: the left)."""
    i, j, o = s, mid, s
    while i < mid and j < e:
        if t[src[j]] < t[src[i]]:
            dst[o] = src[j]
            j += 1
        else:
            dst[o] = src[i]
            i += 1
        o += 1
    while i < mid:
        dst[o] = src[i]
        i += 1
        o += 1
    while j < e:
        dst[o] = src[j]
        j += 1
        o += 1


__all__ = ["insertion_sort", "merge_argsort"]
