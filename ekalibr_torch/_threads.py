"""Thread counts: temporarily setting torch's intra-op thread count, and how many worker threads to use."""
from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Iterator

import torch


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads (None: leave the setting alone), then restore it.

    Many small batched ops (fits, rendering) run faster single-threaded on a small shared CPU: torch's thread
    pool costs more than it gains there (measured on 2 shared cores: 1.4 s with 2 threads vs 0.1 s with 1).
    """
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one, else os.cpu_count())."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def resolve_threads(n: int | None) -> int:
    """Worker threads for a setting ``n``: None -> ``available_cores()``, else ``n`` (>= 1)."""
    return available_cores() if n is None else max(1, int(n))
