"""Which event front end the ``frontend`` stage runs for an event camera (``stages.frontend.mode``):

* ``circles`` (default): eKalibr's circle-grid extraction from raw events (``events.extract_grids``);
  every other ``stages.frontend`` key is a FrontEndConfig field.
* ``blinking``: a still camera watching a pattern flashing on a monitor (``events.extract_blinking_views``);
  ``stages.frontend.blinking`` holds BlinkingConfig fields.

Plain Python (no Hydra): the runner passes the ``stages.frontend`` mapping.
"""
from __future__ import annotations

import dataclasses

from ekalibr_torch.errors import ConfigError

MODES = ("circles", "blinking")


def split_frontend_config(given: dict) -> tuple[str, dict, dict]:
    """(mode, the circle front end's keys, the chosen mode's own keys) of a ``stages.frontend`` mapping."""
    given = dict(given or {})
    mode = str(given.pop("mode", "circles") or "circles")
    if mode not in MODES:
        raise ConfigError(f"stages.frontend.mode: expected one of {list(MODES)}, got {mode!r}")
    own = {m: dict(given.pop(m, None) or {}) for m in MODES[1:]}
    return mode, given, own.get(mode, {})


def _build(cls, d: dict, where: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; {cls.__name__} fields are {sorted(names)}")
    return cls(**d)


def run_event_frontend(mode: str, own: dict, events, board, circles_config, progress=None):
    """Board observations of one event camera by the chosen mode (``progress``: the circle front end's
    per-window progress callback).

    Returns:
        (GridDetections, summary dict for stages/frontend/summary.yaml, intermediate images, messages): the
        images are the circle front end's WindowImages (for the rerun recording), or the blinking mode's
        uint8 view images (:func:`write_view_images`).
    """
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
    import numpy as np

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
