"""Byte sources shared by the base station and the rover agent: one `read()` / `write()`
interface over serial ports (pyserial), TCP clients, NTRIP casters (v2 with v1 fallback) and
file replay (recorded pace or `rate` x).

Every source reconnects by itself with exponential back-off: `read()` never raises for an I/O
problem; it counts the problem in `errors` (reason -> count), keeps a one-line description in
`detail`, logs it once per attempt, sets `state` to "reconnecting" and returns ``b""`` until the
link is back. `state` is one of: starting, connected, reconnecting, eof (file replay done),
stopped (closed). `write()` sends bytes to the device (corrections to a receiver); while the link
is down the bytes are dropped and counted under "write_dropped" (corrections are superseded by
the next epoch, so queueing stale ones would only hurt).

Protocol parsing stays out of this module (parse bytes apart from reading streams); the only
protocol knowledge here is what a link needs: NTRIP's HTTP handshake and chunked transfer
encoding, and an NMEA GGA sentence for the position report a caster may ask for.
"""

from __future__ import annotations

import base64
import contextlib
import logging
import math
import random
import socket
import threading
import time
import urllib.parse
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from navtest.errors import ConfigError, SourceError
from navtest.fixes import FixArray
from navtest.logio.nmea import nmea_epochs, xor_checksum

log = logging.getLogger("navtest.sources")

#: bytes returned per read at most
READ_SIZE = 65536


# ----------------------------------------------------------------------------- back-off


@dataclass
class Backoff:
    """Exponential back-off with jitter: delays initial_s, 2x, 4x ... capped at max_s."""

    initial_s: float = 0.5
    max_s: float = 30.0
    factor: float = 2.0
    jitter: float = 0.2
    _next_s: float = 0.0

    def reset(self) -> None:
        """After a success: the next failure waits `initial_s` again."""
        self._next_s = 0.0

    def next_delay_s(self) -> float:
        """The delay (s) before the next attempt; grows with each call until reset()."""
        self._next_s = (
            self.initial_s if self._next_s <= 0 else min(self.max_s, self._next_s * self.factor)
        )
        return self._next_s * (1.0 + self.jitter * (2.0 * random.random() - 1.0))


# ----------------------------------------------------------------------------- base class


class Disconnected(Exception):
    """Raised by a source's raw I/O when the link is gone (the base class reconnects)."""


def recv_some(s: socket.socket, timeout_s: float, peer: str) -> bytes:
    """Up to READ_SIZE bytes from socket `s`, b"" when none come within timeout_s; raises
    Disconnected (naming `peer`) when the connection is lost or closed."""
    s.settimeout(timeout_s)
    try:
        data = s.recv(READ_SIZE)
    except TimeoutError:
        return b""
    except OSError as e:
        raise Disconnected(f"connection to {peer} lost: {e}") from e
    if not data:
        raise Disconnected(f"{peer} closed the connection")
    return data


class ByteSource(ABC):
    """A reconnecting byte stream. Subclasses implement `_connect`, `_read_raw`, `_write_raw`
    and `_disconnect`; this class adds back-off, counters, state and thread safety between
    one reading thread and any number of writing threads."""

    kind: str = "source"

    def __init__(self, name: str, backoff: Backoff | None = None) -> None:
        self.name = name
        self.state = "starting"
        self.errors: Counter[str] = Counter()
        self.detail = ""
        self.bytes_in = 0
        self.bytes_out = 0
        self.connects = 0
        self.backoff = backoff or Backoff()
        self._lock = threading.RLock()
        self._connected = False
        self._next_attempt = 0.0
        self._closed = False
        #: set by a subclass that knows the next attempt should go at once (NTRIP v1 fallback)
        self._retry_now = False

    # -- what subclasses implement
    @abstractmethod
    def _connect(self) -> None:
        """Open the link; raise SourceError/OSError on failure."""

    @abstractmethod
    def _read_raw(self, timeout_s: float) -> bytes:
        """Up to READ_SIZE bytes, b"" after `timeout_s` with nothing; raise Disconnected."""

    def _write_raw(self, data: bytes) -> int:
        """Send bytes to the device; raise Disconnected (default: not writable)."""
        raise SourceError(f"{self.name}: this source cannot be written to")

    @abstractmethod
    def _disconnect(self) -> None:
        """Close the link (must not raise)."""

    # -- the interface
    @property
    def connected(self) -> bool:
        """True while the link is up."""
        return self._connected

    @property
    def eof(self) -> bool:
        """True when a finite source (a file) has delivered everything."""
        return self.state == "eof"

    def _fail(self, reason: str, message: str) -> None:
        """Count a failure, drop the link, schedule the next attempt."""
        self.errors[reason] += 1
        delay = 0.0 if self._retry_now else self.backoff.next_delay_s()
        self._retry_now = False
        self.detail = f"{message}; retrying in {delay:.1f} s"
        log.warning("%s: %s", self.name, self.detail)
        with self._lock:
            self._connected = False
            with contextlib.suppress(Exception):
                self._disconnect()
        self._next_attempt = time.monotonic() + delay
        if not self._closed:
            self.state = "reconnecting"

    def _ensure(self) -> bool:
        if self._connected:
            return True
        if self._closed or time.monotonic() < self._next_attempt:
            return False
        try:
            with self._lock:
                self._connect()
                self._connected = True
        except SourceError as e:
            self._fail(getattr(e, "reason", "connect_failed"), str(e))
            return False
        except OSError as e:
            self._fail("connect_failed", f"cannot connect: {e.strerror or e}")
            return False
        self.connects += 1
        self.backoff.reset()
        self.state = "connected"
        self.detail = ""
        log.info("%s: connected", self.name)
        return True

    def read(self, timeout_s: float = 0.2) -> bytes:
        """The next bytes (at most READ_SIZE); b"" when none came within `timeout_s` or the link
        is down (it is re-established with back-off; see `state`, `errors`, `detail`)."""
        if self._closed:
            time.sleep(timeout_s)
            return b""
        if not self._ensure():
            wait = min(timeout_s, max(0.0, self._next_attempt - time.monotonic()))
            time.sleep(wait if wait > 0 else min(timeout_s, 0.05))
            return b""
        try:
            data = self._read_raw(timeout_s)
        except Disconnected as e:
            self._fail("disconnected", str(e) or "link lost")
            return b""
        except SourceError as e:
            self._fail(getattr(e, "reason", "source_error"), str(e))
            return b""
        except OSError as e:
            self._fail("read_failed", f"read failed: {e.strerror or e}")
            return b""
        self.bytes_in += len(data)
        return data

    def write(self, data: bytes) -> int:
        """Send bytes to the device; returns bytes written (0 when the link is down: counted
        as "write_dropped")."""
        if not self._connected:
            self.errors["write_dropped"] += 1
            return 0
        try:
            n = self._write_raw(data)
        except Disconnected as e:
            self._fail("disconnected", str(e) or "link lost while writing")
            return 0
        except OSError as e:
            self._fail("write_failed", f"write failed: {e.strerror or e}")
            return 0
        self.bytes_out += n
        return n

    def close(self) -> None:
        """Close for good (state "stopped")."""
        self._closed = True
        with self._lock:
            self._connected = False
            with contextlib.suppress(Exception):
                self._disconnect()
        self.state = "stopped"


# ----------------------------------------------------------------------------- serial


class SerialSource(ByteSource):
    """A serial port (or a pty) through pyserial, 8N1 at `baud`."""

    kind = "serial"

    def __init__(self, device: str, baud: int = 115200, backoff: Backoff | None = None) -> None:
        super().__init__(f"serial:{device}@{baud}", backoff)
        if baud <= 0:
            raise ConfigError(f"--baud {baud}: expected a positive baud rate such as 115200")
        self.device = device
        self.baud = baud
        self._ser: Any = None

    def _connect(self) -> None:
        import serial

        try:
            self._ser = serial.Serial(self.device, self.baud, timeout=0.1, write_timeout=1.0)
        except (serial.SerialException, ValueError) as e:
            raise SourceError(f"cannot open serial port {self.device}: {e}") from e

    def _read_raw(self, timeout_s: float) -> bytes:
        import serial

        ser = self._ser
        try:
            ser.timeout = timeout_s
            first = ser.read(1)
            if not first:
                return b""
            n = ser.in_waiting
            return bytes(first + (ser.read(min(n, READ_SIZE - 1)) if n else b""))
        except (serial.SerialException, OSError, TypeError, AttributeError) as e:
            # pyserial raises SerialException on EIO (device unplugged, pty master closed)
            raise Disconnected(f"serial port {self.device}: {e}") from e

    def _write_raw(self, data: bytes) -> int:
        import serial

        try:
            return int(self._ser.write(data) or 0)
        except serial.SerialTimeoutException:
            self.errors["write_timeout"] += 1
            return 0
        except (serial.SerialException, OSError, AttributeError) as e:
            raise Disconnected(f"serial port {self.device}: {e}") from e

    def _disconnect(self) -> None:
        if self._ser is not None:
            with contextlib.suppress(Exception):
                self._ser.close()
            self._ser = None


# ----------------------------------------------------------------------------- TCP


def parse_host_port(arg: str, what: str = "--tcp") -> tuple[str, int]:
    """(host, port) of "HOST:PORT" (IPv6 as "[::1]:PORT"); raises ConfigError otherwise."""
    host, sep, port_s = arg.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port_s.isdigit() or not 0 < int(port_s) < 65536:
        raise ConfigError(f"{what} {arg!r}: expected HOST:PORT such as 192.168.1.10:5000")
    return host, int(port_s)


class TcpSource(ByteSource):
    """A TCP client (a receiver's TCP server port, ser2net, a str2str output...)."""

    kind = "tcp"

    def __init__(
        self, host: str, port: int, backoff: Backoff | None = None, connect_timeout_s: float = 5.0
    ) -> None:
        super().__init__(f"tcp:{host}:{port}", backoff)
        self.host = host
        self.port = port
        self.connect_timeout_s = connect_timeout_s
        self._sock: socket.socket | None = None

    def _connect(self) -> None:
        s = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = s

    def _read_raw(self, timeout_s: float) -> bytes:
        s = self._sock
        if s is None:
            raise Disconnected("not connected")
        return recv_some(s, timeout_s, f"{self.host}:{self.port}")

    def _write_raw(self, data: bytes) -> int:
        s = self._sock
        if s is None:
            raise Disconnected("not connected")
        try:
            s.sendall(data)
        except OSError as e:
            raise Disconnected(f"connection to {self.host}:{self.port} lost: {e}") from e
        return len(data)

    def _disconnect(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None


# ----------------------------------------------------------------------------- file replay

#: a schedule: (byte offset where an epoch starts, its time in seconds), offsets increasing
Schedule = list[tuple[int, float]]


def strip_comment_header(data: bytes) -> tuple[bytes, int]:
    """Drop leading lines starting with '#' (gpsd capture headers); returns (rest, bytes cut)."""
    pos = 0
    while pos < len(data) and data[pos : pos + 1] == b"#":
        nl = data.find(b"\n", pos)
        if nl < 0:
            return b"", len(data)
        pos = nl + 1
    return data[pos:], pos


class FileSource(ByteSource):
    """Replays a capture file.

    Pace: with a `schedule` (epoch start offsets and their recorded times, computed by the
    caller from the protocol, e.g. RTCM MSM epoch times or NMEA UTC times) each epoch's bytes
    are released at its recorded time divided by `rate`; gaps longer than `max_gap_s` in the
    recording are shortened to it. Without a schedule the bytes flow at `bytes_per_s` x rate.
    `rate` = 0 replays as fast as the reader takes it. Leading '#' comment lines (gpsd capture
    headers) are skipped. `loop` starts again at the end; otherwise `state` becomes "eof".
    Writes (corrections meant for a receiver) are accepted and discarded.
    """

    kind = "file"

    def __init__(
        self,
        path: str | Path,
        *,
        rate: float = 1.0,
        schedule: Callable[[bytes], Schedule] | None = None,
        bytes_per_s: float = 11520.0,
        max_gap_s: float = 5.0,
        loop: bool = False,
        strip_header: bool = True,
    ) -> None:
        super().__init__(f"file:{path}")
        if not math.isfinite(rate) or rate < 0:
            raise ConfigError(f"--rate {rate}: expected a number >= 0 (0 = as fast as possible)")
        self.path = Path(path)
        self.rate = rate
        self.loop = loop
        self.max_gap_s = max_gap_s
        self.bytes_per_s = bytes_per_s
        self._schedule_fn = schedule
        self._strip = strip_header
        self._data = b""
        self._times: list[tuple[int, float]] = []
        self._pos = 0
        self._k = 0
        self._t0 = 0.0
        self.header_bytes = 0
        if not self.path.is_file():
            raise ConfigError(f"--file {self.path}: no such file")

    def _connect(self) -> None:
        try:
            raw = self.path.read_bytes()
        except OSError as e:
            raise SourceError(f"cannot read {self.path}: {e.strerror or e}") from e
        self._data, self.header_bytes = strip_comment_header(raw) if self._strip else (raw, 0)
        sched = self._schedule_fn(self._data) if self._schedule_fn else []
        # wall-clock offsets (s from replay start) of each epoch start, gaps capped
        times: list[tuple[int, float]] = []
        prev_t: float | None = None
        acc = 0.0
        for off, t in sched:
            if prev_t is not None:
                dt = t - prev_t
                acc += min(max(dt, 0.0), self.max_gap_s)
            prev_t = t
            times.append((off, acc))
        self._times = times
        self._pos = 0
        self._k = 0
        self._t0 = time.monotonic()

    def _release_until(self, now: float) -> int:
        """Byte offset up to which the data may be released at monotonic time `now`."""
        n = len(self._data)
        if self.rate == 0:
            return n
        elapsed = (now - self._t0) * self.rate
        if self._times:
            while self._k < len(self._times) and self._times[self._k][1] <= elapsed:
                self._k += 1
            return self._times[self._k][0] if self._k < len(self._times) else n
        return min(n, int(elapsed * self.bytes_per_s))

    def _next_release_s(self) -> float:
        """Seconds until more bytes may be released."""
        if self.rate == 0:
            return 0.0
        if self._times and self._k < len(self._times):
            return max(0.0, self._times[self._k][1] / self.rate - (time.monotonic() - self._t0))
        return 0.05

    def _read_raw(self, timeout_s: float) -> bytes:
        n = len(self._data)
        if self._pos >= n:
            if self.loop and n:
                self._connect()
            else:
                self.state = "eof"
                time.sleep(timeout_s)
                return b""
        end = self._release_until(time.monotonic())
        if end <= self._pos:
            time.sleep(min(timeout_s, self._next_release_s()))
            end = self._release_until(time.monotonic())
            if end <= self._pos:
                return b""
        end = min(end, self._pos + READ_SIZE)
        chunk = self._data[self._pos : end]
        self._pos = end
        return chunk

    def _write_raw(self, data: bytes) -> int:
        return len(data)

    def _disconnect(self) -> None:
        pass


# ----------------------------------------------------------------------------- NMEA GGA


def nmea_checksum(body: str) -> str:
    """The two hex digits of an NMEA checksum over `body` (between '$' and '*')."""
    return f"{xor_checksum(body.encode('ascii')):02X}"


def gga_sentence(
    t_utc_s: float,
    lat_deg: float,
    lon_deg: float,
    h_m: float,
    *,
    quality: int = 1,
    sats: int = 12,
    hdop: float = 0.9,
    geoid_sep_m: float = 0.0,
    corr_age_s: float | None = None,
    station_id: int | None = None,
    talker: str = "GN",
) -> bytes:
    """One GGA sentence (navtest.logio.nmea.nmea_epochs, the one NMEA writer). `h_m` is the
    ellipsoidal height; it is written as altitude above the geoid (h - geoid_sep_m) plus the
    separation, as receivers do, so h = alt + sep."""
    fix = FixArray.from_columns(
        t_ns=[round(t_utc_s * 1e9)],
        lat_deg=[lat_deg],
        lon_deg=[lon_deg],
        h_m=[h_m],
        quality=[quality],
        sats=[sats],
        hdop=[hdop],
        corr_age_s=[math.nan if corr_age_s is None else corr_age_s],
    )
    return nmea_epochs(
        fix, sentences=("GGA",), talker=talker, geoid_sep_m=geoid_sep_m, station_id=station_id
    )


# ----------------------------------------------------------------------------- NTRIP


class ChunkedDecoder:
    """Incremental decoder of HTTP/1.1 chunked transfer encoding (NTRIP v2 data)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._left = 0  # data bytes left in the current chunk
        self._need_crlf = False
        self.done = False

    def feed(self, data: bytes) -> bytes:
        """The payload bytes contained in `data`; raises SourceError on a malformed size line."""
        self._buf += data
        out = bytearray()
        buf = self._buf
        while buf and not self.done:
            if self._left:
                take = min(self._left, len(buf))
                out += buf[:take]
                del buf[:take]
                self._left -= take
                if self._left == 0:
                    self._need_crlf = True
                continue
            if self._need_crlf:
                if len(buf) < 2:
                    break
                if buf[:2] != b"\r\n":
                    raise SourceError(
                        f"NTRIP v2 chunk not followed by CRLF (got {bytes(buf[:2])!r})"
                    )
                del buf[:2]
                self._need_crlf = False
                continue
            nl = buf.find(b"\r\n")
            if nl < 0:
                if len(buf) > 64:
                    raise SourceError(f"NTRIP v2 chunk size line too long: {bytes(buf[:20])!r}...")
                break
            line = bytes(buf[:nl]).split(b";")[0].strip()
            del buf[: nl + 2]
            try:
                size = int(line, 16)
            except ValueError:
                raise SourceError(f"NTRIP v2 bad chunk size line {line[:20]!r}") from None
            if size == 0:
                self.done = True
                break
            self._left = size
        return bytes(out)


def redact_url(url: str) -> str:
    """`url` with the password of its user-info (`user:PASSWORD@`) replaced by ***, for
    messages; works on malformed URLs too (no scheme, bad port, '/' or '@' in the password)."""
    start = url.find("://")
    start = 0 if start < 0 else start + 3
    # the last '@' anywhere: an unencoded '/' or '@' in a password must not leak its tail
    at = url.rfind("@", start)
    colon = url.find(":", start, at)
    if at < 0 or colon < 0:
        return url
    return url[: colon + 1] + "***" + url[at:]


@dataclass(frozen=True)
class NtripUrl:
    """A parsed `http://user:pass@caster:2101/MOUNT`."""

    host: str
    port: int
    mount: str
    user: str
    password: str = field(repr=False)  # kept out of repr(): logs and error messages

    @staticmethod
    def parse(url: str) -> NtripUrl:
        """Parse and check; raises ConfigError naming what is wrong."""
        try:
            u = urllib.parse.urlsplit(url)
        except ValueError as e:  # e.g. an unclosed IPv6 bracket
            raise ConfigError(f"--ntrip {redact_url(url)!r}: not a URL ({e})") from None
        url = redact_url(url)  # the messages below must not carry the password
        if u.scheme not in ("http", "ntrip"):
            raise ConfigError(
                f"--ntrip {url!r}: expected http://user:pass@caster:2101/MOUNT (scheme http)"
            )
        if not u.hostname:
            raise ConfigError(f"--ntrip {url!r}: no caster host")
        mount = urllib.parse.unquote(u.path.lstrip("/"))
        if not mount:
            raise ConfigError(f"--ntrip {url!r}: no mountpoint (expected .../MOUNT)")
        try:
            port = u.port or 2101
        except ValueError:
            raise ConfigError(f"--ntrip {url!r}: bad port") from None
        return NtripUrl(
            u.hostname,
            port,
            mount,
            urllib.parse.unquote(u.username or ""),
            urllib.parse.unquote(u.password or ""),
        )

    def redacted(self) -> str:
        """The URL with the password hidden (for logs and status)."""
        who = f"{self.user}:***@" if self.user else ""
        return f"ntrip://{who}{self.host}:{self.port}/{self.mount}"


class NtripError(SourceError):
    """A caster refused us; `reason` is the counter key."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class NtripSource(ByteSource):
    """An NTRIP client: tries NTRIP v2 (HTTP/1.1, chunked) first and falls back to v1 (ICY) when
    the caster does not speak v2; remembers what worked.

    GGA upstream (`gga` mode): "always" sends a GGA on connect (v2 also in the Ntrip-GGA header)
    and every `gga_interval_s`; "auto" sends it when the caster sends no data within
    `gga_wait_s` of accepting us (a VRS / nearest-base caster waits for our position) and then
    every `gga_interval_s`; "never" sends none. `gga_provider()` returns the sentence (or None).
    A 401 is counted as "ntrip_unauthorized" and retried with the back-off (credentials may be
    fixed on the caster side); a missing mountpoint as "ntrip_no_mount".
    """

    kind = "ntrip"

    def __init__(
        self,
        url: str,
        *,
        gga_provider: Callable[[], bytes | None] | None = None,
        gga: str = "auto",
        gga_interval_s: float = 10.0,
        gga_wait_s: float = 3.0,
        backoff: Backoff | None = None,
        timeout_s: float = 10.0,
        user_agent: str = "NTRIP navtest/0.1",
    ) -> None:
        self.url = NtripUrl.parse(url)
        super().__init__(self.url.redacted(), backoff)
        if gga not in ("auto", "always", "never"):
            raise ConfigError(f"--ntrip-gga {gga!r}: expected auto | always | never")
        self.gga_mode = gga
        self.gga_provider = gga_provider
        self.gga_interval_s = gga_interval_s
        self.gga_wait_s = gga_wait_s
        self.timeout_s = timeout_s
        self.user_agent = user_agent
        self.version = 2  # next attempt's protocol version
        self.version_used: int | None = None
        self.gga_sent = 0
        self._sock: socket.socket | None = None
        self._chunked: ChunkedDecoder | None = None
        self._pending = b""
        self._connected_at = 0.0
        self._got_data = False
        self._gga_active = False
        self._last_gga = 0.0

    def _request(self, version: int) -> bytes:
        u = self.url
        lines = []
        if version == 2:
            lines.append(f"GET /{urllib.parse.quote(u.mount)} HTTP/1.1")
            lines.append(f"Host: {u.host}:{u.port}")
            lines.append("Ntrip-Version: Ntrip/2.0")
        else:
            lines.append(f"GET /{urllib.parse.quote(u.mount)} HTTP/1.0")
        lines.append(f"User-Agent: {self.user_agent}")
        if u.user or u.password:
            tok = base64.b64encode(f"{u.user}:{u.password}".encode()).decode("ascii")
            lines.append(f"Authorization: Basic {tok}")
        if version == 2 and self.gga_mode == "always":
            gga = self._gga()
            if gga:
                lines.append("Ntrip-GGA: " + gga.decode("ascii").strip())
        lines.append("Connection: close")
        return ("\r\n".join(lines) + "\r\n\r\n").encode("ascii")

    def _gga(self) -> bytes | None:
        if self.gga_provider is None:
            return None
        try:
            return self.gga_provider()
        except Exception as e:  # a position provider must never break the link
            self.errors["gga_failed"] += 1
            self.detail = f"cannot build GGA: {e}"
            return None

    def _read_header(self, s: socket.socket) -> tuple[bytes, bytes]:
        """(status+headers, bytes after them) from the caster."""
        buf = b""
        deadline = time.monotonic() + self.timeout_s
        while True:
            if b"\r\n\r\n" in buf:
                head, _, rest = buf.partition(b"\r\n\r\n")
                return head, rest
            if buf.startswith(b"ICY 200 OK\r\n") and len(buf) >= 12:
                # v1 casters may send only the status line and then data
                return buf[:10], buf[12:]
            left = deadline - time.monotonic()
            if left <= 0:
                raise NtripError(
                    "ntrip_timeout", f"no answer from caster within {self.timeout_s} s"
                )
            s.settimeout(left)
            try:
                more = s.recv(4096)
            except TimeoutError:
                continue
            if not more:
                raise NtripError(
                    "ntrip_closed",
                    f"caster closed the connection before answering (got {buf[:60]!r})",
                )
            buf += more
            if len(buf) > 65536:
                raise NtripError("ntrip_bad_response", "caster answer header larger than 64 KiB")

    def _connect(self) -> None:
        u = self.url
        try:
            s = socket.create_connection((u.host, u.port), timeout=self.timeout_s)
        except OSError as e:
            raise NtripError(
                "connect_failed", f"cannot connect to caster {u.host}:{u.port}: {e.strerror or e}"
            ) from e
        try:
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            version = self.version
            s.sendall(self._request(version))
            try:
                head, rest = self._read_header(s)
            except NtripError as e:
                if version == 2 and e.reason in ("ntrip_closed",):
                    # old casters hang up on HTTP/1.1 requests: try v1 at once
                    self.version = 1
                    self._retry_now = True
                raise
            status_line = head.split(b"\r\n", 1)[0].decode("latin-1", "replace").strip()
            headers = {}
            for ln in head.split(b"\r\n")[1:]:
                k, sep, v = ln.decode("latin-1", "replace").partition(":")
                if sep:
                    headers[k.strip().lower()] = v.strip()
            parts = status_line.split()
            code = parts[1] if len(parts) > 1 else ""
            if status_line.startswith("SOURCETABLE") or "sourcetable" in headers.get(
                "content-type", ""
            ):
                raise NtripError(
                    "ntrip_no_mount",
                    f"caster {u.host}:{u.port} answered with its sourcetable: mountpoint "
                    f"{u.mount!r} not available",
                )
            if code == "401":
                raise NtripError(
                    "ntrip_unauthorized",
                    f"caster {u.host}:{u.port} answered '{status_line}' for mountpoint "
                    f"{u.mount!r}: user {u.user!r} not authorised (check user:password)",
                )
            if code == "404":
                raise NtripError(
                    "ntrip_no_mount", f"caster {u.host}:{u.port}: mountpoint {u.mount!r} not found"
                )
            if status_line.startswith("ICY 200"):
                self._chunked = None
                self.version_used = 1
            elif status_line.startswith("HTTP/") and code == "200":
                te = headers.get("transfer-encoding", "").lower()
                self._chunked = ChunkedDecoder() if "chunked" in te else None
                self.version_used = 2 if headers.get("ntrip-version", "") else version
            else:
                if version == 2:
                    self.version = 1
                    self._retry_now = True
                raise NtripError(
                    "ntrip_bad_response",
                    f"caster {u.host}:{u.port} answered {status_line[:80]!r} "
                    f"(expected 'ICY 200 OK' or 'HTTP/1.1 200 OK')",
                )
        except BaseException:
            with contextlib.suppress(OSError):
                s.close()
            raise
        self._sock = s
        self._pending = self._chunked.feed(rest) if self._chunked else rest
        self._connected_at = time.monotonic()
        self._got_data = bool(self._pending)
        self._gga_active = self.gga_mode == "always"
        self._last_gga = 0.0
        if self._gga_active:
            self._send_gga()
        self.detail = f"NTRIP v{self.version_used}"

    def _send_gga(self) -> None:
        gga = self._gga()
        if gga and self._sock is not None:
            try:
                self._sock.sendall(gga)
            except OSError as e:
                raise Disconnected(f"cannot send GGA to caster: {e}") from e
            self.gga_sent += 1
        self._last_gga = time.monotonic()

    def _read_raw(self, timeout_s: float) -> bytes:
        s = self._sock
        if s is None:
            raise Disconnected("not connected")
        now = time.monotonic()
        if (
            not self._gga_active
            and self.gga_mode == "auto"
            and not self._got_data
            and now - self._connected_at >= self.gga_wait_s
        ):
            log.info("%s: no data after %.1f s, sending GGA upstream", self.name, self.gga_wait_s)
            self._gga_active = True
        if self._gga_active and now - self._last_gga >= self.gga_interval_s:
            self._send_gga()
        if self._pending:
            out, self._pending = self._pending, b""
            return out
        raw = recv_some(s, timeout_s, f"caster {self.url.host}:{self.url.port}")
        if not raw:
            return b""
        data = self._chunked.feed(raw) if self._chunked else raw
        if self._chunked is not None and self._chunked.done:
            raise Disconnected("caster ended the NTRIP v2 stream")
        if data:
            self._got_data = True
        return data

    def _write_raw(self, data: bytes) -> int:
        return 0  # casters take only GGA upstream, sent by this class itself

    def _disconnect(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None
