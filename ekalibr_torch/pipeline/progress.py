"""Progress bars of the app (tqdm, on stderr): one per camera in the front end (windows, windows/s, ETA) and one
over the cameras of the intrinsics stage. Disabled by ``quiet``; the run's app.log keeps each bar's final state
(pipeline.console drops the intermediate redraws)."""
from __future__ import annotations

import sys

_QUIET = False


def set_quiet(quiet: bool) -> None:
    global _QUIET
    _QUIET = bool(quiet)


def bar(desc: str, total: int | None = None, unit: str = "it"):
    """A tqdm bar writing to the current stderr (so the console tee sees it)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=_QUIET, dynamic_ncols=True,
                mininterval=0.5, leave=True)


class WindowProgress:
    """``progress(done, total)`` callback of the event front end, drawn as a bar."""

    def __init__(self, camera: str):
        self.camera = camera
        self._bar = None

    def __call__(self, done: int, total: int) -> None:
        if self._bar is None:
            self._bar = bar(f"frontend {self.camera}", total, "win")
        self._bar.update(done - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
