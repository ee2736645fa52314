"""NTRIP client against fake casters on loopback: v2 chunked, v1 fallback, 401, a caster that
closes mid-stream, GGA upstream when the caster waits for it, and the CLI's base on a caster."""

from __future__ import annotations

import base64
import contextlib
import itertools
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from navtest.errors import ConfigError, SourceError
from navtest.logio.nmea_write import gga_sentence
from navtest.ntrip import ChunkedDecoder, NtripSource, NtripUrl
from navtest.sources import Backoff

ROOT = Path(__file__).resolve().parent.parent

PORT = 17910
_ports = itertools.count(PORT)


@dataclass
class Caster:
    """A scripted fake caster: `behaviour(conn, request_bytes)` handles each connection."""

    port: int
    behaviour: Callable[[socket.socket, bytes, Caster], None]
    requests: list[bytes] = field(default_factory=list)
    upstream: list[bytes] = field(default_factory=list)
    srv: socket.socket | None = None

    def start(self) -> None:
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", self.port))
        s.listen(8)
        self.srv = s
        threading.Thread(target=self._loop, daemon=True).start()

    def _loop(self) -> None:
        assert self.srv is not None
        while True:
            try:
                c, _ = self.srv.accept()
            except OSError:
                return
            threading.Thread(target=self._handle, args=(c,), daemon=True).start()

    def _handle(self, c: socket.socket) -> None:
        c.settimeout(5)
        req = b""
        try:
            while b"\r\n\r\n" not in req:
                more = c.recv(4096)
                if not more:
                    return
                req += more
            self.requests.append(req)
            self.behaviour(c, req, self)
        except OSError:
            pass
        finally:
            c.close()

    def stop(self) -> None:
        if self.srv is not None:
            # shutdown wakes the thread blocked in accept(); close alone would not
            with contextlib.suppress(OSError):
                self.srv.shutdown(socket.SHUT_RDWR)
            self.srv.close()


@pytest.fixture
def caster() -> Iterator[Callable[[Callable[[socket.socket, bytes, Caster], None]], Caster]]:
    made: list[Caster] = []

    def make(behaviour: Callable[[socket.socket, bytes, Caster], None]) -> Caster:
        c = Caster(next(_ports), behaviour)
        c.start()
        made.append(c)
        return c

    try:
        yield make
    finally:
        for c in made:
            c.stop()


def _read(src: NtripSource, n: int, timeout_s: float = 5.0) -> bytes:
    out = b""
    end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        out += src.read(0.05)
    return out


def _authorised(req: bytes, user: str = "u", pw: str = "p") -> bool:
    tok = base64.b64encode(f"{user}:{pw}".encode()).decode()
    return f"Authorization: Basic {tok}".encode() in req


def test_url_parsing() -> None:
    u = NtripUrl.parse("http://me:s%40cret@caster.example:2102/MOUNT1")
    assert (u.host, u.port, u.mount, u.user, u.password) == (
        "caster.example",
        2102,
        "MOUNT1",
        "me",
        "s@cret",
    )
    assert "s@cret" not in u.redacted() and "s@cret" not in repr(u)
    assert NtripUrl.parse("http://h/M").port == 2101
    for bad in ("ftp://h/M", "http://h:2101/", "http:///M"):
        with pytest.raises(ConfigError, match="--ntrip"):
            NtripUrl.parse(bad)


@pytest.mark.parametrize(
    "bad",
    [
        "ftp://me:s3cr3t@h/M",  # wrong scheme
        "http://me:s3cr3t@h:2101/",  # no mountpoint
        "http://me:s3cr3t@:2101/M",  # no host
        "http://me:s3cr3t@h:21x01/M",  # bad port
        "http://me:s3/cr3t@h/M",  # an unencoded '/' in the password
        "http://me:s3@cr3t@h:99999/M",  # an unencoded '@' in the password
        "http://me:s3cr3t@[::1/M",  # not a URL at all
        "me:s3cr3t@h/M",  # no scheme
    ],
)
def test_bad_url_errors_hide_the_password(bad: str) -> None:
    with pytest.raises(ConfigError, match="--ntrip") as e:
        NtripUrl.parse(bad)
    msg = str(e.value)
    assert "cr3t" not in msg and "s3" not in msg and "me:***@" in msg, msg


def test_base_cli_bad_ntrip_url_hides_the_password() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "navtest_cli.main", "base", "--trial", "tn", "--ntrip",
         "http://me:s3cr3t@caster.example:bad/MP"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "s3cr3t" not in r.stderr + r.stdout and "me:***@" in r.stderr, r.stderr


def test_chunked_decoder_any_split() -> None:
    body = b"5\r\nhello\r\n3;ext=1\r\nabc\r\n0\r\n\r\n"
    for cut in range(len(body)):
        d = ChunkedDecoder()
        assert d.feed(body[:cut]) + d.feed(body[cut:]) == b"helloabc"
        assert d.done
    with pytest.raises(SourceError, match="chunk size"):
        ChunkedDecoder().feed(b"zz\r\n")


def test_v2_chunked_stream(caster: Callable[..., Caster]) -> None:
    def v2(c: socket.socket, req: bytes, _cs: Caster) -> None:
        assert b"Ntrip-Version: Ntrip/2.0" in req and _authorised(req)
        c.sendall(
            b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\nTransfer-Encoding: chunked\r\n"
            b"Content-Type: gnss/data\r\n\r\n"
        )
        for k in range(3):
            payload = bytes([0xD3, k]) * 10
            c.sendall(f"{len(payload):x}\r\n".encode() + payload + b"\r\n")
            time.sleep(0.05)
        time.sleep(1)

    cs = caster(v2)
    src = NtripSource(f"http://u:p@127.0.0.1:{cs.port}/M", gga="never")
    data = _read(src, 60)
    assert data == b"".join(bytes([0xD3, k]) * 10 for k in range(3))
    assert src.version_used == 2 and src.state == "connected"
    src.close()


def test_v1_fallback_when_caster_hangs_up_on_v2(caster: Callable[..., Caster]) -> None:
    def v1_only(c: socket.socket, req: bytes, _cs: Caster) -> None:
        if b"HTTP/1.1" in req:
            return  # an old caster drops HTTP/1.1 requests
        c.sendall(b"ICY 200 OK\r\n" + b"\xd3\x00\x00RTCM")
        time.sleep(1)

    cs = caster(v1_only)
    # a 5 s back-off would apply to real failures; the v1 retry goes at once
    src = NtripSource(f"http://u:p@127.0.0.1:{cs.port}/M", gga="never", backoff=Backoff(5.0, 5.0))
    assert _read(src, 7, 2.0) == b"\xd3\x00\x00RTCM"
    assert src.version_used == 1
    assert src.errors["ntrip_closed"] == 1  # the failed v2 attempt, counted
    assert cs.requests[-1].startswith(b"GET /M HTTP/1.0")
    src.close()


def test_401_is_counted_and_retried(caster: Callable[..., Caster]) -> None:
    def deny(c: socket.socket, req: bytes, _cs: Caster) -> None:
        c.sendall(b"HTTP/1.1 401 Unauthorized\r\nWWW-Authenticate: Basic\r\n\r\n")

    cs = caster(deny)
    src = NtripSource(f"http://u:wrong@127.0.0.1:{cs.port}/M", backoff=Backoff(0.1, 0.2))
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.6:
        assert src.read(0.05) == b""
    assert src.errors["ntrip_unauthorized"] >= 2  # retried with back-off, never raised
    assert src.state == "reconnecting"
    assert "not authorised" in src.detail and "wrong" not in src.detail
    src.close()


def test_caster_closing_mid_stream_reconnects(caster: Callable[..., Caster]) -> None:
    def flaky(c: socket.socket, req: bytes, cs: Caster) -> None:
        c.sendall(b"ICY 200 OK\r\n" + f"part{len(cs.requests)}".encode())
        # then hang up

    cs = caster(flaky)
    src = NtripSource(f"http://127.0.0.1:{cs.port}/M", gga="never", backoff=Backoff(0.1, 0.2))
    data = _read(src, 15, 5.0)
    assert data.startswith(b"part1part2"), data
    assert src.errors["disconnected"] >= 1 and src.connects >= 2
    src.close()


def test_sourcetable_means_no_mountpoint(caster: Callable[..., Caster]) -> None:
    def table(c: socket.socket, req: bytes, _cs: Caster) -> None:
        c.sendall(b"SOURCETABLE 200 OK\r\nContent-Type: text/plain\r\n\r\nSTR;OTHER;...\r\n")

    cs = caster(table)
    src = NtripSource(f"http://127.0.0.1:{cs.port}/NOPE", backoff=Backoff(0.1, 0.2))
    src.read(0.1)
    assert src.errors["ntrip_no_mount"] == 1 and "NOPE" in src.detail
    src.close()


def test_gga_sent_when_caster_waits_for_it(caster: Callable[..., Caster]) -> None:
    def vrs(c: socket.socket, req: bytes, cs: Caster) -> None:
        c.sendall(b"ICY 200 OK\r\n")
        c.settimeout(5)
        got = c.recv(1000)  # a VRS caster sends nothing until it has our position
        cs.upstream.append(got)
        c.sendall(b"\xd3VRSDATA")
        time.sleep(1)

    cs = caster(vrs)
    gga = gga_sentence(time.time(), 41.76, 123.42, 40.0)
    src = NtripSource(
        f"http://127.0.0.1:{cs.port}/VRS", gga="auto", gga_wait_s=0.3, gga_provider=lambda: gga
    )
    assert _read(src, 8, 4.0) == b"\xd3VRSDATA"
    assert cs.upstream and cs.upstream[0].startswith(b"$GNGGA,") and src.gga_sent == 1
    src.close()


def test_base_process_on_a_caster(caster: Callable[..., Caster], tmp_path: Path) -> None:
    """`navtest base --ntrip` end to end: a v2 caster that wants a GGA, then drops us; every
    frame it sent arrives on Zenoh byte-exact; the status shows the reconnect."""
    from test_base import Collector, Procs, open_zenoh, zargs

    from base_station.rtcmgen import msg_1005
    from navtest import schema

    frames = [msg_1005(k, (1.0e6 + k, 2.0e6, 3.0e6)) for k in range(4)]

    def v2(c: socket.socket, req: bytes, cs: Caster) -> None:
        c.sendall(
            b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\nTransfer-Encoding: chunked\r\n\r\n"
        )
        if len(cs.requests) == 1:
            cs.upstream.append(c.recv(1000))  # waits for the rover position first
        for fr in frames[:2] if len(cs.requests) == 1 else frames[2:]:
            c.sendall(f"{len(fr):x}\r\n".encode() + fr + b"\r\n")
            time.sleep(0.1)
        if len(cs.requests) > 1:
            time.sleep(3)

    cs = caster(v2)
    ps = Procs(tmp_path)
    z = open_zenoh(listen="tcp/127.0.0.1:17420")
    try:
        col = Collector(z, "navtest/tn/base/*/**")
        ps.start(
            "base", "base", "--trial", "tn", "--ntrip", f"http://u:p@127.0.0.1:{cs.port}/MP",
            "--antenna", "41.76,123.42,40", *zargs(17420),
        )  # fmt: skip
        col.wait(
            lambda c: sum(len(d.get("frames", [])) for d in c.decoded("/rtcm")) >= 4, 20, "4 frames"
        )
        got = [f for d in col.decoded("/rtcm") for f in d["frames"]]
        assert got == frames
        assert (
            cs.upstream and cs.upstream[0].startswith(b"$GNGGA,") and b",4145.6" in cs.upstream[0]
        )
        col.wait(
            lambda c: (
                bool(c.decoded("/status"))
                and c.decoded("/status")[-1]["errors"].get("disconnected", 0) >= 1
            ),
            5,
            "status with the reconnect",
        )
        st = schema.from_dict(col.decoded("/status")[-1], schema.BaseStatus)
        assert st.source.startswith("ntrip://u:***@127.0.0.1") and "p@" not in st.source
    finally:
        z.close()
        ps.stop_all()
