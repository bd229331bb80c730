"""Fixtures of the alignment tests: synthetic rigs (ekalibr_torch.align._testing) and shared data paths."""
from pathlib import Path

import pytest

from ekalibr_torch.align._testing import make_synthetic_rig

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


@pytest.fixture(scope="session")
def rig_short_clean():
    """10 s, 2 IMUs, 2 cameras, no noise (poses only)."""
    return make_synthetic_rig(duration_s=10.0, noise=False, detections=False, seed=1)


@pytest.fixture(scope="session")
def rig_short_noisy():
    return make_synthetic_rig(duration_s=10.0, noise=True, detections=False, seed=2)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return SHARED_DATA
