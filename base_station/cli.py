"""Subcommands of base_station (registered by navtest_cli.main): `navtest base`."""

from __future__ import annotations

import argparse
import logging
from typing import Any

from navtest.cliargs import Subcommands, add_command, add_status_period_arg, add_trial_arg

log = logging.getLogger("navtest.base")


def register(sub: Subcommands) -> None:
    """Add `navtest base` to the `navtest` parser."""
    from navtest import zconf

    p = add_command(
        sub,
        "base",
        cmd_base,
        help="base station: RTCM3 corrections from a receiver, caster, file or simulator",
        description="Read RTCM3 from a source, check every frame (CRC-24Q), publish each epoch's "
        "frames byte-exact on navtest/<trial>/base/<id>/rtcm and a status once a second on "
        "navtest/<trial>/base/<id>/status. Without a source option the simulator runs.",
    )
    add_trial_arg(p)
    p.add_argument("--id", default=None, help="base id (default: the trial's base id, or base1)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true", help="simulated base receiver (default)")
    src.add_argument("--serial", metavar="DEV", help="serial port of the base receiver")
    src.add_argument("--tcp", metavar="HOST:PORT", help="TCP server sending RTCM3")
    src.add_argument(
        "--ntrip", metavar="URL", help="NTRIP caster: http://user:pass@caster:2101/MOUNT"
    )
    src.add_argument("--file", metavar="F", help="replay an RTCM3 capture")
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate (default 115200)")
    p.add_argument(
        "--rate",
        type=float,
        default=1.0,
        help="--file: replay speed factor over the recorded pace (default 1; 0 = as fast as possible)",
    )
    p.add_argument("--loop", action="store_true", help="--file: start again at the end")
    p.add_argument(
        "--exit-at-eof", action="store_true", help="--file: exit when the file is replayed"
    )
    p.add_argument(
        "--wait-subscriber",
        type=float,
        default=0.0,
        metavar="S",
        help="do not read the source until a corrections subscriber is matched (at most S s)",
    )
    p.add_argument(
        "--ntrip-gga",
        choices=("auto", "always", "never"),
        default="auto",
        help="--ntrip: send a GGA of the antenna position upstream: always, never, or auto "
        "(when the caster waits for one; default)",
    )
    p.add_argument(
        "--antenna",
        metavar="LAT,LON,H",
        default=None,
        help="antenna position (deg, deg, m ellipsoidal) for --sim and the NTRIP GGA "
        "(default: the trial's base antenna)",
    )
    p.add_argument("--msm", type=int, choices=(4, 7), default=4, help="--sim: MSM4 or MSM7")
    p.add_argument("--station-id", type=int, default=None, help="--sim: RTCM station id (0-4095)")
    p.add_argument(
        "--outage-at",
        type=float,
        default=None,
        metavar="S",
        help="scripted outage (demos, tests): hold corrections back from S s after start",
    )
    p.add_argument(
        "--outage-s",
        type=float,
        default=40.0,
        metavar="S",
        help="length of the scripted outage (default 40 s); status shows outage=true meanwhile",
    )
    add_status_period_arg(p)
    zconf.add_zenoh_args(p)


def _antenna(ns: argparse.Namespace, trial: Any) -> Any:
    from navtest.errors import ConfigError
    from navtest.frame import Origin

    if ns.antenna:
        try:
            lat, lon, h = (float(x) for x in ns.antenna.split(","))
        except ValueError:
            raise ConfigError(
                f"--antenna {ns.antenna!r}: expected LAT,LON,H such as 41.76,123.42,40.0"
            ) from None
        if not (-90 <= lat <= 90 and -180 <= lon <= 360):
            raise ConfigError(f"--antenna {ns.antenna!r}: latitude/longitude out of range")
        return Origin(lat, lon, h)
    return trial.antenna if trial is not None else None


def cmd_base(ns: argparse.Namespace) -> int:
    """Run the base station until SIGINT/SIGTERM (or the end of a --file with --exit-at-eof)."""
    from base_station.sim import SimBaseSource
    from base_station.station import BaseStation, rtcm_schedule
    from navtest import ntrip, sources, zconf
    from navtest.errors import ConfigError, NavtestError
    from navtest.trial import ID_RE, resolve_trial
    from navtest.zlink import LinkWatch, SessionOpener

    trial, trial_name = resolve_trial(ns.trial)
    base_id = ns.id or (trial.base.id if trial is not None else "base1")
    if not ID_RE.match(base_id):
        raise ConfigError(f"--id {base_id!r}: expected letters, digits, '_', '-', '.'")
    antenna = _antenna(ns, trial)
    source: sources.ByteSource
    if ns.serial:
        source = sources.SerialSource(ns.serial, ns.baud)
    elif ns.tcp:
        host, port = sources.parse_host_port(ns.tcp)
        source = sources.TcpSource(host, port)
    elif ns.ntrip:
        gga_pos = antenna

        def gga() -> bytes | None:
            import time

            from navtest.logio.nmea_write import gga_sentence

            if gga_pos is None:
                return None
            return gga_sentence(time.time(), gga_pos.lat_deg, gga_pos.lon_deg, gga_pos.h_m)

        source = ntrip.NtripSource(ns.ntrip, gga_provider=gga, gga=ns.ntrip_gga)
    elif ns.file:
        source = sources.FileSource(ns.file, rate=ns.rate, schedule=rtcm_schedule, loop=ns.loop)
    else:
        if antenna is None:
            raise ConfigError(
                f"--sim with trial name {trial_name!r}: give a trial file or --antenna LAT,LON,H"
            )
        sid = ns.station_id if ns.station_id is not None else 0
        if not 0 <= sid <= 4095:
            raise ConfigError(f"--station-id {sid}: expected 0..4095")
        source = SimBaseSource(antenna, station_id=sid, msm=ns.msm)
    opts = zconf.options_from_args(ns)
    zconf.build_config(opts)  # a bad Zenoh flag or file fails here, before anything starts
    from navtest.proc import stop_event

    stop = stop_event()
    outage = None
    if ns.outage_at is not None:
        if ns.outage_at < 0 or ns.outage_s <= 0:
            raise ConfigError("--outage-at must be >= 0 and --outage-s > 0")
        outage = (ns.outage_at, ns.outage_s)
    station = BaseStation(
        None,  # the session comes from the opener below
        trial_name,
        base_id,
        source,
        status_period_s=max(0.1, ns.status_period),
        outage=outage,
    )
    log.info("base %s of trial %s: %s -> %s", base_id, trial_name, source.name, station.key_rtcm)

    def on_open(session: Any, links: LinkWatch) -> None:
        station.links = links
        station.go_online(session)

    # a client waits at open until its router is up: SIGINT/SIGTERM must still stop us
    opener = SessionOpener(opts, on_open, stop).start()
    if not opener.wait(2.0) and opener.error is None:
        log.warning("no Zenoh session yet (router not up?): publishing once it opens")
    try:
        station.run(
            stop, exit_on_eof=bool(ns.exit_at_eof), wait_subscriber_s=max(0.0, ns.wait_subscriber)
        )
    finally:
        log.info(
            "base %s stopped: %d epochs, %d frames published, frame errors %s",
            base_id,
            station.seq,
            station.frames_published,
            dict(station.framer.errors) or "none",
        )
        opener.close()
    if opener.error is not None:
        if isinstance(opener.error, NavtestError):
            raise opener.error
        raise ConfigError(f"Zenoh session: {opener.error}") from opener.error
    return 0
