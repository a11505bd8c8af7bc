"""Test-wide setup: tests/ on sys.path, for the shared fixtures module ``episode_fixtures``."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
