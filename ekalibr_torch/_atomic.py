"""Atomic, never-overwriting output files and run directories."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from ekalibr_torch.errors import ConfigError


def atomic_write_text(path: str | os.PathLike, text: str, overwrite: bool = False) -> Path:
    """Write ``text`` to ``path`` atomically (temp file in the same folder + rename).

    A reader never sees a half-written file; an existing file is kept unless ``overwrite``.
    """
    return atomic_write_bytes(path, text.encode("utf-8"), overwrite)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes, overwrite: bool = False) -> Path:
    path = Path(path)
    if path.exists() and not overwrite:
        raise ConfigError(f"refusing to overwrite existing output file {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600: give the file the mode of any other new file
        if not overwrite and path.exists():
            raise ConfigError(f"refusing to overwrite existing output file {path}")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def new_run_directory(base: str | os.PathLike, name: str = "run") -> Path:
    """Create a fresh directory base/name, or base/name-1, -2, ... if it exists (never reuses one)."""
    base = Path(base)
    base.mkdir(parents=True, exist_ok=True)
    for i in range(10_000):
        cand = base / (name if i == 0 else f"{name}-{i}")
        try:
            cand.mkdir()
            return cand
        except FileExistsError:
            continue
    raise ConfigError(f"could not create a new run directory under {base}")


def file_stem(name: str) -> str:
    """A sensor name as a file-name / entity stem ('/dvs/left/events' -> 'dvs_left_events')."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name.strip("/")) or "sensor"
