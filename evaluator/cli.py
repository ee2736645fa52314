"""Subcommands of the evaluator component (registered by navtest_cli.main): the offline ones
(`evaluate`, `ape`) and the live ones (`evaluator`, `run`, `record`, `replay`)."""

from __future__ import annotations

from evaluator import live_cli, offline_cli
from navtest.cliargs import Subcommands


def register(sub: Subcommands) -> None:
    """Add the evaluator's subcommands to the `navtest` parser."""
    offline_cli.register(sub)
    live_cli.register(sub)
