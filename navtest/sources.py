"""Byte sources shared by the base station and the rover agent: one `read()` / `write()`
interface (`ByteSource`) over serial ports (pyserial), TCP clients and file replay (recorded
pace or `rate` x); the NTRIP client (v2 with v1 fallback) is the same kind of source, in
navtest.ntrip.

Every source reconnects by itself with exponential back-off: `read()` never raises for an I/O
problem; it counts the problem in `errors` (reason -> count), keeps a one-line description in
`detail` (and in `last_error`, which stays after the link is back), logs it (once per reason
every FAULT_LOG_S while the link stays down), sets `state` to "reconnecting" and returns ``b""``
until the link is back (`reconnects` counts the returns). `state` is one of: starting, connected, reconnecting, eof (file replay done),
stopped (closed). `write()` sends bytes to the device (corrections to a receiver); while the link
is down the bytes are dropped and counted under "write_dropped" (corrections are superseded by
the next epoch, so queueing stale ones would only hurt).

Protocol parsing stays out of this module (parse bytes apart from reading streams): it holds
the base class with its back-off and counters, and the serial, TCP and file links.
"""

from __future__ import annotations

import contextlib
import logging
import math
import random
import socket
import threading
import time
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from navtest.errors import ConfigError, SourceError
from navtest.ratelog import RateLog

log = logging.getLogger("navtest.sources")

#: bytes returned per read at most
READ_SIZE = 65536
#: while a link stays down, its failures are logged once per reason this often (s)
FAULT_LOG_S = 30.0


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
        #: the latest failure, kept after the link is back (`detail` says the current state)
        self.last_error = ""
        self.backoff = backoff or Backoff()
        self._fault_log = RateLog(log, FAULT_LOG_S, name)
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
    def reconnects(self) -> int:
        """Times the link came back after the first connection."""
        return max(0, self.connects - 1)

    @property
    def eof(self) -> bool:
        """True when a finite source (a file) has delivered everything."""
        return self.state == "eof"

    def _fail(self, reason: str, message: str) -> None:
        """Count a failure, drop the link, schedule the next attempt."""
        self.errors[reason] += 1
        delay = 0.0 if self._retry_now else self.backoff.next_delay_s()
        self._retry_now = False
        self.last_error = message
        self.detail = f"{message}; retrying in {delay:.1f} s"
        # a device unplugged for an hour is retried every few seconds: one line per reason
        # every FAULT_LOG_S while the link stays down
        self._fault_log.hit(reason, logging.WARNING, "%s", self.detail)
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
        self._fault_log = RateLog(log, FAULT_LOG_S, self.name)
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
    """A serial port (or a pty) through pyserial, 8N1 at `baud`. A device that goes away (USB
    unplugged, EIO) is reopened by its path, which a udev symlink such as /dev/serial/by-id/...
    keeps across plugging; retries back off only to `RETRY_MAX_S` (opening a local device
    costs nothing, and a receiver plugged back should be read at once)."""

    kind = "serial"
    RETRY_MAX_S = 2.0

    def __init__(self, device: str, baud: int = 115200, backoff: Backoff | None = None) -> None:
        super().__init__(f"serial:{device}@{baud}", backoff or Backoff(max_s=self.RETRY_MAX_S))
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
