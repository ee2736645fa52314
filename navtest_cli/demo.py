"""`navtest demo`: the bundled simulated trial."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: Any) -> None:
    """Add `navtest demo`."""
    _ = (sub, argparse)
