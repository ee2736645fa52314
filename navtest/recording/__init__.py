"""MCAP recordings and rover journals in the navtest convention.

`convention` (names, topics, the Foxglove LocationFix message), `writer` (RecordingWriter),
`reader` (the record walk: schemas, channels, every readable chunk's messages), `decode`
(fixes per rover, controls and finals for evaluation, through `navtest.schema`), `recover`
(rewriting a crashed recording as a valid, indexed file).
"""

from navtest.recording.convention import (
    DEFAULT_CHUNK_SIZE,
    LOCATION_FIX_SCHEMA_NAME,
    location_fix_json,
    location_fix_topic,
    peek_type,
    schema_name,
)
from navtest.recording.decode import ControlRecord, Recording, read_fixes, read_recording
from navtest.recording.reader import (
    MAX_CHUNK_BYTES,
    RawMessage,
    ReadLog,
    iter_messages,
    last_log_time_ns,
)
from navtest.recording.writer import RecordingWriter

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "LOCATION_FIX_SCHEMA_NAME",
    "MAX_CHUNK_BYTES",
    "ControlRecord",
    "RawMessage",
    "ReadLog",
    "Recording",
    "RecordingWriter",
    "iter_messages",
    "last_log_time_ns",
    "location_fix_json",
    "location_fix_topic",
    "peek_type",
    "read_fixes",
    "read_recording",
    "schema_name",
]
