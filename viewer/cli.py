"""Subcommands of viewer (registered by navtest_cli.main)."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: Any) -> None:
    """Add this component's subcommands to the `navtest` parser."""
    _ = (sub, argparse)
