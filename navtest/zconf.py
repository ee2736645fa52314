"""Zenoh session configuration, built in one place, and the flags every process shares:
`--mode peer|client|router`, `--connect ENDPOINT`, `--listen ENDPOINT`, `--zenoh-config FILE`.

Embedded default (no flags): a peer on loopback with multicast scouting off. Every process
tries to listen on the documented default endpoint DEFAULT_ENDPOINT (tcp/127.0.0.1:7447) and
connects to it; the first process to start owns it and the others reach it (and, by gossip,
each other). Each process also listens on an ephemeral loopback port so peers can link to it
directly even when the default endpoint's owner exits. Without a configuration file, Zenoh's
shared-memory transport is off (see `build_config_dict`).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from navtest.errors import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohOptions:
    """The shared Zenoh flags after parsing."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    #: set by `--no-default-endpoint` (tests use fixed endpoints only)
    default_endpoint: bool = True


def add_zenoh_args(p: argparse.ArgumentParser) -> None:
    """Add the shared Zenoh flags to a subcommand parser."""
    g = p.add_argument_group("zenoh")
    g.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help="Zenoh session mode (default: peer; router for `navtest router`)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 or tls/host:7447 (repeatable)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default loopback only)",
    )
    g.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 configuration file; the flags above override it",
    )
    g.add_argument(
        "--no-default-endpoint",
        action="store_true",
        help=f"do not listen on / connect to the embedded default {DEFAULT_ENDPOINT}",
    )


def options_from_args(ns: argparse.Namespace, default_mode: str = "peer") -> ZenohOptions:
    """ZenohOptions from parsed flags."""
    return ZenohOptions(
        mode=ns.mode or default_mode,
        connect=tuple(ns.connect or ()),
        listen=tuple(ns.listen or ()),
        config_file=ns.zenoh_config,
        default_endpoint=not getattr(ns, "no_default_endpoint", False),
    )


def _check_endpoint(ep: str) -> None:
    proto, sep, rest = ep.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not rest:
        raise ConfigError(
            f"endpoint {ep!r}: expected PROTO/ADDRESS:PORT such as tcp/127.0.0.1:7447"
        )


def build_config_dict(opts: ZenohOptions) -> dict[str, Any]:
    """The JSON-able overrides navtest applies on top of the file (or Zenoh's defaults)."""
    for ep in (*opts.connect, *opts.listen):
        _check_endpoint(ep)
    if opts.mode not in MODES:
        raise ConfigError(f"--mode {opts.mode!r}: expected one of {', '.join(MODES)}")
    d: dict[str, Any] = {"mode": opts.mode}
    listen = list(opts.listen)
    connect = list(opts.connect)
    embedded = opts.config_file is None and not listen and not connect and opts.default_endpoint
    if embedded:
        if opts.mode == "peer":
            listen = [DEFAULT_ENDPOINT, "tcp/127.0.0.1:0"]
            connect = [DEFAULT_ENDPOINT]
        elif opts.mode == "client":
            connect = [DEFAULT_ENDPOINT]
        else:
            listen = [DEFAULT_ENDPOINT]
    elif opts.mode == "peer" and not listen and opts.config_file is None:
        # never listen on all interfaces unless asked
        listen = ["tcp/127.0.0.1:0"]
    elif opts.mode == "router" and not listen and opts.config_file is None:
        listen = [DEFAULT_ENDPOINT]
    if listen:
        d["listen/endpoints"] = listen
        # the embedded default endpoint may already be owned by another process
        d["listen/exit_on_failure"] = not embedded
    if connect:
        d["connect/endpoints"] = connect
        d["connect/exit_on_failure"] = False
        d["connect/timeout_ms"] = 0 if embedded else -1
    if opts.config_file is None:
        d["scouting/multicast/enabled"] = False
        d["scouting/delay"] = 0
        # Zenoh's implicit shared-memory transport gives every session that sends one message
        # of 3 KB or more (a backfill batch, a final) a 16 MiB pool, and every process on the
        # host that receives from it maps the pool: the router, recorder, evaluator and viewer
        # each carried every rover's pool (20 rovers: +320 MB of RSS apiece, more with each
        # restarted sender). navtest's traffic gains nothing from it; loopback TCP it is.
        d["transport/shared_memory/enabled"] = False
    return d


def build_config(opts: ZenohOptions) -> Any:
    """A zenoh.Config for these options (file first, then navtest's overrides)."""
    import zenoh

    if opts.config_file:
        p = Path(opts.config_file)
        if not p.is_file():
            raise ConfigError(f"--zenoh-config {p}: no such file")
        try:
            conf = zenoh.Config.from_file(str(p))
        except Exception as e:
            raise ConfigError(f"--zenoh-config {p}: invalid Zenoh configuration: {e}") from e
    else:
        conf = zenoh.Config()
    for key, value in build_config_dict(opts).items():
        if opts.config_file and key == "mode" and opts.mode == "peer":
            # a file's own mode wins unless a flag set it (peer is only the default)
            continue
        try:
            conf.insert_json5(key, json.dumps(value))
        except Exception as e:
            raise ConfigError(f"Zenoh configuration key {key!r} = {value!r} rejected: {e}") from e
    return conf


def open_session(opts: ZenohOptions) -> Any:
    """Open a Zenoh session for these options; raises ConfigError with Zenoh's reason."""
    import zenoh

    conf = build_config(opts)
    try:
        return zenoh.open(conf)
    except Exception as e:
        raise ConfigError(f"cannot open Zenoh session ({opts.mode}): {e}") from e


def publisher_fix(session: Any, key: str) -> Any:
    """A publisher for fixes: reliable, congestion control BLOCK (never silently dropped)."""
    import zenoh

    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding("application/msgpack"),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def publisher_lossy(session: Any, key: str, *, express: bool = True) -> Any:
    """A publisher for corrections, statuses and live metrics: may drop under congestion."""
    import zenoh

    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding("application/msgpack"),
        congestion_control=zenoh.CongestionControl.DROP,
        express=express,
    )
