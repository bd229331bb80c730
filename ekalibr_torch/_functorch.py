"""Is a tensor being traced by ``torch.func.vmap``? (the layers skip Python-number work there).

Under vmap a tensor is a BatchedTensor (possibly wrapped in grad-tracking levels of jacrev/grad): it has no
storage, so ``.item()``/``float()``/``.tolist()`` and data-dependent Python control flow are refused. The
alignment layers use this to skip what needs Python numbers (observability checks, diagnostics, early
stopping) and to run a fixed number of iterations instead; the estimates themselves are the same ops.
Under grad/jacrev alone Python numbers still work, so only vmap levels count.
"""
from __future__ import annotations

import torch

_fc = torch._C._functorch


def is_batched(*xs) -> bool:
    """True if any of ``xs`` (tensors or anything else, ignored) is vmapped at some functorch level."""
    for x in xs:
        while isinstance(x, torch.Tensor) and _fc.is_functorch_wrapped_tensor(x):
            if _fc.is_batchedtensor(x):
                return True
            x = _fc.get_unwrapped(x)
    return False
