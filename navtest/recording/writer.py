"""Writing MCAP recordings in the navtest convention (see `navtest.recording.convention`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO, Any

from navtest import schema
from navtest.errors import NavtestError
from navtest.recording.convention import (
    DEFAULT_CHUNK_SIZE,
    LIBRARY,
    LOCATION_FIX_JSON_SCHEMA,
    LOCATION_FIX_SCHEMA_NAME,
    MESSAGE_ENCODING,
    PROFILE,
    SCHEMA_ENCODING,
    location_fix_json,
    location_fix_topic,
    schema_name,
)


class RecordingWriter:
    """Writes one MCAP file in the navtest convention (chunked, zstd or lz4).

    `write()` takes the exact payload bytes received on a key; the schema is chosen from the
    payload's message type. `flush()` closes the chunk in progress and hands it to the OS, so
    a `kill -9` afterwards loses nothing; call it on a timer (the recorder does, every second).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        compression: str = "zstd",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": None}
        if compression not in comp:
            raise NavtestError(f"compression {compression!r}: expected zstd | lz4 | none")
        self.path = Path(path)
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        except OSError as e:
            raise NavtestError(f"{self.path}: cannot create recording: {e.strerror or e}") from e
        ctype = comp[compression]
        self._w: Any = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=ctype if ctype is not None else CompressionType.NONE,
        )
        self._w.start(profile=PROFILE, library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self.messages = 0
        self._unflushed = 0
        self._closed = False

    def _schema_id(self, msg_type: str | None) -> int:
        if msg_type is None:
            return 0
        sid = self._schemas.get(msg_type)
        if sid is None:
            if msg_type == LOCATION_FIX_SCHEMA_NAME:
                data = json.dumps(LOCATION_FIX_JSON_SCHEMA).encode()
                name = LOCATION_FIX_SCHEMA_NAME
            else:
                cls = schema.message_types().get(msg_type)
                if cls is None:
                    return 0
                data = json.dumps(schema.json_schema(cls)).encode()
                name = schema_name(msg_type)
            sid = self._w.register_schema(name=name, encoding=SCHEMA_ENCODING, data=data)
            self._schemas[msg_type] = sid
        return sid

    def channel_id(self, topic: str, msg_type: str | None, encoding: str = MESSAGE_ENCODING) -> int:
        """The channel for (topic, message type), registered on first use."""
        key = (topic, msg_type or "")
        cid = self._channels.get(key)
        if cid is None:
            cid = self._w.register_channel(
                topic=topic,
                message_encoding=encoding,
                schema_id=self._schema_id(msg_type),
                metadata={},
            )
            self._channels[key] = cid
        return cid

    def write(
        self,
        topic: str,
        payload: bytes,
        *,
        msg_type: str | None,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Append one message (payload bytes unchanged)."""
        cid = self.channel_id(topic, msg_type)
        self._w.add_message(
            channel_id=cid,
            log_time=log_time_ns,
            data=payload,
            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
            sequence=0 if sequence is None else sequence % (1 << 32),
        )
        self.messages += 1
        self._unflushed += 1

    def write_location_fix(self, trial: str, fix: dict[str, Any], log_time_ns: int) -> None:
        """Append a fix as a Foxglove LocationFix on the rover's map channel."""
        rover = fix.get("rover")
        if not isinstance(rover, str):
            return
        data = location_fix_json(fix, rover)
        if data is None:
            return
        cid = self.channel_id(location_fix_topic(trial, rover), LOCATION_FIX_SCHEMA_NAME, "json")
        t = fix.get("t_gnss_ns")
        self._w.add_message(
            channel_id=cid,
            log_time=log_time_ns,
            data=data,
            publish_time=t if isinstance(t, int) and t >= 0 else log_time_ns,
            sequence=int(fix.get("seq") or 0) % (1 << 32),
        )
        self.messages += 1
        self._unflushed += 1

    @property
    def bytes_written(self) -> int:
        """Bytes on disk so far (chunks handed to the OS)."""
        return self._file.tell()

    def flush(self) -> None:
        """Close the chunk in progress and write it out (no-op when nothing is pending)."""
        if self._unflushed and not self._closed:
            self._w.flush()
            self._unflushed = 0

    def close(self) -> None:
        """Finish the file (summary, footer) and close it."""
        if self._closed:
            return
        self._closed = True
        try:
            self._w.finish()
        finally:
            self._file.close()
