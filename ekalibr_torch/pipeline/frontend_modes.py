"""Which event front end the ``frontend`` stage runs for an event camera (``stages.frontend.mode``):

* ``circles`` (default): eKalibr's circle-grid extraction from raw events (``events.extract_grids``);
  every other ``stages.frontend`` key is a FrontEndConfig field.
* ``blinking``: a still camera watching a pattern flashing on a monitor (``events.extract_blinking_views``);
  ``stages.frontend.blinking`` holds BlinkingConfig fields.
* ``accumulate``: a moving camera; fixed-time or fixed-count event frames, warped by the gyro of the rig's
  IMU (the reference IMU, else the first), fed to the frame detectors (circle grids, chessboards, AprilGrid,
  ChArUco; ``events._accumulate.extract_accumulated``); ``stages.frontend.accumulate`` holds AccumulateConfig
  fields. For boards the circle front end cannot extract, or when its extraction fails.

Plain Python (no Hydra): the runner passes the ``stages.frontend`` mapping.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ekalibr_torch.errors import ConfigError

MODES = ("circles", "blinking", "accumulate")


def split_frontend_config(given: dict) -> tuple[str, dict, dict]:
    """(mode, the circle front end's keys, the chosen mode's own keys) of a ``stages.frontend`` mapping."""
    given = dict(given or {})
    mode = str(given.pop("mode", "circles") or "circles")
    if mode not in MODES:
        raise ConfigError(f"stages.frontend.mode: expected one of {list(MODES)}, got {mode!r}")
    own = {m: dict(given.pop(m, None) or {}) for m in MODES[1:]}
    return mode, given, own.get(mode, {})


def _tuples(d: dict) -> dict:
    """Lists of a YAML / Hydra mapping as tuples (the frozen config dataclasses hold tuples)."""
    return {k: tuple(v) if isinstance(v, (list, tuple)) or type(v).__name__ == "ListConfig" else v
            for k, v in d.items()}


def _build(cls, d: dict, where: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; {cls.__name__} fields are {sorted(names)}")
    return cls(**d)


def run_event_frontend(mode: str, own: dict, events, board, circles_config, progress=None, imu=None):
    """Board observations of one event camera by the chosen mode (``progress``: the circle front end's
    per-window progress callback; ``imu``: ImuSamples whose gyro compensates the accumulate mode's frames).

    Returns:
        (GridDetections, summary dict for stages/frontend/summary.yaml, intermediate images, messages): the
        images are the circle front end's WindowImages (for the rerun recording), or the blinking /
        accumulate mode's uint8 view images (:func:`write_view_images`).
    """
    if mode == "accumulate":
        from ekalibr_torch.events import AccumulateConfig, extract_accumulated

        cfg = _build(AccumulateConfig, _tuples(own), "stages.frontend.accumulate")
        det, diag = extract_accumulated(events, board, cfg, imu)
        summary = {"kind": "events", "mode": "accumulate", "events": int(diag.num_events),
                   "frames": int(diag.num_frames), "compensation": diag.compensation,
                   "first_pass_detections": int(diag.first_pass_detections), "views": int(len(det)),
                   "complete": int(det.complete.sum()), "messages": list(diag.messages)}
        if diag.R_c_i is not None:
            summary["R_c_i_guess"] = np.round(diag.R_c_i, 6).tolist()
        if diag.edge_offset_px is not None:  # circle grids: the polarity edge offset taken out of the centres
            summary["edge_offset_px"] = round(float(diag.edge_offset_px), 4)
        imgs = list(diag.images)
        if imgs:  # (keep_images) what write_view_images marks
            summary["found"] = list(diag.found)
        return det, summary, imgs, [diag.messages[-1], *diag.messages[:-1]]
    if mode == "blinking":
        from ekalibr_torch.events import BlinkingConfig, extract_blinking_views

        own = {"keep_images": True, **own}  # the view images go to stages/frontend/<camera>_views/
        det, diag = extract_blinking_views(events, board, _build(BlinkingConfig, own, "stages.frontend.blinking"))
        summary = {"kind": "events", "mode": "blinking", "events": int(diag.num_events),
                   "blink_period_ms": round(float(diag.period_ms), 3), "periods": int(diag.num_periods),
                   "still_segments": len(diag.segments), "views": int(len(det)),
                   "complete": int(det.complete.sum()), "found": list(diag.found), "messages": list(diag.messages)}
        return det, summary, list(diag.images), list(diag.messages)
    from ekalibr_torch.events import extract_grids

    det, diag = extract_grids(events, board, circles_config, **({} if progress is None else {'progress': progress}))
    summary = {"kind": "events", "events": int(diag.num_events), "windows": int(diag.num_windows),
               "complete": int(diag.num_complete), "tracked_incomplete": int(diag.num_tracked),
               "dropped_incomplete": int(diag.num_dropped), "messages": list(diag.messages),
               "edge_offset_px": diag.edge_offset_px,
               "timings_s": {k: round(float(v), 3) for k, v in diag.timings_s.items()}}
    rate = diag.num_complete / max(1, diag.num_windows)
    msgs = [f"{diag.num_events} events, {diag.num_windows} windows -> {diag.num_complete} complete grids "
            f"({100 * rate:.0f} %) + {diag.num_tracked} tracked incomplete"] + list(diag.messages)
    return det, summary, list(diag.images or []), msgs


def write_view_images(folder, images: list, det, found: list | None = None) -> None:
    """The blinking mode's view images as PNGs (``view_<k>.png``) with the detected board points
    drawn (green: found, first point red), so a user can see what the detector saw."""
    from pathlib import Path

    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    g = 0
    for k, img in enumerate(images):
        up = max(1, int(round(img.shape[1] / det.width))) if det.width else 1
        out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        hit = found[k] not in (None, "not found") if found is not None else False
        if hit and g < len(det):
            pts = det.pixels[g][det.valid[g]]
            for j, (u, v) in enumerate(pts):
                cv2.circle(out, (int(round((u + 0.5) * up - 0.5)), int(round((v + 0.5) * up - 0.5))), max(2, up),
                           (0, 0, 255) if j == 0 else (0, 255, 0), -1)
            g += 1
        cv2.imwrite(str(folder / f"view_{k:03d}.png"), out)
