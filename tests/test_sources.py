"""navtest.sources: file replay pacing, TCP client reconnects, serial over a pty, back-off."""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from navtest.errors import ConfigError
from navtest.logio.nmea_write import gga_sentence, nmea_checksum
from navtest.sources import (
    Backoff,
    FileSource,
    SerialSource,
    TcpSource,
    parse_host_port,
    strip_comment_header,
)

PORT_TCP = 17901


def _read_until(src: object, n: int, timeout_s: float = 5.0) -> bytes:
    out = b""
    end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        out += src.read(0.05)  # type: ignore[attr-defined]
    return out


def test_backoff_grows_and_resets() -> None:
    b = Backoff(initial_s=0.5, max_s=4.0, jitter=0.0)
    assert [b.next_delay_s() for _ in range(5)] == [0.5, 1.0, 2.0, 4.0, 4.0]
    b.reset()
    assert b.next_delay_s() == 0.5


def test_parse_host_port() -> None:
    assert parse_host_port("127.0.0.1:5000") == ("127.0.0.1", 5000)
    assert parse_host_port("[::1]:2101") == ("::1", 2101)
    for bad in ("nohost", "host:", ":5", "h:70000", "h:x"):
        with pytest.raises(ConfigError, match="HOST:PORT"):
            parse_host_port(bad)


def test_strip_comment_header() -> None:
    assert strip_comment_header(b"# a\n#b\n$GPGGA,1\n#x\n") == (b"$GPGGA,1\n#x\n", 7)
    assert strip_comment_header(b"\xd3\x00") == (b"\xd3\x00", 0)


def test_gga_sentence_checksum_and_fields() -> None:
    s = gga_sentence(3600 * 12 + 34 * 60 + 56.78, 41.76, -123.42, 40.0, quality=4, corr_age_s=1.2)
    body, star, ck = s.decode().strip().lstrip("$").partition("*")
    assert star and nmea_checksum(body) == ck
    f = body.split(",")
    assert f[0] == "GNGGA" and f[1] == "123456.78"
    assert f[2].startswith("4145.6000000") and f[3] == "N"
    assert f[4].startswith("12325.2000000") and f[5] == "W"
    assert f[6] == "4" and f[13] == "1.2"


def test_file_replay_paced_by_schedule(tmp_path: Path) -> None:
    p = tmp_path / "cap.bin"
    p.write_bytes(b"# header\nAAAABBBBCCCC")
    # epochs at 0, 0.3, 0.6 s recorded; replayed at 2x -> 0, 0.15, 0.3 s
    src = FileSource(p, rate=2.0, schedule=lambda d: [(0, 100.0), (4, 100.3), (8, 100.6)])
    t0 = time.monotonic()
    got: list[tuple[float, bytes]] = []
    while not src.eof and time.monotonic() - t0 < 3:
        b = src.read(0.05)
        if b:
            got.append((time.monotonic() - t0, b))
    assert b"".join(b for _t, b in got) == b"AAAABBBBCCCC"
    assert src.header_bytes == len(b"# header\n")
    times = [t for t, _b in got]
    assert times[0] < 0.1
    assert 0.12 < times[1] < 0.3 and 0.27 < times[-1] < 0.5, times
    assert src.state == "eof"


def test_file_replay_fast_and_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "x.bin"
    p.write_bytes(bytes(range(256)) * 1000)
    src = FileSource(p, rate=0)
    assert _read_until(src, 256000, 2.0) == bytes(range(256)) * 1000
    with pytest.raises(ConfigError, match="no such file"):
        FileSource(tmp_path / "nope.bin")
    with pytest.raises(ConfigError, match="--rate"):
        FileSource(p, rate=-1)


@pytest.fixture
def tcp_server() -> Iterator[tuple[socket.socket, list[socket.socket]]]:
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", PORT_TCP))
    srv.listen(4)
    conns: list[socket.socket] = []

    def accept() -> None:
        while True:
            try:
                c, _a = srv.accept()
            except OSError:
                return
            conns.append(c)

    threading.Thread(target=accept, daemon=True).start()
    try:
        yield srv, conns
    finally:
        srv.close()
        for c in conns:
            c.close()


def test_tcp_source_reads_writes_and_reconnects(
    tcp_server: tuple[socket.socket, list[socket.socket]],
) -> None:
    _srv, conns = tcp_server
    src = TcpSource("127.0.0.1", PORT_TCP, backoff=Backoff(initial_s=0.1, max_s=0.2))
    assert src.read(0.1) == b""  # connects; nothing sent yet
    assert src.state == "connected"
    for _ in range(50):
        if conns:
            break
        time.sleep(0.02)
    conns[0].sendall(b"hello")
    assert _read_until(src, 5) == b"hello"
    assert src.write(b"\xd3corr") == 5
    conns[0].settimeout(2)
    assert conns[0].recv(100) == b"\xd3corr"
    # the receiver end hangs up: counted, reconnecting, then back
    conns[0].close()
    _read_until(src, 1, 0.5)
    assert src.errors["disconnected"] == 1
    deadline = time.monotonic() + 3
    while len(conns) < 2 and time.monotonic() < deadline:
        src.read(0.05)
    assert len(conns) == 2 and src.state == "connected" and src.connects == 2
    conns[1].sendall(b"again")
    assert _read_until(src, 5) == b"again"
    src.close()
    assert src.state == "stopped"


def test_tcp_source_refused_counts_and_backs_off() -> None:
    src = TcpSource("127.0.0.1", PORT_TCP + 1, backoff=Backoff(initial_s=0.2, max_s=0.4))
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.5:
        assert src.read(0.05) == b""
    # attempts at 0, ~0.2, ~0.6: back-off keeps it to a few tries
    assert 1 <= src.errors["connect_failed"] <= 3
    assert src.state == "reconnecting" and "retrying in" in src.detail
    assert src.write(b"x") == 0 and src.errors["write_dropped"] == 1


def test_serial_source_over_pty() -> None:
    master, slave = os.openpty()
    try:
        src = SerialSource(os.ttyname(slave), 115200)
        assert src.read(0.05) == b""
        assert src.state == "connected"
        os.write(master, b"$GPGGA,garbage\r\n")
        assert _read_until(src, 16) == b"$GPGGA,garbage\r\n"
        assert src.write(b"\xd3\x00\x13rtcm") == 7
        assert os.read(master, 100) == b"\xd3\x00\x13rtcm"
        src.close()
    finally:
        os.close(master)
        os.close(slave)


def test_serial_source_missing_device_retries() -> None:
    src = SerialSource("/dev/does-not-exist-navtest", 9600, backoff=Backoff(0.1, 0.2))
    assert src.read(0.05) == b""
    assert src.errors["connect_failed"] == 1 and src.state == "reconnecting"
    assert "/dev/does-not-exist-navtest" in src.detail
    with pytest.raises(ConfigError, match="baud"):
        SerialSource("/dev/null", 0)


def test_serial_source_reopens_its_path_after_an_unplug(tmp_path: Path) -> None:
    """The pty behind the device path closes (EIO on the port) and a new one takes the path:
    the source counts the loss, retries with a back-off capped at RETRY_MAX_S and reads
    the new device; `last_error` stays after the link is back."""
    dev = tmp_path / "ttyGNSS"

    def plug() -> int:
        master, slave = os.openpty()
        tmp = dev.with_suffix(".new")
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(dev)
        os.close(slave)
        return master

    master = plug()
    src = SerialSource(str(dev), 115200)
    assert src.backoff.max_s == SerialSource.RETRY_MAX_S
    src.backoff.initial_s = 0.05
    try:
        assert src.read(0.05) == b"" and src.state == "connected"  # (opening flushes input)
        os.write(master, b"one\r\n")
        assert _read_until(src, 5) == b"one\r\n"
        os.close(master)
        dev.unlink()
        assert _read_until(src, 1, 0.5) == b""
        assert src.state == "reconnecting" and src.errors["disconnected"] == 1
        assert src.errors["connect_failed"] >= 1 and str(dev) in src.last_error
        master = plug()
        deadline = time.monotonic() + 5
        while src.state != "connected" and time.monotonic() < deadline:
            src.read(0.05)
        os.write(master, b"two\r\n")
        assert _read_until(src, 5, 5.0) == b"two\r\n"
        assert src.state == "connected" and src.reconnects == 1 and str(dev) in src.last_error
    finally:
        src.close()
        os.close(master)
