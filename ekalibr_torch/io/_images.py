"""Decoded camera images -> the pixels ``Frames`` hold: (H, W) uint8 mono or (H, W, 3) uint8 BGR.

One rule for every reader (ROS raw and compressed images, image lists of the text formats, AEDAT4 frames),
so the same picture gives the same array whichever container it came in:

- single channel, whether (H, W) or (H, W, 1): (H, W) mono;
- 16-bit (mono16, 16UC1, 16-bit PNG): the top 8 bits (``>> 8``), so full-range 16-bit maps to full-range 8-bit;
- 3 or 4 channels: BGR, alpha dropped; RGB / RGBA channel order (say so with ``order``) is flipped to BGR;
- anything else (float, 2 channels, 0-size) is refused with a DataFormatError naming the source.
"""
from __future__ import annotations

import numpy as np

from ekalibr_torch.errors import DataFormatError


def mono_or_bgr(image: np.ndarray, where: str, order: str = "bgr") -> np.ndarray:
    """(H, W) uint8 mono or (H, W, 3) uint8 BGR, C-contiguous and never a view of ``image``.

    Args:
        image: (H, W) or (H, W, C) with C in 1, 3, 4; uint8 or uint16.
        where: file / topic / stream named in the error message.
        order: channel order of a 3- or 4-channel ``image``: "bgr" (OpenCV, DV, ROS bgr8) or "rgb".
    """
    img = np.asarray(image)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise DataFormatError(f"{where}: image is {img.dtype}; expected 8- or 16-bit mono, BGR or RGB")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        if order.lower().startswith("rgb"):
            img = img[:, :, 2::-1]
        else:
            img = img[:, :, :3]
    elif img.ndim != 2:
        raise DataFormatError(f"{where}: image of shape {img.shape}; expected (H, W) or (H, W, 1 | 3 | 4)")
    if img.size == 0:
        raise DataFormatError(f"{where}: empty image of shape {img.shape}")
    return np.array(img, order="C", copy=True)
