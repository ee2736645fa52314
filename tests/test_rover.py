"""`navtest rover` as a real process: a serial receiver through a pty and a TCP receiver
(NMEA in -> fixes on Zenoh; corrections on Zenoh -> the receiver, byte-exact), garbage on the
line, invalid msgpack and wrong schemas on the corrections key, the MCAP journal, SIGTERM."""

from __future__ import annotations

import contextlib
import os
import select
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
from test_base import Collector, Procs, open_zenoh, procs, zargs

from base_station.rtcmgen import msg_1005
from navtest import keys, schema
from navtest.logio import StreamDecoder
from navtest.sources import strip_comment_header

__all__ = ["procs"]  # the fixture, imported from test_base

PORT = 17430


def _nmea_lines(data_dir: Path) -> list[bytes]:
    raw, _ = strip_comment_header((data_dir / "gpsd" / "nmea-rtk.log").read_bytes())
    return [ln + b"\n" for ln in raw.split(b"\n") if ln.strip()]


def _drain(fd: int, timeout_s: float, want: int) -> bytes:
    out = b""
    end = time.monotonic() + timeout_s
    while len(out) < want and time.monotonic() < end:
        r, _w, _x = select.select([fd], [], [], 0.05)
        if r:
            out += os.read(fd, 65536)
    return out


def _correction(base: str, seq: int, frames: list[bytes]) -> bytes:
    return schema.RtcmCorrection(
        base=base,
        seq=seq,
        t_pub_ns=time.time_ns(),
        frames=frames,
        msg_types=[1005] * len(frames),
    ).encode()


@pytest.fixture
def pty() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        with contextlib.suppress(OSError):
            os.close(slave)


def _check_fixes(fixes: list[dict[str, Any]], lines: list[bytes], rover: str) -> None:
    # what the shared decoder makes of the same bytes is what must arrive, one fix per epoch
    dec = StreamDecoder("expected")
    exp = dec.feed(b"".join(lines)) + dec.flush()
    assert len(exp) == 122
    assert len(fixes) == len(exp)
    assert [f["seq"] for f in fixes] == list(range(len(fixes)))
    assert [f["quality"] for f in fixes] == [2] * 104 + [4] * 18
    for f, e in zip(fixes, exp, strict=True):
        assert f["rover"] == rover and f["t_gnss_ns"] == e["t_ns"]
        assert f["lat_deg"] == e["lat_deg"] and f["lon_deg"] == e["lon_deg"]
        assert f["sats"] == e["sats"] and f["corr_age_s"] == e["corr_age_s"]
        assert f["t_pub_ns"] >= f["t_gnss_ns"]
    assert fixes[0]["speed_mps"] == pytest.approx(0.148 * 0.514444, abs=1e-6)


def test_serial_receiver_through_pty(
    data_dir: Path, procs: Procs, pty: tuple[int, str], tmp_path: Path
) -> None:
    master, dev = pty
    lines = _nmea_lines(data_dir)
    z = open_zenoh(listen=f"tcp/127.0.0.1:{PORT}")
    try:
        col = Collector(z, "navtest/tp/rover/*/**")
        pub = z.declare_publisher(keys.base_rtcm("tp", "b1"))
        procs.start(
            "rover", "rover", "--id", "rp", "--trial", "tp", "--serial", dev, "--baud", "9600",
            "--journal", str(tmp_path / "j"), "--epoch-gap", "0.3", *zargs(PORT),
        )  # fmt: skip
        col.wait(lambda c: bool(c.decoded("/status")), 15, "rover status")
        # garbage first: counted, nothing published from it
        os.write(master, b"\x00\xffNOT NMEA AT ALL\r\n$GNGGA,broken*00\r\n")
        for i in range(0, len(lines), 8):  # like a receiver: bursts of sentences
            os.write(master, b"".join(lines[i : i + 8]))
            time.sleep(0.01)
        col.wait(lambda c: len(c.decoded("/fix")) >= 122, 15, "122 fixes")
        time.sleep(0.5)
        _check_fixes(col.decoded("/fix"), lines, "rp")
        # corrections published on Zenoh come out of the pty byte-exact
        f1 = msg_1005(1, (1.0e6, 2.0e6, 3.0e6))
        f2 = msg_1005(2, (4.0e6, 5.0e6, 6.0e6))
        for k in range(3):
            pub.put(_correction("b1", k, [f1, f2]))
            time.sleep(0.05)
        got = _drain(master, 5, 3 * (len(f1) + len(f2)))
        assert got == (f1 + f2) * 3
        # bad samples on the corrections key: rejected per reason, nothing written
        pub.put(b"\xc1\xc1 not msgpack")
        pub.put(msgpack.packb({"type": "fix", "v": 1}))
        pub.put(msgpack.packb({"type": "rtcm", "v": 1, "base": "b1", "seq": -1, "t_pub_ns": 1}))
        pub.put(_correction("b1", 9, [f1[:-1]]))  # a truncated frame
        time.sleep(1.5)
        assert _drain(master, 0.3, 1) == b""
        col.wait(
            lambda c: sum(c.decoded("/status")[-1]["rejects"].get(r, 0)
                          for r in ("not_msgpack", "wrong_type", "bad_field", "bad_frame")) == 4,
            5,
            "4 rejects in the status",
        )  # fmt: skip
        st = col.decoded("/status")[-1]
        assert st["rejects"]["not_msgpack"] == 1 and st["rejects"]["wrong_type"] == 1
        assert st["rejects"]["bad_field"] == 1 and st["rejects"]["bad_frame"] == 1
        assert (
            sum(v for k, v in st["rejects"].items() if k.startswith(("garbage", "bad_check"))) >= 1
        )
        assert st["corrections"] == "fresh" and st["base"] == "b1" and st["fixes_published"] == 122
        # still alive after all that, and it shuts down cleanly
        p = procs.procs[0][1]
        assert p.poll() is None
        assert procs.stop(p) == 0
        log = procs.log("rover")
        assert "not msgpack" in log and "rejected" in log
    finally:
        z.close()
    # the journal holds every published fix, byte-exact
    from mcap.reader import make_reader

    files = sorted((tmp_path / "j" / "tp" / "rp").glob("*.mcap"))
    assert len(files) == 1
    with open(files[0], "rb") as fh:
        r = make_reader(fh)
        assert r.get_header().library == "navtest"
        every = [(ch.topic, sc.name if sc else "", m) for sc, ch, m in r.iter_messages()]
    # fixes, and the statuses that say when the rover had a Zenoh link
    assert {(t, n) for t, n, _m in every} == {
        ("navtest/tp/rover/rp/fix", "navtest.fix"),
        ("navtest/tp/rover/rp/status", "navtest.rover_status"),
    }
    msgs = [x for x in every if x[0].endswith("/fix")]
    published = {p for k, p, _t in col.items if k.endswith("/fix")}
    assert {m.data for _t, _n, m in msgs} == published
    assert [m.sequence for _t, _n, m in msgs] == list(range(122))
    assert all(m.publish_time == msgpack.unpackb(m.data)["t_pub_ns"] for _t, _n, m in msgs)


def test_tcp_receiver(data_dir: Path, procs: Procs) -> None:
    lines = _nmea_lines(data_dir)
    tcp_port = 17930
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", tcp_port))
    srv.listen(2)
    srv.settimeout(15)
    z = open_zenoh(listen=f"tcp/127.0.0.1:{PORT + 1}")
    try:
        col = Collector(z, "navtest/tt/rover/*/**")
        pub = z.declare_publisher(keys.base_rtcm("tt", "b7"))
        procs.start(
            "rover", "rover", "--id", "rt", "--trial", "tt", "--tcp", f"127.0.0.1:{tcp_port}",
            "--base", "b7", "--no-journal", "--epoch-gap", "0.3", *zargs(PORT + 1),
        )  # fmt: skip
        c, _ = srv.accept()
        col.wait(lambda cl: bool(cl.decoded("/status")), 15, "rover status")
        half = len(lines) // 2
        c.sendall(b"".join(lines[:half]))
        time.sleep(0.2)
        # the receiver's TCP server restarts mid-stream: the rover reconnects
        c.close()
        c, _ = srv.accept()
        c.sendall(b"".join(lines[half:]))
        col.wait(lambda cl: len(cl.decoded("/fix")) >= 122, 15, "122 fixes")
        _check_fixes(col.decoded("/fix"), lines, "rt")
        f1 = msg_1005(3, (1.5e6, 2.5e6, 3.5e6))
        other = z.declare_publisher(keys.base_rtcm("tt", "b8"))
        other.put(_correction("b8", 0, [msg_1005(9, (1.0, 2.0, 3.0))]))  # not our base
        for k in range(2):
            pub.put(_correction("b7", k, [f1]))
            time.sleep(0.05)
        c.settimeout(5)
        got = b""
        while len(got) < 2 * len(f1):
            got += c.recv(4096)
        assert got == f1 * 2
        col.wait(
            lambda cl: (
                cl.decoded("/status")[-1]["link_state"] == "connected"
                and cl.decoded("/status")[-1]["rejects"].get("source_disconnected", 0) == 1
            ),
            5,
            "status with the reconnect",
        )
        c.close()
    finally:
        srv.close()
        z.close()


def test_bad_arguments_exit_2(procs: Procs) -> None:
    p = procs.start("bad", "rover", "--id", "nope", "--sim", "--no-journal", *zargs(PORT + 2))
    assert p.wait(20) == 2
    assert "not a rover of trial" in procs.log("bad")
    p = procs.start("bad2", "rover", "--id", "r1", "--trial", "missing.toml", *zargs(PORT + 2))
    assert p.wait(20) == 2
    assert "missing.toml" in procs.log("bad2")
    # backfill flags are checked before any source or Zenoh session opens
    for name, flags, says in (
        ("bad3", ("--drop-seq", "9-x"), "--drop-seq '9-x'"),
        ("bad4", ("--backfill-keep", "-5"), "--backfill-keep -5"),
    ):
        p = procs.start(name, "rover", "--id", "r1", "--sim", "--no-journal", *flags,
                        *zargs(PORT + 2))  # fmt: skip
        assert p.wait(20) == 2
        assert says in procs.log(name), procs.log(name)


def test_ubx_receiver_through_pty_and_sigint(
    data_dir: Path, procs: Procs, pty: tuple[int, str]
) -> None:
    """A u-blox ZED-F9R on the line (UBX + NMEA + RTCM3 mixed, RTK float): one fix per epoch
    with carrSoln float (5) and hAcc; SIGINT stops the rover with exit 0."""
    import signal

    master, dev = pty
    raw, _ = strip_comment_header((data_dir / "gpsd" / "ublox-zed-f9r.log").read_bytes())
    z = open_zenoh(listen=f"tcp/127.0.0.1:{PORT + 3}")
    try:
        col = Collector(z, "navtest/tu/rover/ru/**")
        p = procs.start(
            "rover", "rover", "--id", "ru", "--trial", "tu", "--serial", dev, "--no-journal",
            *zargs(PORT + 3),
        )  # fmt: skip
        col.wait(lambda c: bool(c.decoded("/status")), 15, "rover status")
        for i in range(0, len(raw), 512):
            os.write(master, raw[i : i + 512])
            time.sleep(0.002)
        # without --epoch-gap the last epoch completes only when the stream ends (SIGINT)
        col.wait(lambda c: len(c.decoded("/fix")) >= 29, 15, "29 fixes")
        p.send_signal(signal.SIGINT)
        assert p.wait(10) == 0
        col.wait(lambda c: len(c.decoded("/fix")) == 30, 3, "the last epoch at shutdown")
        fixes = col.decoded("/fix")
        assert {f["quality"] for f in fixes} == {5}
        assert all(f["h_acc_m"] is not None and 0 < f["h_acc_m"] < 1.0 for f in fixes)
        assert not col.decoded("/status")[-1]["rejects"]
    finally:
        z.close()
