"""Temporarily setting torch's intra-op thread count."""
from __future__ import annotations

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
