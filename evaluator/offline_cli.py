"""Subcommand registration (filled in by the component's owner)."""

from __future__ import annotations

from typing import Any


def register(sub: Any) -> None:
    """Add subcommands to the `navtest` parser."""
    _ = sub
