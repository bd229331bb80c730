"""One image rule for every reader (io._images.mono_or_bgr): ROS raw and compressed images and the text
formats' image lists give the same (H, W) mono / (H, W, 3) BGR uint8 array for the same picture.

References: the 8-bit picture itself (a 16-bit copy is picture * 257, whose top byte is the picture), OpenCV's
own colour conversion (cv2.cvtColor) for RGB -> BGR, and byte order written by numpy ('>u2' / '<u2')."""
import struct

import cv2
import numpy as np
import pytest

from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._images import mono_or_bgr
from ekalibr_torch.io._ros_decode import decode_compressed_image, decode_image, encode_compressed_image
from ekalibr_torch.io.text import _read_image

RNG = np.random.default_rng(3)
MONO = RNG.integers(0, 256, (7, 9), dtype=np.uint8)
BGR = RNG.integers(0, 256, (7, 9, 3), dtype=np.uint8)
RGB = cv2.cvtColor(BGR, cv2.COLOR_BGR2RGB)
MONO16 = MONO.astype(np.uint16) * 257  # top byte == MONO, low byte non-zero


def _ros1_image(img: np.ndarray, encoding: str, big_endian: bool = False, pad: int = 0) -> bytes:
    """A ROS1 sensor_msgs/Image written field by field (independent of the library's encoder)."""
    h, w = img.shape[:2]
    dt = img.dtype.newbyteorder(">" if big_endian else "<") if img.itemsize > 1 else img.dtype
    rows = np.ascontiguousarray(img.astype(dt)).reshape(h, -1).view(np.uint8)
    rows = np.concatenate([rows, np.zeros((h, pad), np.uint8)], 1)  # row padding: step > width * bytes
    data = rows.tobytes()
    enc, fid = encoding.encode(), b"cam"
    return (struct.pack("<4I", 1, 12, 345, len(fid)) + fid + struct.pack("<3I", h, w, len(enc)) + enc
            + struct.pack("<BII", int(big_endian), rows.shape[1], len(data)) + data)


@pytest.mark.parametrize("encoding,img,expect", [
    ("mono8", MONO, MONO), ("8UC1", MONO, MONO), ("mono16", MONO16, MONO), ("16UC1", MONO16, MONO),
    ("bgr8", BGR, BGR), ("rgb8", RGB, BGR),
    ("bgra8", np.dstack([BGR, MONO]), BGR), ("rgba8", np.dstack([RGB, MONO]), BGR)])
@pytest.mark.parametrize("big_endian", [False, True])
def test_ros_raw_images(encoding, img, expect, big_endian):
    stamp, got = decode_image(_ros1_image(img, encoding, big_endian, pad=3), "bag:/cam")
    assert stamp == 12 * 10**9 + 345
    assert got.dtype == np.uint8 and got.flags.c_contiguous
    np.testing.assert_array_equal(got, expect)


@pytest.mark.parametrize("img,expect", [(MONO, MONO), (MONO16, MONO), (BGR, BGR), (MONO[:, :, None], MONO),
                                        (np.dstack([BGR, MONO]), BGR)])
def test_compressed_and_text_images(tmp_path, img, expect):
    """png keeps 16 bits and alpha: both readers reduce them the same way."""
    _, got = decode_compressed_image(encode_compressed_image(5, img), "bag:/cam/compressed")
    np.testing.assert_array_equal(got, expect)
    path = tmp_path / "im.png"
    assert cv2.imwrite(str(path), img)
    np.testing.assert_array_equal(_read_image(path, "images.txt"), expect)


def test_the_rule_itself():
    np.testing.assert_array_equal(mono_or_bgr(MONO[:, :, None], "x"), MONO)  # single-channel 3-D array
    np.testing.assert_array_equal(mono_or_bgr(MONO16[:, :, None], "x"), MONO)
    np.testing.assert_array_equal(mono_or_bgr(RGB, "x", order="rgb"), BGR)
    np.testing.assert_array_equal(mono_or_bgr(BGR, "x"), BGR)
    out = mono_or_bgr(MONO, "x")
    assert out is not MONO and not np.shares_memory(out, MONO)  # a copy, never a view
    with pytest.raises(DataFormatError, match="cam0.*float32"):
        mono_or_bgr(MONO.astype(np.float32), "cam0")
    with pytest.raises(DataFormatError, match="cam0.*shape"):
        mono_or_bgr(np.zeros((4, 4, 2), np.uint8), "cam0")
    with pytest.raises(DataFormatError, match="not supported"):
        decode_image(_ros1_image(MONO, "yuv422"), "bag:/cam")
