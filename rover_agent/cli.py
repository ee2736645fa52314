"""Subcommands of rover_agent (registered by navtest_cli.main): `navtest rover`."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path
from typing import Any

from navtest.cliargs import Subcommands, add_command, add_status_period_arg, add_trial_arg

log = logging.getLogger("navtest.rover")


def register(sub: Subcommands) -> None:
    """Add `navtest rover` to the `navtest` parser."""
    from navtest import zconf

    p = add_command(
        sub,
        "rover",
        cmd_rover,
        help="rover agent: fixes from a receiver (or the simulator) to Zenoh, corrections back",
        description="Parse a receiver's NMEA/UBX into fixes, publish each on "
        "navtest/<trial>/rover/<id>/fix (reliable) and journal it to MCAP; write the base's "
        "RTCM3 corrections to the receiver unchanged. --sim drives a simulated robot along the "
        "rover's planned path of the trial file.",
    )
    p.add_argument("--id", required=True, help="rover id (as in the trial file)")
    p.add_argument(
        "--also",
        action="append",
        default=[],
        metavar="ID",
        help="--sim: also simulate this rover of the trial in the same process (repeatable; "
        "for scale tests: one Zenoh session, one thread per rover)",
    )
    add_trial_arg(p)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true", help="simulated robot + receiver")
    src.add_argument("--serial", metavar="DEV", help="serial port of the receiver")
    src.add_argument("--tcp", metavar="HOST:PORT", help="receiver's TCP port")
    src.add_argument("--file", metavar="F", help="replay a receiver log (NMEA/UBX)")
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate (default 115200)")
    p.add_argument(
        "--rate",
        type=float,
        default=1.0,
        help="--file: replay speed factor (default 1 = recorded pace; 0 = as fast as possible)",
    )
    p.add_argument("--exit-at-eof", action="store_true", help="--file: exit at the end")
    p.add_argument(
        "--base", default=None, help="take corrections only from this base id (default: any)"
    )
    p.add_argument(
        "--journal",
        default=None,
        metavar="DIR",
        help="MCAP journal directory (default: $XDG_DATA_HOME/navtest/journal, i.e. "
        "~/.local/share/navtest/journal)",
    )
    p.add_argument("--no-journal", action="store_true", help="keep no local journal")
    p.add_argument(
        "--journal-rotate",
        choices=("run", "hour"),
        default="run",
        help="one journal file per process run (default) or per UTC hour",
    )
    p.add_argument(
        "--backfill-keep",
        type=int,
        default=18_000,
        metavar="N",
        help="fixes kept in memory to answer backfill requests on "
        "navtest/<trial>/rover/<id>/journal (default 18000: 30 min at 10 Hz); older ones are "
        "read from the journal",
    )
    p.add_argument(
        "--no-backfill", action="store_true", help="do not answer backfill requests at all"
    )
    # fault injection for tests: fixes with these seqs are journaled and kept for backfill
    # but not published, as if the network had lost them ("A-B", "A", comma-separated)
    p.add_argument("--drop-seq", action="append", default=[], help=argparse.SUPPRESS)
    g = p.add_argument_group("simulator (--sim)")
    g.add_argument(
        "--sim-rate", type=float, default=None, help="fix rate in Hz (default: trial sim.rate_hz)"
    )
    g.add_argument(
        "--sim-seed", type=int, default=None, help="random seed (default: from the rover id)"
    )
    g.add_argument(
        "--sim-float-after",
        type=float,
        default=5.0,
        help="corrections older than this (s) -> RTK float",
    )
    g.add_argument(
        "--sim-single-after", type=float, default=30.0, help="older than this (s) -> single"
    )
    g.add_argument(
        "--sim-output-delay",
        type=float,
        default=None,
        metavar="S",
        help="receiver output latency after each epoch (default: 20-60 ms, per rover)",
    )
    g.add_argument(
        "--sim-ttf",
        type=float,
        default=8.0,
        help="median time to re-fix (s) after corrections return",
    )
    p.add_argument(
        "--epoch-gap",
        type=float,
        default=0.0,
        metavar="S",
        help="end an epoch when the receiver has been quiet S seconds after a line (lower "
        "latency; default 0: an epoch ends when the next starts)",
    )
    p.add_argument(
        "--latency-log",
        metavar="FILE",
        default=None,
        help="diagnostics: at exit write [receipt time ns, latency ms] of every correction "
        "(base publish -> receipt) as JSON to FILE (used by bench/bench_corrections.py)",
    )
    add_status_period_arg(p)
    zconf.add_zenoh_args(p)


def nmea_schedule(data: bytes) -> list[tuple[int, float]]:
    """Replay schedule of an NMEA log: (offset of the first sentence of each new UTC time,
    seconds of day) from GGA/RMC time fields; empty when the log has none (UBX-only logs are
    then paced by bytes)."""
    import re

    sched: list[tuple[int, float]] = []
    last: float | None = None
    day = 0.0
    for m in re.finditer(rb"\$[A-Z]{2}(?:GGA|RMC|GNS),(\d{2})(\d{2})(\d{2}(?:\.\d+)?),", data):
        t = int(m.group(1)) * 3600 + int(m.group(2)) * 60 + float(m.group(3)) + day
        if last is not None and t < last - 43200:
            day += 86400.0
            t += 86400.0
        if last is None or abs(t - last) > 1e-6:
            sched.append((m.start(), t))
            last = t
    return sched


def build_sim(ns: argparse.Namespace, trial: Any, rover_id: str) -> Any:
    """The SimReceiver for `--sim`: robot on the rover's planned path, receiver model."""
    import zlib

    import numpy as np

    from navtest.errors import ConfigError
    from rover_agent.path import mission
    from rover_agent.robot import Robot, RobotParams, RobotState
    from rover_agent.simrx import RxParams, SimReceiver

    if trial is None:
        raise ConfigError("--sim needs a trial file (--trial T.toml) with this rover's path")
    spec = trial.rover(rover_id)
    if spec is None:
        ids = ", ".join(r.id for r in trial.rovers) or "none"
        raise ConfigError(f"--id {rover_id!r}: not a rover of trial {trial.source} (rovers: {ids})")
    sim = spec.sim
    rate = ns.sim_rate if ns.sim_rate is not None else sim.rate_hz
    if not 0.1 <= rate <= 20:
        raise ConfigError(f"--sim-rate {rate}: expected 0.1..20 Hz")
    if not 0 < ns.sim_float_after < ns.sim_single_after:
        raise ConfigError("--sim-float-after must be > 0 and < --sim-single-after")
    seed = ns.sim_seed if ns.sim_seed is not None else zlib.crc32(rover_id.encode())
    start, yaw, legs = mission(
        spec.path, spec.static, loops=sim.loops, visits=sim.visits, dwell_s=sim.dwell_s
    )
    # robots wait a few seconds at the start so the receiver gets corrections and a fix
    from rover_agent.path import Leg

    legs = [Leg(None, 3.0), *legs]
    robot = Robot(
        RobotParams(cruise_mps=sim.speed_mps, tracking_error_m=sim.tracking_error_m),
        RobotState(start[0], start[1], yaw),
        legs,
        np.random.default_rng(seed),
    )
    params = RxParams(
        float_after_s=ns.sim_float_after,
        single_after_s=ns.sim_single_after,
        ttf_median_s=max(0.1, ns.sim_ttf),
    )
    delay = ns.sim_output_delay
    if delay is not None and not 0 <= delay < 1.0 / rate:
        raise ConfigError(
            f"--sim-output-delay {delay}: expected 0 <= S < 1/rate ({1.0 / rate:g} s)"
        )
    return SimReceiver(
        robot, trial.frame(), rate_hz=rate, params=params, seed=seed + 1, output_delay_s=delay
    )


def cmd_rover(ns: argparse.Namespace) -> int:
    """Run the rover agent until SIGINT/SIGTERM (or the end of a --file with --exit-at-eof).
    With `--also`, further simulated rovers run in this process (one thread each, one
    shared Zenoh session), each with its own publishers, subscriber, decoder and journal."""
    import json

    from navtest import sources, zconf
    from navtest.errors import ConfigError
    from navtest.journal import Journal, default_journal_dir
    from navtest.trial import ID_RE
    from rover_agent.agent import CorrectionHub, RoverAgent

    # A waiting thread gets the GIL after at most the switch interval (default 5 ms): the
    # corrections callback must not wait that long behind the fix loop.
    sys.setswitchinterval(0.0005)
    from navtest.trial import resolve_trial

    trial, trial_name = resolve_trial(ns.trial)
    ids = [ns.id, *ns.also]
    for rid in ids:
        if not ID_RE.match(rid):
            raise ConfigError(f"--id {rid!r}: expected letters, digits, '_', '-', '.'")
    if len(set(ids)) != len(ids):
        raise ConfigError(f"--id/--also: rover ids repeat: {ids}")
    if ns.also and not ns.sim:
        raise ConfigError("--also needs --sim (one receiver per rover)")
    if ns.base is not None and not ID_RE.match(ns.base):
        raise ConfigError(f"--base {ns.base!r}: expected letters, digits, '_', '-', '.'")

    def make_source(rid: str) -> sources.ByteSource:
        if ns.serial:
            return sources.SerialSource(ns.serial, ns.baud)
        if ns.tcp:
            host, port = sources.parse_host_port(ns.tcp)
            return sources.TcpSource(host, port)
        if ns.file:
            return sources.FileSource(ns.file, rate=ns.rate, schedule=nmea_schedule)
        sim: sources.ByteSource = build_sim(ns, trial, rid)
        return sim

    from rover_agent.backfill import attach, parse_seq_ranges

    # every flag checked before a source opens or a Zenoh session starts
    parse_seq_ranges(ns.drop_seq)
    if ns.backfill_keep < 0:
        raise ConfigError(f"--backfill-keep {ns.backfill_keep}: expected >= 0")
    built = [(rid, make_source(rid)) for rid in ids]
    jdir = None if ns.no_journal else (Path(ns.journal) if ns.journal else default_journal_dir())
    session = zconf.open_session(zconf.options_from_args(ns))
    from navtest.proc import stop_event

    stop = stop_event()
    agents: list[RoverAgent] = []
    for rid, source in built:
        journal = Journal(jdir, trial_name, rid, rotate=ns.journal_rotate) if jdir else None
        agent = RoverAgent(
            session,
            trial_name,
            rid,
            source,
            base=ns.base,
            journal=journal,
            status_period_s=max(0.1, ns.status_period),
            epoch_gap_s=max(0.0, ns.epoch_gap),
        )
        agent.keep_latency = ns.latency_log is not None
        agents.append(agent)
        log.info(
            "rover %s of trial %s: %s -> %s (corrections from %s; journal %s)",
            rid,
            trial_name,
            source.name,
            agent.key_fix,
            agent.key_rtcm,
            journal.dir if journal else "off",
        )
    for a in agents:
        attach(a, keep=ns.backfill_keep, drop_seq=ns.drop_seq, enabled=not ns.no_backfill)
    # several rovers in one process: one corrections subscriber for all (decoded once)
    hub = CorrectionHub(session, agents) if len(agents) > 1 else None
    if hub is not None:
        hub.start()
    threads = [
        threading.Thread(target=a.run, args=(stop,), name=f"rover-{a.rover_id}", daemon=True)
        for a in agents[1:]
    ]
    for t in threads:
        t.start()
    try:
        agents[0].run(stop, exit_on_eof=bool(ns.exit_at_eof))
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        if hub is not None:
            hub.close()
        for a in agents:
            log.info(
                "rover %s stopped: %d fixes published %s, rejects %s",
                a.rover_id,
                a.published,
                dict(a.counts),
                a.status().rejects or "none",
            )
        session.close()
        if ns.latency_log:
            lat = [[t, round(x * 1e3, 4)] for a in agents for t, x in a.corr_latency_s]
            Path(ns.latency_log).write_text(json.dumps(lat))
    return 0
