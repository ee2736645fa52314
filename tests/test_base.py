"""`navtest base` as a real process on loopback Zenoh: file replay byte-exact against pyrtcm's
own reading of a real base capture, CRC failures of a corrupt capture reported, the simulator's
corrections and status, garbage on a TCP source, clean exit on SIGTERM.

Also the process/Zenoh helpers the rover tests import (`Procs`, `open_zenoh`, `Collector`)."""

from __future__ import annotations

import io
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from pyrtcm import RTCMReader

from navtest import keys, schema
from navtest.proc import child_env
from navtest.sources import strip_comment_header

ROOT = Path(__file__).resolve().parent.parent
PORT_BASE = 17400


# ----------------------------------------------------------------------------- helpers


def open_zenoh(listen: str | None = None, connect: str | None = None) -> Any:
    """A plain zenoh peer session on loopback (no navtest helpers), multicast off."""
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/delay", "0")
    c.insert_json5("listen/endpoints", json.dumps([listen] if listen else ["tcp/127.0.0.1:0"]))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps([connect]))
    return zenoh.open(c)


class Collector:
    """Subscribes to a key expression and keeps (key, payload, receipt time ns)."""

    def __init__(self, session: Any, key: str) -> None:
        self.items: list[tuple[str, bytes, int]] = []
        self._mx = threading.Lock()

        def cb(s: Any) -> None:
            with self._mx:
                self.items.append((str(s.key_expr), s.payload.to_bytes(), time.time_ns()))

        self.sub = session.declare_subscriber(key, cb)

    def decoded(self, key_part: str = "") -> list[dict[str, Any]]:
        with self._mx:
            items = list(self.items)
        return [msgpack.unpackb(p) for k, p, _t in items if key_part in k]

    def wait(
        self, pred: Callable[[Collector], bool], timeout_s: float, what: str = "condition"
    ) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if pred(self):
                return
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Procs:
    """Starts navtest subprocesses; stops them all (SIGTERM, then SIGKILL) by PID."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        out = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - owned by the process
        env = child_env(
            {**os.environ, "PYTHONUNBUFFERED": "1", "XDG_DATA_HOME": str(self.log_dir / "xdg")}
        )
        p = subprocess.Popen(
            [sys.executable, "-m", "navtest_cli.main", *args],
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
        )
        self.procs.append((name, p))
        return p

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def stop(self, p: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                return p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
                raise AssertionError(f"pid {p.pid} ignored SIGTERM for {timeout_s} s") from None
        return int(p.returncode)

    def stop_all(self) -> None:
        for _n, p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for _n, p in self.procs:
            try:
                p.wait(8)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    ps = Procs(tmp_path)
    try:
        yield ps
    finally:
        ps.stop_all()


def zargs(port: int) -> list[str]:
    """Explicit loopback endpoint flags for a process connecting to a test listener."""
    return ["--no-default-endpoint", "--connect", f"tcp/127.0.0.1:{port}"]


# ----------------------------------------------------------------------------- tests


def test_file_replay_publishes_exactly_the_capture(data_dir: Path, procs: Procs) -> None:
    port = PORT_BASE
    cap = data_dir / "gpsd" / "ublox-zed-f9t-rtcm3.log"
    data, _ = strip_comment_header(cap.read_bytes())
    expected = [raw for raw, _m in RTCMReader(io.BytesIO(data), quitonerror=0) if raw]
    assert len(expected) == 182
    z = open_zenoh(listen=f"tcp/127.0.0.1:{port}")
    try:
        col = Collector(z, keys.base_rtcm("t1", "**").replace("/**/rtcm", "/*/rtcm"))
        stat = Collector(z, keys.base_status("t1", "*"))
        p = procs.start(
            "base", "base", "--trial", "t1", "--id", "f9t", "--file", str(cap), "--rate", "0",
            "--exit-at-eof", "--wait-subscriber", "10", *zargs(port),
        )  # fmt: skip
        assert p.wait(30) == 0, procs.log("base")
        col.wait(lambda c: sum(len(d["frames"]) for d in c.decoded()) >= 182, 5, "182 frames")
        msgs = [schema.decode(pl, schema.RtcmCorrection) for _k, pl, _t in col.items]
        got = [f for m in msgs for f in m.frames]
        assert got == expected  # byte-exact, in order, nothing extra
        assert [m.seq for m in msgs] == list(range(len(msgs)))
        assert all(m.base == "f9t" for m in msgs)
        assert [t for m in msgs for t in m.msg_types] == [int.from_bytes(f[3:5]) >> 4 for f in got]
        # batched per epoch: 26 epochs of 7 frames, not 182 samples
        assert len(msgs) <= 30, len(msgs)
        last = schema.decode(stat.items[-1][1], schema.BaseStatus)
        assert last.frames_ok == 182 and last.state == "stopped"
        assert last.antenna_lat_deg is not None and 44.0 < last.antenna_lat_deg < 44.1  # Bend, OR
    finally:
        z.close()


def test_file_with_bad_crc_reports_them(data_dir: Path, procs: Procs) -> None:
    port = PORT_BASE + 1
    cap = data_dir / "pyrtcm" / "pygpsdata-MIXED-RTCM3BADCRC.log"
    errs: list[str] = []
    good = [
        raw
        for raw, _m in RTCMReader(
            io.BytesIO(cap.read_bytes()), quitonerror=1, errorhandler=lambda e: errs.append(str(e))
        )
        if raw
    ]
    assert len(errs) == 1 and "CRC" in errs[0]  # pyrtcm's own count
    z = open_zenoh(listen=f"tcp/127.0.0.1:{port}")
    try:
        col = Collector(z, "navtest/t2/base/*/rtcm")
        stat = Collector(z, "navtest/t2/base/*/status")
        p = procs.start(
            "base", "base", "--trial", "t2", "--file", str(cap), "--rate", "0", "--exit-at-eof",
            "--wait-subscriber", "10", *zargs(port),
        )  # fmt: skip
        assert p.wait(30) == 0, procs.log("base")
        stat.wait(lambda c: bool(c.items), 5, "a status")
        time.sleep(0.3)
        last = schema.decode(stat.items[-1][1], schema.BaseStatus)
        assert last.frames_dropped == 1 and last.errors["bad_crc"] == 1
        assert last.frames_ok == len(good) == 6
        assert [f for d in col.decoded() for f in d["frames"]] == good
        assert "CRC" in procs.log("base")  # a clear log line naming the problem
    finally:
        z.close()


def test_sim_base_corrections_and_status(procs: Procs) -> None:
    port = PORT_BASE + 2
    z = open_zenoh(listen=f"tcp/127.0.0.1:{port}")
    try:
        col = Collector(z, "navtest/demo/base/base1/**")
        p = procs.start("base", "base", "--sim", "--wait-subscriber", "10", *zargs(port))
        col.wait(lambda c: len(c.decoded("/rtcm")) >= 3, 15, "3 epochs")
        col.wait(lambda c: len(c.decoded("/status")) >= 2, 5, "2 statuses")
        rt = [schema.decode(pl, schema.RtcmCorrection) for k, pl, _t in col.items if "rtcm" in k]
        first = rt[0]
        assert first.msg_types[:2] == [1005, 1230]  # a rover gets the ARP at once
        assert set(first.msg_types[2:]) == {1074, 1084, 1094, 1124}
        stream = b"".join(f for m in rt for f in m.frames)
        parsed = [m for raw, m in RTCMReader(io.BytesIO(stream), quitonerror=2) if raw]
        assert len(parsed) == sum(len(m.frames) for m in rt)
        # 1 Hz epochs
        ts = [t for k, _pl, t in col.items if "rtcm" in k]
        assert all(0.8e9 < b - a < 1.2e9 for a, b in itertools.pairwise(ts[1:]))
        st = schema.decode([pl for k, pl, _t in col.items if "status" in k][-1], schema.BaseStatus)
        assert st.state == "sim"
        assert st.antenna_lat_deg is not None and st.antenna_lon_deg is not None
        assert abs(st.antenna_lat_deg - 41.76) < 1e-7 and abs(st.antenna_lon_deg - 123.42) < 1e-7
        assert 0.5 < st.msg_rates_hz["1074"] <= 1.5 and st.bytes_per_s > 400
        assert procs.stop(p) == 0
        assert "stopped" in procs.log("base")
    finally:
        z.close()


def test_tcp_source_garbage_and_reconnect(procs: Procs) -> None:
    """Garbage and a truncated frame on a TCP source are counted; the server going away is
    survived with reconnects; good frames keep flowing."""
    import socket

    from base_station.rtcmgen import msg_1005

    port = PORT_BASE + 3
    tcp_port = 17920
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", tcp_port))
    srv.listen(2)
    z = open_zenoh(listen=f"tcp/127.0.0.1:{port}")
    good = msg_1005(7, (-2624332.3964, 3976987.5616, 4225783.1439))
    try:
        col = Collector(z, "navtest/t3/base/*/**")
        procs.start("base", "base", "--trial", "t3", "--tcp", f"127.0.0.1:{tcp_port}", *zargs(port))
        srv.settimeout(15)
        c, _ = srv.accept()
        time.sleep(0.5)
        c.sendall(b"\x00garbage\xff" * 10 + good + good[:-1] + b"\x01" + good)
        time.sleep(0.3)
        c.sendall(good[:10])  # truncated frame, then the link drops
        c.close()
        c2, _ = srv.accept()  # the base reconnects
        c2.sendall(good)
        col.wait(
            lambda cl: sum(len(d.get("frames", [])) for d in cl.decoded("/rtcm")) >= 3,
            5,
            "3 frames",
        )
        col.wait(
            lambda cl: any(
                d.get("errors", {}).get("disconnected") and d["state"] == "connected"
                for d in cl.decoded("/status")[-1:]
            ),
            5,
            "a status counting the disconnect, connected again",
        )
        frames = [f for d in col.decoded("/rtcm") for f in d["frames"]]
        assert frames == [good, good, good]
        st = col.decoded("/status")[-1]
        assert st["errors"]["bad_crc"] >= 1 and st["errors"]["garbage_bytes"] >= 90
        assert st["state"] == "connected"
        assert abs(st["antenna_lat_deg"] - 41.76) < 1e-6
        c2.close()
    finally:
        srv.close()
        z.close()


def test_scripted_outage_holds_corrections_back(procs: Procs) -> None:
    port = PORT_BASE + 4
    z = open_zenoh(listen=f"tcp/127.0.0.1:{port}")
    try:
        col = Collector(z, "navtest/to/base/b9/**")
        procs.start(
            "base", "base", "--sim", "--trial", "to", "--id", "b9", "--antenna", "10,20,30",
            "--outage-at", "2.5", "--outage-s", "3", "--wait-subscriber", "10", *zargs(port),
        )  # fmt: skip
        col.wait(lambda c: any(d.get("outage") for d in c.decoded("/status")), 10, "outage")
        col.wait(lambda c: not c.decoded("/status")[-1]["outage"], 6, "outage over")
        t_back = time.time_ns()
        col.wait(lambda c: c.items[-1][2] > t_back + 1.5e9, 5, "more samples")
        # between the first and the last status saying "outage" nothing was published
        held = [d["t_pub_ns"] for d in col.decoded("/status") if d["outage"]]
        assert len(held) >= 2
        rt = [d["t_pub_ns"] for d in col.decoded("/rtcm")]
        assert not [t for t in rt if held[0] <= t <= held[-1]]
        assert any(t < held[0] for t in rt) and any(t > held[-1] for t in rt)
        # the scripted outage is 3 s long
        assert 1.5e9 <= held[-1] - held[0] <= 3.5e9
    finally:
        z.close()


def test_serial_base_receiver_through_pty(procs: Procs) -> None:
    """`navtest base --serial` on a pty: a base receiver's RTCM3 with line noise in between
    comes out on Zenoh frame by frame, byte-exact, batched per epoch."""
    from base_station.sim import SimBaseSource
    from navtest.frame import Origin

    master, slave = os.openpty()
    port = PORT_BASE + 5
    z = open_zenoh(listen=f"tcp/127.0.0.1:{port}")
    try:
        col = Collector(z, "navtest/ts/base/*/**")
        procs.start(
            "base", "base", "--trial", "ts", "--serial", os.ttyname(slave), "--baud", "115200",
            *zargs(port),
        )  # fmt: skip
        col.wait(lambda c: bool(c.decoded("/status")), 15, "base status")
        sim = SimBaseSource(Origin(-33.9, 151.2, 50.0), station_id=11, msm=7)
        epochs = [sim.epoch_bytes(1_797_000_000.0 + k) for k in range(3)]
        for ep in epochs:
            os.write(master, b"$GPTXT,noise*00\r\n" + ep)
            time.sleep(0.3)
        col.wait(lambda c: len(c.decoded("/rtcm")) >= 3, 5, "3 epochs")
        got = [b"".join(d["frames"]) for d in col.decoded("/rtcm")]
        assert got == epochs
        col.wait(lambda c: c.decoded("/status")[-1]["antenna_lat_deg"] is not None, 3, "ARP")
        st = col.decoded("/status")[-1]
        assert abs(st["antenna_lat_deg"] + 33.9) < 1e-7 and st["errors"]["garbage_bytes"] >= 51
    finally:
        z.close()
        os.close(master)
        os.close(slave)
