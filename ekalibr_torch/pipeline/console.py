"""The run's console: everything the app prints also goes to ``<run>/app.log``; ``quiet`` keeps only the log.

Hydra's own logging already writes ``app.log`` through its file handler (and the console through a handler bound
to the original stdout); the stage messages of the runner are plain ``print`` calls and the library's warnings go
to stderr, so both streams are tee'd into the same file here. Progress bars (tqdm) write carriage-return
updates to stderr; only their final state reaches the log (``_LogStream`` drops the intermediate redraws).
"""
from __future__ import annotations

import contextlib
import io
import sys
from pathlib import Path


class _LogStream(io.TextIOBase):
    """A text stream writing to a console stream (unless quiet) and to an append-only log file."""

    def __init__(self, console, log, quiet: bool):
        self._console, self._log, self._quiet = console, log, quiet
        self._pending = ""

    def write(self, s: str) -> int:
        if not self._quiet:
            self._console.write(s)
        # a progress bar redraws its line with '\r': keep only what ends a line
        self._pending += s
        if "\n" in self._pending:
            done, self._pending = self._pending.rsplit("\n", 1)
            self._log.write("\n".join(part.rsplit("\r", 1)[-1] for part in done.split("\n")) + "\n")
            self._log.flush()
        return len(s)

    def flush(self) -> None:
        if not self._quiet:
            self._console.flush()
        self._log.flush()

    def isatty(self) -> bool:  # tqdm and friends decide on colours / redraws from this
        return (not self._quiet) and getattr(self._console, "isatty", lambda: False)()

    @property
    def encoding(self):  # noqa: D401 - stream protocol
        return getattr(self._console, "encoding", "utf-8")


@contextlib.contextmanager
def tee_console(log_path: Path, quiet: bool = False):
    """Within the block, stdout and stderr are copied to ``log_path`` (appended); ``quiet`` silences the console
    except for errors printed after the block."""
    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a", encoding="utf-8") as log:
        out, err = sys.stdout, sys.stderr
        sys.stdout, sys.stderr = _LogStream(out, log, quiet), _LogStream(err, log, quiet)
        try:
            yield
        finally:
            for s in (sys.stdout, sys.stderr):
                if s._pending:
                    log.write(s._pending.rsplit("\r", 1)[-1] + "\n")
            sys.stdout, sys.stderr = out, err
