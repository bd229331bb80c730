"""Detection images: events land at their pixels with their polarity colour, detected centres are drawn,
files are written once and never overwritten."""
import cv2
import numpy as np
import pytest

from ekalibr_torch.data import EventStream, GridDetections
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.viz.detection_images import sae_image, write_detection_images


def _stream():
    x = np.array([10, 20, 30], np.int16)
    y = np.array([5, 15, 25], np.int16)
    t = np.array([1_000_000, 15_000_000, 19_000_000], np.int64)
    return EventStream(x, y, t, np.array([True, False, True]), 64, 48, "cam0")


def test_sae_image_pixels_and_polarity():
    img = sae_image(_stream(), 20_000_000)
    assert img.shape == (48, 64, 3)
    assert tuple(img[0, 0]) == (255, 255, 255)  # no event: white
    b, g, r = img[25, 30]
    assert r == 255 and b < 60 and g < 60  # recent positive event: saturated red (BGR)
    b, g, r = img[15, 20]
    assert b == 255 and r < 255  # negative: blue
    assert tuple(sae_image(_stream(), 100_000_000)[25, 30]) == (255, 255, 255)  # outside the window


def test_write_detection_images(tmp_path):
    px = np.full((2, 3, 2), -1.0)
    px[0] = [[10.0, 5.0], [40.0, 30.0], [-1, -1]]
    px[1] = [[12.0, 6.0], [41.0, 31.0], [50.0, 20.0]]
    valid = px[..., 0] >= 0
    det = GridDetections(np.array([19_000_000, 39_000_000]), px, valid,
                         np.array([[0, 0, 0], [0.05, 0, 0], [0.1, 0, 0]], float), 64, 48, "cam0",
                         complete=np.array([True, False]))
    paths = write_detection_images(tmp_path, _stream(), det, every=1, scale=2)
    assert [p.name for p in paths] == ["cam0_19000000.png", "cam0_39000000.png"]
    img = cv2.imread(str(paths[0]))
    assert img.shape == (96, 128, 3)
    # a green circle of radius 3 around the first centre (scaled x2): some pixel on it is green
    ring = img[10 - 4:10 + 5, 20 - 4:20 + 5].reshape(-1, 3)
    assert any(g > 150 and b < 60 and r < 60 for b, g, r in ring)
    with pytest.raises(ConfigError, match="refusing to overwrite"):
        write_detection_images(tmp_path, _stream(), det, every=1)
