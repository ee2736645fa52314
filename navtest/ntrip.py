"""The NTRIP client: RTCM corrections from a caster, as a reconnecting `ByteSource`.

`NtripSource(url)` speaks NTRIP v2 (HTTP/1.1, chunked transfer encoding: `ChunkedDecoder`)
first and falls back to v1 (ICY); it sends our position upstream as an NMEA GGA when the caster
asks for it (`gga_provider`, e.g. `navtest.logio.nmea_write.gga_sentence`). `NtripUrl` parses
and checks `http://user:pass@caster:2101/MOUNT`; `redact_url` hides the password of a URL for
messages; `NtripError` is a caster's refusal with its counter reason. Back-off, counters and
states are those of every source (navtest.sources).
"""

from __future__ import annotations

import base64
import contextlib
import logging
import socket
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field

from navtest.errors import ConfigError, SourceError
from navtest.sources import Backoff, ByteSource, Disconnected, recv_some

log = logging.getLogger("navtest.ntrip")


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
