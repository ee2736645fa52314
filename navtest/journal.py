"""The rover's local MCAP journal: every fix it published, so an outage of the network loses
nothing (a later backfill reads it back).

Layout: `<dir>/<trial>/<rover>/<trial>_<rover>_<YYYYmmddTHHMMSSZ>.mcap`, one file per run of
the process (`rotate="run"`) or per UTC hour (`rotate="hour"`). Durability: zstd chunks of at
most `chunk_size` bytes (64 KiB), and every `flush_interval_s` (1 s) the open chunk is written,
the file flushed and fsync'ed, so a power cut loses at most about that much; a file cut short
still yields every complete chunk (mcap NonSeekingReader).

MCAP convention (shared with the recorder; re-evaluation reads both the same way):
profile "", library "navtest", one channel per Zenoh key expression (topic = the exact key),
message_encoding "msgpack", schema name "navtest.<type>" with encoding "jsonschema" and data =
JSON of `navtest.schema.json_schema(cls)`; message data = the exact published payload bytes;
log_time = publish time (ns), publish_time = the message's t_pub_ns, sequence = its seq.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import IO, Any

from navtest import schema
from navtest.errors import ConfigError
from navtest.ratelog import RateLog

log = logging.getLogger("navtest.journal")

LIBRARY = "navtest"
CHUNK_SIZE = 64 * 1024


def default_journal_dir() -> Path:
    """The per-user default: $XDG_DATA_HOME/navtest/journal (~/.local/share/navtest/journal)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "navtest" / "journal"


class Journal:
    """An MCAP journal writer (see module doc). Not thread-safe: call from one thread."""

    def __init__(
        self,
        directory: str | Path,
        trial: str,
        rover: str,
        *,
        rotate: str = "run",
        chunk_size: int = CHUNK_SIZE,
        flush_interval_s: float = 1.0,
        fsync: bool = True,
    ) -> None:
        if rotate not in ("run", "hour"):
            raise ConfigError(f"journal rotation {rotate!r}: expected run | hour")
        self.dir = Path(directory) / trial / rover
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ConfigError(
                f"--journal {directory}: cannot create {self.dir}: {e.strerror}"
            ) from e
        self.trial = trial
        self.rover = rover
        self.rotate = rotate
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.fsync = fsync
        self.path: Path | None = None
        self.files: list[Path] = []
        self.messages = 0
        self.errors = 0
        self._error_log = RateLog(log, 5.0)
        self._writer: Any = None
        self._stream: IO[bytes] | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._hour: int | None = None
        self._last_flush = time.monotonic()
        self._dirty = False

    def _open(self, t_ns: int) -> None:
        from mcap.writer import CompressionType, Writer

        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(t_ns / 1e9))
        path = self.dir / f"{self.trial}_{self.rover}_{stamp}.mcap"
        k = 1
        while path.exists():
            path = self.dir / f"{self.trial}_{self.rover}_{stamp}_{k}.mcap"
            k += 1
        self._stream = open(path, "wb")  # noqa: SIM115 - closed in _close()
        self._writer = Writer(
            self._stream, chunk_size=self.chunk_size, compression=CompressionType.ZSTD
        )
        self._writer.start(profile="", library=LIBRARY)
        self._schemas.clear()
        self._channels.clear()
        self.path = path
        self.files.append(path)
        self._hour = int(t_ns // 3_600_000_000_000)
        log.info("journal: writing %s", path)

    def _channel(self, topic: str, cls: type[schema.Message]) -> int:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        name = f"navtest.{cls.TYPE}"
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(
                name=name,
                encoding="jsonschema",
                data=json.dumps(schema.json_schema(cls)).encode(),
            )
            self._schemas[name] = sid
        ch = self._writer.register_channel(
            topic=topic, message_encoding="msgpack", schema_id=sid, metadata={}
        )
        self._channels[topic] = ch
        return int(ch)

    def write(
        self,
        topic: str,
        cls: type[schema.Message],
        payload: bytes,
        *,
        log_time_ns: int,
        publish_time_ns: int,
        sequence: int = 0,
    ) -> None:
        """Append one published message (payload bytes exactly as published)."""
        try:
            if self._writer is None or (
                self.rotate == "hour" and log_time_ns // 3_600_000_000_000 != self._hour
            ):
                self._close()
                self._open(log_time_ns)
            ch = self._channel(topic, cls)
            self._writer.add_message(
                channel_id=ch,
                log_time=log_time_ns,
                data=payload,
                publish_time=publish_time_ns,
                sequence=sequence & 0xFFFFFFFF,
            )
            self.messages += 1
            self._dirty = True
        except OSError as e:
            # a full disk must not stop the rover publishing: count, log at most every 5 s
            self.errors += 1
            self._error_log.hit(
                "write", logging.ERROR, "journal %s: write failed: %s", self.path, e
            )
        self.maybe_flush()

    def maybe_flush(self, now: float | None = None) -> None:
        """Flush (chunk + fsync) when flush_interval_s has passed since the last flush."""
        now = time.monotonic() if now is None else now
        if self._dirty and now - self._last_flush >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Write the open chunk, flush and fsync the file."""
        self._last_flush = time.monotonic()
        if self._writer is None or not self._dirty:
            return
        try:
            self._writer.flush()
            if self.fsync and self._stream is not None:
                os.fsync(self._stream.fileno())
            self._dirty = False
        except OSError as e:
            self.errors += 1
            self._error_log.hit(
                "flush", logging.ERROR, "journal %s: flush failed: %s", self.path, e
            )

    def _close(self) -> None:
        if self._writer is not None:
            try:
                self._writer.finish()
                if self._stream is not None:
                    self._stream.flush()
                    if self.fsync:
                        os.fsync(self._stream.fileno())
                    self._stream.close()
            except OSError as e:
                self.errors += 1
                log.error("journal %s: close failed: %s", self.path, e)
            self._writer = None
            self._stream = None

    def close(self) -> None:
        """Finish the file (summary, footer) and close it."""
        self._close()
