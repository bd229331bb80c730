"""Find tensors created without a device inside library code (a CPU-only check of device-following).

Without a GPU, "every tensor follows the input device" cannot be observed directly: everything is on the
CPU anyway. What breaks on CUDA is a factory call (``torch.zeros``, ``torch.tensor``, ``torch.arange``, ...)
that gets no ``device=`` and so lands on the CPU next to CUDA inputs. :class:`UndevicedFactories` records
those calls made from chosen library modules while a block runs, with their file and line.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field

import torch
from torch.overrides import TorchFunctionMode

_FACTORIES = {torch.zeros, torch.ones, torch.empty, torch.full, torch.eye, torch.arange, torch.linspace,
              torch.tensor, torch.as_tensor, torch.rand, torch.randn}


@dataclass
class UndevicedFactories(TorchFunctionMode):
    """Context manager: ``calls`` gets (file, line, factory name) for every factory call without ``device``
    made directly from a file whose path contains one of ``modules`` (e.g. "ekalibr_torch/optim/").

    ``torch.as_tensor``/``torch.tensor`` of an existing tensor keep its device and are not reported.
    """

    modules: tuple = ("ekalibr_torch/",)
    calls: list = field(default_factory=list)

    def __post_init__(self):
        super().__init__()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _FACTORIES and kwargs.get("device") is None:
            from_tensor = func in (torch.tensor, torch.as_tensor) and args and isinstance(args[0], torch.Tensor)
            if not from_tensor:
                frame = sys._getframe(1)
                path = frame.f_code.co_filename.replace("\\", "/")
                if any(m in path for m in self.modules):
                    self.calls.append((path.split("ekalibr_torch/")[-1], frame.f_lineno, func.__name__))
        return func(*args, **kwargs)
