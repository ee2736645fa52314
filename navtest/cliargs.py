"""What every `navtest` subcommand parser shares, written once: a subcommand run by one
function, nested actions (`navtest certs init`), and the flags several components take the
same way (`--trial`, `--status-period`). The Zenoh flags are `navtest.zconf.add_zenoh_args`.

Each component's `register(sub)` builds its parsers from these; `navtest_cli.main` calls every
`register`. This module imports only argparse, so building the parser stays fast.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TypeAlias

#: the `navtest` parser's (or a subcommand's) subparsers, as `add_subparsers` returns them
Subcommands: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"
#: what runs a subcommand: its parsed arguments in, the exit code out
Handler: TypeAlias = Callable[[argparse.Namespace], int]

#: --trial of the components that take a trial file or, for their keys only, a bare name
TRIAL_FILE_OR_NAME_HELP = "trial file (TOML) or bare trial name (default: demo, the embedded trial)"


def add_command(
    sub: Subcommands, name: str, func: Handler, *, help: str, description: str | None = None
) -> argparse.ArgumentParser:
    """Add the subcommand `name` (`help`: its line in the parent's list, `description`: the
    text of its own --help) run by `func(ns)`; returns its parser for the arguments."""
    p = sub.add_parser(name, help=help, description=description)
    p.set_defaults(func=func)
    return p


def add_actions(p: argparse.ArgumentParser, dest: str, metavar: str = "ACTION") -> Subcommands:
    """Required subcommands of `p` (listed as `metavar`; the chosen one's name in
    `ns.<dest>`); add each with `add_command`."""
    sub = p.add_subparsers(dest=dest, metavar=metavar)
    sub.required = True
    return sub


def add_trial_arg(p: argparse.ArgumentParser, help: str = TRIAL_FILE_OR_NAME_HELP) -> None:
    """`--trial`, default "demo" (the embedded demo trial)."""
    p.add_argument("--trial", default="demo", help=help)


def add_status_period_arg(p: argparse.ArgumentParser) -> None:
    """`--status-period S` (default 1 s) of a process that publishes a status."""
    p.add_argument(
        "--status-period", type=float, default=1.0, help="seconds between status messages"
    )
