"""Detection images: the surface of active events around an observation with the detected circle centres
drawn on it (eKalibr's SAEMapExtractCirclesGrid output), so a user can see what the front end found."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ekalibr_torch._atomic import atomic_write_bytes, file_stem
from ekalibr_torch.data import EventStream, GridDetections


def sae_image(events: EventStream, t_ns: int, window_ns: int = 20_000_000) -> np.ndarray:
    """(H, W, 3) uint8 BGR image of the events in [t - window, t]: saturation = recency (surface of active
    events), red = positive, blue = negative polarity of the latest event at each pixel, white = none."""
    lo, hi = np.searchsorted(events.t_ns, [int(t_ns) - int(window_ns), int(t_ns)], side="right")
    img = np.full((events.height, events.width, 3), 255, np.uint8)
    if hi <= lo:
        return img
    x, y = events.x[lo:hi].astype(np.intp), events.y[lo:hi].astype(np.intp)
    age = (int(t_ns) - events.t_ns[lo:hi]).astype(np.float64) / float(window_ns)
    level = (255 * np.clip(age, 0.0, 1.0)).astype(np.uint8)  # later events overwrite earlier ones
    pos = events.polarity[lo:hi]
    img[y[pos], x[pos]] = np.stack([level[pos], level[pos], np.full(pos.sum(), 255, np.uint8)], -1)
    neg = ~pos
    img[y[neg], x[neg]] = np.stack([np.full(neg.sum(), 255, np.uint8), level[neg], level[neg]], -1)
    return img


def write_detection_images(folder, events: EventStream, detections: GridDetections, every: int = 50,
                           window_ns: int = 20_000_000, scale: int = 2) -> list[Path]:
    """Write ``<folder>/<name>_<t_ns>.png`` (slashes of topic names become '_') for every ``every``-th observation: the SAE image with the
    detected centres (green: complete grid, orange: tracked incomplete grid; numbered by board point).

    Returns the written paths. Files are written atomically and never overwrite existing ones.
    """
    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    stem = file_stem(detections.name)
    complete = detections.complete if detections.complete is not None else np.ones(len(detections.t_ns), bool)
    for g in range(0, len(detections.t_ns), max(1, int(every))):
        t = int(detections.t_ns[g])
        img = cv2.resize(sae_image(events, t, window_ns), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        colour = (0, 170, 0) if complete[g] else (0, 140, 255)  # BGR
        for i in np.nonzero(detections.valid[g])[0]:
            u, v = detections.pixels[g, i] * scale + (scale - 1) / 2.0
            cv2.circle(img, (int(round(u)), int(round(v))), 3, colour, 1, cv2.LINE_AA)
            cv2.putText(img, str(i), (int(round(u)) + 4, int(round(v)) - 4), cv2.FONT_HERSHEY_PLAIN, 0.7, colour, 1)
        ok, buf = cv2.imencode(".png", img)
        if ok:
            out.append(atomic_write_bytes(folder / f"{stem}_{t}.png", buf.tobytes()))
    return out
