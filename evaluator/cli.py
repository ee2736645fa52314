"""Subcommands of the evaluator component (registered by navtest_cli.main): the offline ones
(`evaluate`, `ape`) and the live ones (`evaluator`, `run`, `record`, `replay`)."""

from __future__ import annotations

from typing import Any

from evaluator import live_cli, offline_cli


def register(sub: Any) -> None:
    """Add the evaluator's subcommands to the `navtest` parser."""
    offline_cli.register(sub)
    live_cli.register(sub)
