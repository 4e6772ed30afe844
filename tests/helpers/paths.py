"""Where things are, whichever folder of tests/ asks."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]  # the repository root
TESTS = REPO / "tests"
FIXTURES = TESTS / "fixtures"  # the real recorded scenes, with their licenses
