"""Progress bars of the app (tqdm, on stderr): one per camera in the front end (windows, windows/s, ETA), one
over the cameras of the intrinsics stage and one per batch stage (iterations, cost). Disabled by ``quiet``; the
run's app.log keeps each bar's final state (pipeline.console drops the intermediate redraws)."""
from __future__ import annotations

import sys

_QUIET = False


def set_quiet(quiet: bool) -> None:
    global _QUIET
    _QUIET = bool(quiet)


def bar(desc: str, total: int | None = None, unit: str = "it", position: int | None = None):
    """A tqdm bar writing to the current stderr (so the console tee sees it); ``position``: its row when several
    bars run at once (the front ends of several cameras)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=_QUIET, dynamic_ncols=True,
                mininterval=0.5, leave=True, position=position)


class WindowProgress:
    """``progress(done, total)`` callback of the event front end, drawn as a bar."""

    def __init__(self, camera: str, position: int | None = None):
        self.camera = camera
        self.position = position
        self._bar = None

    def __call__(self, done: int, total: int) -> None:
        if self._bar is None:
            self._bar = bar(f"frontend {self.camera}", total, "win", self.position)
        self._bar.update(done - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


class BatchProgress:
    """``progress(message)`` of ``calib.camera_imu.batch_optimize``: its per-iteration lines ("  stage S iteration
    i/N: cost C (...)") drive one bar per stage (iterations, cost as postfix, ETA); other lines are printed by
    ``say`` (the bar of the stage is closed first, so the console keeps the order)."""

    def __init__(self, say):
        import re

        self._say = say
        self._bar = None
        self._stage = None
        self._re = re.compile(r"^\s*stage (\d+) iteration (\d+)/(\d+): cost (\S+)")

    def __call__(self, msg: str) -> None:
        m = self._re.match(msg)
        if m is None:
            self.close()
            self._say(msg)
            return
        stage, it, total, cost = m.group(1), int(m.group(2)), int(m.group(3)), m.group(4)
        if self._bar is None or stage != self._stage:
            self.close()
            self._bar, self._stage = bar(f"batch stage {stage}", total, "iter"), stage
        self._bar.set_postfix_str(f"cost {cost}", refresh=False)
        self._bar.update(it - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
