"""Shared test fixtures: paths to the real captures and the project root."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """`../shared/data/` (real receiver captures); tests skip loudly if it is absent."""
    if not DATA.is_dir():
        pytest.skip(f"real captures not found at {DATA} (expected ../shared/data beside the repo)")
    return DATA
