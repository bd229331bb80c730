"""Fixtures of the optim tests."""
import sys
from pathlib import Path


# the test modules import their helpers as a top-level module (works with --import-mode=importlib)
sys.path.insert(0, str(Path(__file__).resolve().parent))
