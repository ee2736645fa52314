"""`navtest` entry point. Each component registers its own subcommands; handlers import their
heavy modules lazily so `navtest --help` stays fast."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from navtest import __version__
from navtest.cliargs import add_actions
from navtest.errors import NavtestError
from navtest.proc import memory_dump_from_env, watch_parent_from_env


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (also used by tests to validate compose.yaml command lines)."""
    import base_station.cli
    import evaluator.cli
    import navtest.deploy.cli
    import navtest_cli.demo
    import navtest_cli.recover
    import navtest_cli.trial_cli
    import rover_agent.cli
    import viewer.cli

    p = argparse.ArgumentParser(
        prog="navtest",
        description="navtest: navigation-accuracy test rig for robot field trials "
        "(RTK GNSS over Zenoh, live and offline evaluation, MCAP recording, browser viewer).",
    )
    p.add_argument("--version", action="version", version=f"navtest {__version__}")
    p.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = add_actions(p, "command", metavar="COMMAND")
    for component in (
        navtest_cli.demo,
        evaluator.cli,
        base_station.cli,
        rover_agent.cli,
        viewer.cli,
        navtest.deploy.cli,
        navtest_cli.recover,
        navtest_cli.trial_cli,
    ):
        component.register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run a subcommand; a NavtestError prints one line and exits 2 (no traceback)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.verbose > 1 else logging.INFO
    if args.quiet:
        level = logging.WARNING
    logging.basicConfig(
        level=level, stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    for noisy in ("zenoh", "matplotlib", "websockets", "PIL", "asyncio"):
        logging.getLogger(noisy).setLevel(max(level, logging.WARNING))
    watch_parent_from_env()  # started by a navtest parent: stop cleanly if it dies (no orphans)
    memory_dump_from_env(args.command)  # NAVTEST_MEMDUMP=DIR only (debugging)
    try:
        rc = args.func(args)
    except NavtestError as e:
        print(f"navtest {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
