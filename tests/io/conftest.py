"""Fixtures of the io tests."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

# the test modules import their helpers as a top-level module; works with --import-mode=importlib too
sys.path.insert(0, str(Path(__file__).resolve().parent))

from ekio_helpers import SHARED_DATA, make_rig  # noqa: E402

from ekalibr_torch.data import RigData


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent (tests read ../shared/data next to the repo)")
    return SHARED_DATA


@pytest.fixture(scope="module")
def rig() -> RigData:
    return make_rig()
