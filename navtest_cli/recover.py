"""`navtest recover FILE.mcap [-o OUT.mcap]`: a crashed recording rewritten as a valid,
indexed MCAP file (a thin wrapper over `navtest.recording.recover.recover`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from navtest.cliargs import Subcommands, add_command


def _cmd_recover(ns: argparse.Namespace) -> int:
    from navtest.recording.recover import recover

    res = recover(Path(ns.recording), Path(ns.output) if ns.output else None)
    print(f"navtest recover: {res.summary()}")
    return 0


def register(sub: Subcommands) -> None:
    """Add `recover` to the `navtest` parser."""
    p = add_command(
        sub,
        "recover",
        _cmd_recover,
        help="rewrite a crashed (cut short) MCAP recording as a valid, indexed file",
        description="Read every complete chunk of a recording cut short (a crash, kill -9) and "
        "write its messages, unchanged, to a valid MCAP file with summary, statistics and "
        "chunk index; prints how many messages were kept and what was dropped.",
    )
    p.add_argument("recording", metavar="FILE.mcap")
    p.add_argument(
        "-o", "--output", metavar="OUT.mcap", help="output file (default: FILE.recovered.mcap)"
    )
