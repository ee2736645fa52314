"""The base and the rovers reconnect by themselves, each fault injected with real processes
and sockets on loopback: the router killed (`kill -9`) and restarted on the same port, the
receiver's serial device unplugged and plugged back (a pty closed, another one put behind the
same device path, as a udev symlink does), an NTRIP caster process killed and started again.
The statuses say so (reconnect counters, last error), and the rover's journal holds every fix
of the time its router was gone, served to whoever asks through the journal backfill.

Every process is started here and stopped by its PID; every wait is bounded."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from test_base import ROOT, Collector, Procs, open_zenoh, procs, zargs

from base_station.rtcmgen import msg_1005
from navtest import keys, schema
from navtest.logio.nmea_write import gga_sentence
from navtest.proc import child_env, wait_until
from navtest.recording import Recording, iter_messages

__all__ = ["procs"]  # the fixture, imported from test_base


def free_port() -> int:
    """A TCP port of 127.0.0.1 nobody listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _client(port: int) -> Any:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


def _client_args(port: int) -> list[str]:
    return ["--mode", "client", *zargs(port)]


class Router:
    """`navtest router` on tcp/127.0.0.1:PORT; kill() is `kill -9` of its PID."""

    def __init__(self, port: int, log_dir: Path) -> None:
        self.port = port
        self.log_dir = log_dir
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0

    def start(self) -> None:
        self.starts += 1
        out = open(self.log_dir / f"router{self.starts}.log", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "navtest_cli.main", "router", "--no-acl-log",
             "--listen", f"tcp/127.0.0.1:{self.port}"],
            cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=child_env(),
        )  # fmt: skip
        assert wait_until(lambda: listening(self.port), 20), "router did not listen"

    def kill(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def _journal_seqs(journal_dir: Path, topic: str) -> list[int]:
    seqs: list[int] = []
    for path in sorted(journal_dir.rglob("*.mcap")):
        seqs += [m.sequence for m in iter_messages(path, Recording()) if m.topic == topic]
    return sorted(seqs)


def test_router_killed_and_restarted(procs: Procs, tmp_path: Path) -> None:
    """Base and rover (clients of a router) go on through `kill -9` of the router and its
    restart on the same port: fixes and corrections flow again, both statuses count the
    reconnect and name the lost link, and every fix of the outage is in the rover's journal
    and comes back through the backfill."""
    port = free_port()
    router = Router(port, tmp_path)
    router.start()
    jdir = tmp_path / "journal"
    z: Any = None
    try:
        z = _client(port)
        col = Collector(z, "navtest/demo/**")
        procs.start("base", "base", "--trial", "demo", *_client_args(port))
        procs.start(
            "rover", "rover", "--sim", "--id", "r1", "--trial", "demo", "--journal", str(jdir),
            "--status-period", "0.5", *_client_args(port),
        )  # fmt: skip
        col.wait(lambda c: len(c.decoded("/rover/r1/fix")) >= 5, 40, "fixes before the fault")
        col.wait(lambda c: bool(c.decoded("/base/base1/rtcm")), 20, "corrections")
        col.wait(
            lambda c: any(s["zenoh_state"] == "connected" for s in c.decoded("/r1/status")),
            10,
            "rover status: connected",
        )
        router.kill()
        t_kill = time.monotonic()
        seq_before = max(f["seq"] for f in col.decoded("/rover/r1/fix"))
        rtcm_before = max(c["seq"] for c in col.decoded("/base/base1/rtcm"))
        time.sleep(3.0)  # 15 fixes at 5 Hz published into the void (and journaled)
        router.start()
        col.wait(
            lambda c: max(f["seq"] for f in c.decoded("/rover/r1/fix")) > seq_before + 15,
            30,
            "fixes after the restart",
        )
        back_s = time.monotonic() - t_kill - 3.0
        col.wait(
            lambda c: max(m["seq"] for m in c.decoded("/base/base1/rtcm")) > rtcm_before + 5,
            20,
            "corrections after the restart",
        )

        def last(key: str) -> dict[str, Any]:
            return col.decoded(key)[-1]

        col.wait(
            lambda c: (
                last("/rover/r1/status")["zenoh_reconnects"] >= 1
                and last("/base/base1/status")["zenoh_reconnects"] >= 1
            ),
            10,
            "statuses with the reconnect",
        )
        for st in (last("/rover/r1/status"), last("/base/base1/status")):
            assert st["zenoh_state"] == "connected" and st["zenoh_reconnects"] == 1, st
            assert f"127.0.0.1:{port}" in st["zenoh_error"] and "lost" in st["zenoh_error"]
        seen = sorted({f["seq"] for f in col.decoded("/rover/r1/fix")})
        missing = sorted(set(range(seen[0], seen[-1] + 1)) - set(seen))
        assert len(missing) >= 10, f"the outage lost too few fixes to prove anything: {missing}"
        # the backfill serves every fix of the outage from the rover's ring / journal
        got: set[int] = set()
        sel = f"{keys.rover_journal('demo', 'r1')}?from={missing[0]};to={missing[-1]}"
        for reply in z.get(sel, timeout=10.0):
            batch = schema.decode(reply.ok.payload.to_bytes(), schema.FixBatch)
            got |= {f["seq"] for f in batch.fixes}
        assert set(missing) <= got
        print(f"router back after {back_s:.1f} s; outage fixes {len(missing)}, all backfilled")
    finally:
        if z is not None:
            z.close()
        procs.stop_all()
        router.stop()
    # and on disk: every fix the rover made, the outage's included
    seqs = _journal_seqs(jdir, keys.rover_fix("demo", "r1"))
    assert seqs == list(range(len(seqs))) and seqs[-1] >= seen[-1]


# ----------------------------------------------------------------------------- serial


class Pty:
    """A pty behind a stable device path (a symlink, as udev's /dev/serial/by-id/...):
    unplug() closes it and removes the path; plug() makes a new one behind the same path."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.master: int | None = None

    def plug(self) -> None:
        master, slave = os.openpty()
        name = os.ttyname(slave)
        os.close(slave)  # the rover opens the device itself
        tmp = self.path.with_suffix(".new")
        tmp.symlink_to(name)
        tmp.replace(self.path)
        self.master = master

    def unplug(self) -> None:
        if self.master is not None:
            os.close(self.master)
            self.master = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def write(self, data: bytes) -> None:
        assert self.master is not None
        os.write(self.master, data)


@pytest.fixture
def device(tmp_path: Path) -> Iterator[Pty]:
    d = Pty(tmp_path / "ttyGNSS")
    try:
        yield d
    finally:
        d.unplug()


def _epochs(t0_s: float, n: int) -> list[bytes]:
    return [
        gga_sentence(t0_s + k, 41.76 + k * 1e-6, 123.42, 40.0, quality=4, corr_age_s=1.0)
        for k in range(n)
    ]


def test_serial_device_unplugged_and_plugged_back(
    procs: Procs, device: Pty, tmp_path: Path
) -> None:
    """The receiver's device goes away mid-stream and comes back behind the same path: the
    rover reopens it (back-off capped at a few seconds), every epoch sent before and after
    is published, and the status counts the reconnect and names the failure."""
    port = free_port()
    device.plug()
    z = open_zenoh(listen=f"tcp/127.0.0.1:{port}")
    try:
        col = Collector(z, "navtest/ts/rover/rs/**")
        procs.start(
            "rover", "rover", "--id", "rs", "--trial", "ts", "--serial", str(device.path),
            "--no-journal", "--epoch-gap", "0.2", "--status-period", "0.3", *zargs(port),
        )  # fmt: skip
        col.wait(
            lambda c: any(s["link_state"] == "connected" for s in c.decoded("/status")),
            20,
            "rover status: serial connected",
        )
        t0 = 12 * 3600.0
        for line in _epochs(t0, 5):
            device.write(line)
            time.sleep(0.05)
        col.wait(lambda c: len(c.decoded("/fix")) >= 5, 10, "5 fixes before the unplug")
        device.unplug()
        col.wait(
            lambda c: c.decoded("/status")[-1]["link_state"] == "reconnecting",
            10,
            "status: reconnecting",
        )
        time.sleep(1.0)  # unplugged: reopening fails a few times
        device.plug()
        col.wait(
            lambda c: c.decoded("/status")[-1]["link_state"] == "connected",
            10,
            "status: connected again",
        )
        for line in _epochs(t0 + 5, 5):
            device.write(line)
            time.sleep(0.05)
        col.wait(lambda c: len(c.decoded("/fix")) >= 10, 10, "5 fixes after the replug")
        fixes = col.decoded("/fix")
        assert [f["seq"] for f in fixes] == list(range(10))
        assert [f["t_gnss_ns"] for f in fixes] == sorted({f["t_gnss_ns"] for f in fixes})
        st = col.decoded("/status")[-1]
        assert st["source_reconnects"] == 1, st
        assert str(device.path) in st["source_error"], st
        assert st["rejects"].get("source_disconnected", 0) == 1
        assert st["rejects"].get("source_connect_failed", 0) >= 1
    finally:
        z.close()


# ----------------------------------------------------------------------------- NTRIP

CASTER = """
import os, socket, sys, threading, time
frame = bytes.fromhex(sys.argv[2])
parent = os.getppid()
def orphaned():  # the test run died: so do we
    while os.getppid() == parent:
        time.sleep(0.5)
    os._exit(1)
threading.Thread(target=orphaned, daemon=True).start()
srv = socket.socket()
srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
srv.bind(("127.0.0.1", int(sys.argv[1])))
srv.listen(4)
def serve(c):
    try:
        req = b""
        while b"\\r\\n\\r\\n" not in req:
            more = c.recv(4096)
            if not more:
                return
            req += more
        c.sendall(b"ICY 200 OK\\r\\n")
        while True:
            c.sendall(frame)
            time.sleep(0.2)
    except OSError:
        pass
while True:
    c, _ = srv.accept()
    threading.Thread(target=serve, args=(c,), daemon=True).start()
"""


def test_ntrip_caster_drops_and_returns(procs: Procs, tmp_path: Path) -> None:
    """The caster process is killed (`kill -9`: the connection drops, new ones are refused)
    and started again on the same port: the base reconnects with its back-off, corrections
    flow again, and the status counts the reconnect and names the failure."""
    cport, zport = free_port(), free_port()
    frame = msg_1005(7, (1.0e6, 2.0e6, 3.0e6))
    caster: subprocess.Popen[bytes] | None = None

    def start_caster() -> subprocess.Popen[bytes]:
        p = subprocess.Popen([sys.executable, "-c", CASTER, str(cport), frame.hex()])
        assert wait_until(lambda: listening(cport), 10), "caster did not listen"
        return p

    z = open_zenoh(listen=f"tcp/127.0.0.1:{zport}")
    try:
        caster = start_caster()
        col = Collector(z, "navtest/tn/base/bn/**")
        procs.start(
            "base", "base", "--trial", "tn", "--id", "bn", "--ntrip-gga", "never",
            "--ntrip", f"http://u:secret@127.0.0.1:{cport}/MP", "--antenna", "41.76,123.42,40",
            "--status-period", "0.3", *zargs(zport),
        )  # fmt: skip
        col.wait(lambda c: len(c.decoded("/rtcm")) >= 3, 20, "corrections from the caster")
        os.kill(caster.pid, signal.SIGKILL)
        caster.wait(5)
        col.wait(
            lambda c: c.decoded("/status")[-1]["state"] == "reconnecting",
            10,
            "status: reconnecting",
        )
        time.sleep(2.0)  # the caster is away: connections refused
        n_before = len(col.decoded("/rtcm"))
        caster = start_caster()
        col.wait(lambda c: len(c.decoded("/rtcm")) >= n_before + 3, 20, "corrections again")
        col.wait(
            lambda c: c.decoded("/status")[-1]["state"] == "connected",
            10,
            "status: connected again",
        )
        st = col.decoded("/status")[-1]
        assert st["source_reconnects"] == 1, st
        assert f"127.0.0.1:{cport}" in st["source_error"], st
        assert st["errors"].get("disconnected", 0) == 1
        assert st["errors"].get("connect_failed", 0) >= 1
        assert "secret" not in repr(st)
        got = [f for m in col.decoded("/rtcm") for f in m["frames"]]
        assert set(got) == {frame}
    finally:
        z.close()
        if caster is not None and caster.poll() is None:
            caster.kill()
            caster.wait(5)


def test_rover_started_before_its_router(procs: Procs, tmp_path: Path) -> None:
    """A rover (client) starts while its router is down: it reads and journals at once, and
    once the router is up, publishes and serves every fix made before through the backfill.
    Stopped before any router came up, it still exits cleanly."""
    port = free_port()
    jdir = tmp_path / "journal"
    early = procs.start(
        "early", "rover", "--sim", "--id", "r2", "--trial", "demo", "--no-journal",
        *_client_args(port),
    )  # fmt: skip
    procs.start(
        "rover", "rover", "--sim", "--id", "r1", "--trial", "demo", "--journal", str(jdir),
        "--status-period", "0.5", *_client_args(port),
    )  # fmt: skip
    assert wait_until(lambda: "journaling until it opens" in procs.log("early"), 20)
    assert procs.stop(early) == 0  # no router ever: SIGTERM still ends it at once
    assert wait_until(lambda: "journaling until it opens" in procs.log("rover"), 20)
    time.sleep(2.0)  # 10 fixes at 5 Hz with no router
    router = Router(port, tmp_path)
    z: Any = None
    try:
        router.start()
        z = _client(port)
        col = Collector(z, "navtest/demo/rover/r1/**")
        col.wait(lambda c: len(c.decoded("/fix")) >= 3, 20, "fixes once the router is up")
        first = min(f["seq"] for f in col.decoded("/fix"))
        assert first >= 10, f"fixes before the router came up: expected >= 10, got {first}"
        got: set[int] = set()
        for reply in z.get(f"{keys.rover_journal('demo', 'r1')}?from=0;to={first - 1}", timeout=10):
            got |= {
                f["seq"] for f in schema.decode(reply.ok.payload.to_bytes(), schema.FixBatch).fixes
            }
        assert got == set(range(first))
        col.wait(lambda c: bool(c.decoded("/status")), 10, "status")
        st = col.decoded("/status")[-1]
        assert st["zenoh_state"] == "connected" and st["zenoh_reconnects"] == 0, st
    finally:
        if z is not None:
            z.close()
        procs.stop_all()
        router.stop()


def test_base_waiting_for_its_router_stops_on_sigterm(procs: Procs, tmp_path: Path) -> None:
    """A base (client) whose router is not up reads its source and stops cleanly on SIGTERM
    (no Zenoh call holds the main thread); once the router is up, it publishes."""
    port = free_port()
    early = procs.start("early", "base", "--trial", "demo", *_client_args(port))
    assert wait_until(lambda: "publishing once it opens" in procs.log("early"), 20)
    assert procs.stop(early) == 0
    base = procs.start("base", "base", "--trial", "demo", "--status-period", "0.3",
                       *_client_args(port))  # fmt: skip
    assert wait_until(lambda: "publishing once it opens" in procs.log("base"), 20)
    router = Router(port, tmp_path)
    z: Any = None
    try:
        router.start()
        z = _client(port)
        col = Collector(z, "navtest/demo/base/base1/**")
        col.wait(lambda c: len(c.decoded("/rtcm")) >= 2, 20, "corrections once the router is up")
        col.wait(lambda c: bool(c.decoded("/status")), 10, "status")
        st = col.decoded("/status")[-1]
        assert st["zenoh_state"] == "connected" and st["errors"].get("no_session", 0) >= 1, st
        assert procs.stop(base) == 0
    finally:
        if z is not None:
            z.close()
        procs.stop_all()
        router.stop()


def test_undelivered_tail_of_a_journal(tmp_path: Path) -> None:
    """The fixes journaled after the last status that saw a Zenoh link; all of them when no
    status did; none from a journal without statuses."""
    from navtest.journal import Journal
    from rover_agent.backfill import undelivered

    fix_key, st_key = keys.rover_fix("tu", "r1"), keys.rover_status("tu", "r1")

    def journal(name: str, states: dict[int, str]) -> Path:
        j = Journal(tmp_path / name, "tu", "r1", flush_interval_s=0.0)
        for k in range(10):
            t = (1_797_000_000 + k) * 10**9
            fix = schema.Fix(rover="r1", seq=k, t_gnss_ns=t, t_pub_ns=t, lat_deg=41.0,
                             lon_deg=123.0, h_m=0.0, quality=4)  # fmt: skip
            j.write(fix_key, schema.Fix, fix.encode(), log_time_ns=t, publish_time_ns=t)
            if k in states:
                st = schema.RoverStatus(rover="r1", t_pub_ns=t + 1, zenoh_state=states[k])
                j.write(st_key, schema.RoverStatus, st.encode(), log_time_ns=t + 1,
                        publish_time_ns=t + 1)  # fmt: skip
        j.close()
        assert j.path is not None
        return j.path

    def seqs(path: Path) -> list[int]:
        return [schema.decode(p, schema.Fix).seq for p in undelivered(path, fix_key, st_key)]

    assert seqs(journal("a", {2: "connected", 5: "connected", 7: "disconnected"})) == [6, 7, 8, 9]
    assert seqs(journal("b", {3: "disconnected", 8: ""})) == list(range(10))
    assert seqs(journal("c", {})) == []


def test_rover_killed_while_its_router_is_down(procs: Procs, tmp_path: Path) -> None:
    """The router goes away, the rover journals on and is then killed (`kill -9`); started
    again once the router is back, it begins a new seq count that no backfill request would
    reach back from, so it publishes the previous run's fixes made after its last Zenoh link
    itself: each of them reaches a subscriber."""
    port = free_port()
    router = Router(port, tmp_path)
    router.start()
    jdir = tmp_path / "journal"
    args = ("rover", "--sim", "--id", "r1", "--trial", "demo", "--journal", str(jdir),
            "--status-period", "0.5", *_client_args(port))  # fmt: skip
    z: Any = None
    try:
        z = _client(port)
        col = Collector(z, keys.rover_fix("demo", "r1"))
        first = procs.start("rover", *args)
        col.wait(lambda c: len(c.decoded()) >= 5, 40, "fixes before the fault")
        router.kill()
        live_last = max(f["t_gnss_ns"] for f in col.decoded())
        time.sleep(3.0)  # 15 fixes journaled, published to no one
        os.kill(first.pid, signal.SIGKILL)
        first.wait(10)
        old = sorted(jdir.rglob("*.mcap"))
        assert len(old) == 1
        router.start()
        procs.start("rover2", *args)

        def batched(c: Collector) -> set[int]:
            return {f["t_gnss_ns"] for d in c.decoded() if d.get("type") == "fix_batch"
                    for f in d["fixes"]}  # fmt: skip

        lost = {
            msgpack.unpackb(m.data)["t_gnss_ns"]
            for m in iter_messages(old[0], Recording())
            if m.topic.endswith("/fix") and msgpack.unpackb(m.data)["t_gnss_ns"] > live_last
        }
        assert len(lost) >= 10, f"too few journaled fixes of the outage to prove anything: {lost}"
        col.wait(lambda c: lost <= batched(c), 30, "the previous run's outage fixes")
        assert "made after its last Zenoh link, published" in procs.log("rover2")
    finally:
        if z is not None:
            z.close()
        procs.stop_all()
        router.stop()
