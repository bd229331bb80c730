"""Fixtures of the event front-end tests."""
import sys
from pathlib import Path

# test modules import their helpers (frontend_numpy_reference) as a top-level module (--import-mode=importlib)
sys.path.insert(0, str(Path(__file__).resolve().parent))
