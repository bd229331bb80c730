"""The compute device of a stage: a checked ``torch.device`` (CPU default, CUDA when asked and present)."""
from __future__ import annotations

import numpy as np
import torch

from ekalibr_torch.errors import ConfigError


def resolve_device(device, what: str = "device") -> torch.device:
    """``torch.device`` of ``device`` (None: CPU). Raises ConfigError for an unknown name or for CUDA on a
    machine without a usable CUDA device (instead of torch's error from deep inside the first kernel)."""
    if device is None:
        return torch.device("cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"{what}: {device!r} is not a torch device (expected 'cpu', 'cuda' or 'cuda:N')") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{what}: {device!r} was asked for but this machine has no usable CUDA device "
                          f"(torch {torch.__version__}); use device=cpu")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"{what}: {device!r}: only 'cpu' and 'cuda' are supported")
    return dev


def to_numpy(x) -> np.ndarray:
    """float64 numpy copy on the host of a tensor (detached, any device) or of anything np.asarray takes.

    The one tensor -> numpy boundary of the calibration records (results, reports and exports are numpy).
    """
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)
