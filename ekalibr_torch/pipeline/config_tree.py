"""Where the Hydra config tree lives, for every pipeline module that reads it (one home: no module of the
pipeline imports the application for it)."""
from __future__ import annotations

from pathlib import Path


def config_dir() -> Path | None:
    """The Hydra config tree: ``ekalibr_torch/configs`` in an installed wheel, ``<checkout>/configs`` in a source
    tree (editable install or PYTHONPATH). None when neither exists."""
    pkg = Path(__file__).resolve().parents[1]
    for cand in (pkg / "configs", pkg.parent / "configs"):
        if (cand / "config.yaml").is_file():
            return cand
    return None
