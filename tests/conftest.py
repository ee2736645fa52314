"""Shared test fixtures: paths to the real captures and the project root."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data"
_NO_DATA = f"real captures not found at {DATA} (expected ../shared/data beside the repo)"

#: for tests that cannot take the data_dir fixture (Hypothesis tests): skip loudly without
#: the captures, as the fixture does
needs_captures = pytest.mark.skipif(not DATA.is_dir(), reason=_NO_DATA)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """`../shared/data/` (real receiver captures); tests skip loudly if it is absent."""
    if not DATA.is_dir():
        pytest.skip(_NO_DATA)
    return DATA
