"""MCAP recordings and journals: the write convention and a fast reader.

Write convention (the recorder and the rover journal follow it; see docs/live.md):
profile "", library "navtest"; one channel per Zenoh key expression (topic = the exact key);
message_encoding "msgpack"; schema name "navtest.<type>" with encoding "jsonschema" and data =
json of `navtest.schema.json_schema(cls)`; message data = the exact payload bytes as received;
log_time = receipt time (ns since the Unix epoch), publish_time = the sender's `t_pub_ns`;
sequence = the message's `seq` (mod 2**32) when it has one. The recorder adds one channel per
rover with Foxglove's `foxglove.LocationFix` JSON schema (topic `foxglove/<trial>/<rover>`), so
the recording opens on Foxglove's map.

Reader: the generic `mcap` reader costs microseconds per message, so this module parses the
MCAP records itself: top-level records in file order, chunks decompressed whole (zstd/lz4) with
their CRC checked, messages located from the records inside each chunk, and the fix payloads
of many chunks decoded at once (numpy over the canonical msgpack layout that
`navtest.schema.Message.encode` produces, with msgpack as the general fallback for any payload
that does not match it byte for byte). A truncated file (a crash, `kill -9`) yields every
complete chunk; what was cut or corrupt is counted in `Recording.errors` by reason.
"""

from __future__ import annotations

import json
import math
import mmap
import struct
import zlib
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack
import numpy as np
import numpy.typing as npt

from navtest import schema
from navtest.errors import NavtestError, SchemaError
from navtest.fixes import COLUMNS, FixArray

MAGIC = b"\x89MCAP0\r\n"
PROFILE = ""
LIBRARY = "navtest"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
LOCATION_FIX_SCHEMA_NAME = "foxglove.LocationFix"
#: small chunks: a crash loses at most the chunk in progress (also flushed on a timer)
DEFAULT_CHUNK_SIZE = 256 * 1024

# MCAP opcodes
_OP_HEADER = 0x01
_OP_FOOTER = 0x02
_OP_SCHEMA = 0x03
_OP_CHANNEL = 0x04
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07
_OP_DATA_END = 0x0F

_REC_HEAD = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc


def schema_name(msg_type: str) -> str:
    """The MCAP schema name of a navtest message type ("fix" -> "navtest.fix")."""
    return f"navtest.{msg_type}"


def location_fix_topic(trial: str, rover: str) -> str:
    """Topic of a rover's Foxglove LocationFix channel in a recording."""
    return f"foxglove/{trial}/{rover}"


#: JSON Schema of Foxglove's `foxglove.LocationFix` (fields as Foxglove documents them).
LOCATION_FIX_JSON_SCHEMA: dict[str, Any] = {
    "title": LOCATION_FIX_SCHEMA_NAME,
    "description": "A navigation satellite fix for any Global Navigation Satellite System",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
        "latitude": {"type": "number", "description": "Latitude in degrees"},
        "longitude": {"type": "number", "description": "Longitude in degrees"},
        "altitude": {"type": "number", "description": "Altitude in meters"},
        "position_covariance": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 9,
            "maxItems": 9,
            "description": "Position covariance (m^2) defined relative to a tangential plane "
            "through the reported position (ENU), row-major",
        },
        "position_covariance_type": {
            "type": "integer",
            "description": "0 unknown, 1 approximated, 2 diagonal known, 3 known",
        },
    },
}


def peek_type(d: Any) -> str | None:
    """The "type" of a decoded navtest message map, or None."""
    if isinstance(d, dict):
        t = d.get("type")
        if isinstance(t, str):
            return t
    return None


def location_fix_json(fix: dict[str, Any], frame_id: str) -> bytes | None:
    """A `foxglove.LocationFix` JSON message for a decoded fix map (None when unusable).

    Covariance: diagonal from the receiver's horizontal accuracy when given (east/north
    sigma = h_acc_m, up = 2 * h_acc_m, type 2), else approximated from HDOP (type 1, an
    assumed 1.5 m UERE), else unknown (type 0)."""
    try:
        t_ns = int(fix["t_gnss_ns"])
        lat = float(fix["lat_deg"])
        lon = float(fix["lon_deg"])
    except (KeyError, TypeError, ValueError):
        return None
    h = fix.get("h_m")
    alt = float(h) if isinstance(h, int | float) and math.isfinite(h) else 0.0
    cov = [0.0] * 9
    cov_type = 0
    h_acc = fix.get("h_acc_m")
    hdop = fix.get("hdop")
    if isinstance(h_acc, int | float) and math.isfinite(h_acc) and h_acc >= 0:
        cov[0] = cov[4] = float(h_acc) ** 2
        cov[8] = (2.0 * float(h_acc)) ** 2
        cov_type = 2
    elif isinstance(hdop, int | float) and math.isfinite(hdop) and hdop >= 0:
        sigma = 1.5 * float(hdop)
        cov[0] = cov[4] = sigma**2
        cov[8] = (2.0 * sigma) ** 2
        cov_type = 1
    msg = {
        "timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
        "frame_id": frame_id,
        "latitude": lat,
        "longitude": lon,
        "altitude": alt,
        "position_covariance": cov,
        "position_covariance_type": cov_type,
    }
    return json.dumps(msg, separators=(",", ":")).encode()


# ============================================================================ writer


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


# ============================================================================ reader


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One recorded message as stored (payload bytes unchanged)."""

    topic: str
    schema_name: str
    encoding: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


@dataclass(frozen=True, slots=True)
class ControlRecord:
    """A recorded run-control message."""

    rover: str
    action: str
    t_pub_ns: int
    log_time_ns: int
    sender: str


@dataclass
class Recording:
    """What a recording (or a rover journal) holds, decoded for evaluation.

    `fixes[rover]` are the fixes in no particular order (duplicates kept; see
    `evaluator.live_runs.dedupe_sorted` for the evaluation order), `fix_t_pub_ns[rover]` their
    publish times (same order), `controls` every control message in file order, `finals` every
    final report seen (FinalReport dicts), `errors` what could not be read, by reason."""

    fixes: dict[str, FixArray] = field(default_factory=dict)
    fix_t_pub_ns: dict[str, npt.NDArray[np.int64]] = field(default_factory=dict)
    controls: list[ControlRecord] = field(default_factory=list)
    finals: list[dict[str, Any]] = field(default_factory=list)
    topics: Counter[str] = field(default_factory=Counter)
    errors: Counter[str] = field(default_factory=Counter)
    error_examples: list[str] = field(default_factory=list)
    truncated: bool = False
    chunks: int = 0
    messages: int = 0
    paths: list[str] = field(default_factory=list)

    def error(self, reason: str, detail: str) -> None:
        """Count a problem and keep a few examples."""
        self.errors[reason] += 1
        if len(self.error_examples) < 20:
            self.error_examples.append(detail)


def _str_at(buf: bytes | memoryview, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    return bytes(buf[off : off + n]).decode("utf-8", "replace"), off + n


@dataclass
class _Channel:
    topic: str
    encoding: str
    schema_name: str


class _Scanner:
    """Walks the records of one MCAP file; keeps schemas and channels as they appear."""

    def __init__(self, path: Path, rec: Recording) -> None:
        self.path = path
        self.rec = rec
        self.schemas: dict[int, str] = {0: ""}
        self.channels: dict[int, _Channel] = {}

    def _schema(self, body: memoryview) -> None:
        (sid,) = _U16.unpack_from(body, 0)
        name, _ = _str_at(body, 2)
        self.schemas[sid] = name

    def _channel(self, body: memoryview) -> None:
        cid, sid = struct.unpack_from("<HH", body, 0)
        topic, off = _str_at(body, 4)
        enc, off = _str_at(body, off)
        self.channels[cid] = _Channel(topic, enc, self.schemas.get(sid, ""))

    def chunks(self) -> Iterator[tuple[bytes, dict[int, npt.NDArray[np.uint64]] | None]]:
        """Yield (records bytes, message index) of every readable data region: each chunk's
        decompressed records with the offsets of its messages per channel from the Message
        Index records that follow it (None when absent), and runs of unchunked records."""
        p = self.path
        try:
            f = open(p, "rb")  # noqa: SIM115 (closed below)
        except OSError as e:
            raise NavtestError(f"{p}: cannot read recording: {e.strerror or e}") from e
        with f:
            size = p.stat().st_size
            if size < len(MAGIC):
                self.rec.truncated = True
                self.rec.error("truncated", f"{p}: {size} bytes, shorter than the MCAP magic")
                return
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                buf = memoryview(mm)
                try:
                    yield from self._walk(buf, size)
                finally:
                    buf.release()

    def _walk(
        self, buf: memoryview, size: int
    ) -> Iterator[tuple[bytes, dict[int, npt.NDArray[np.uint64]] | None]]:
        p = self.path
        if bytes(buf[:8]) != MAGIC:
            raise NavtestError(
                f"{p}: not an MCAP file (starts with {bytes(buf[:8])!r}, expected {MAGIC!r})"
            )
        pos = 8
        loose_start = -1
        while True:
            if pos + 9 > size:
                if pos != size:
                    self.rec.truncated = True
                    self.rec.error("truncated", f"{p}: file ends inside a record at byte {pos}")
                elif pos == size:
                    self.rec.truncated = True
                    self.rec.error("truncated", f"{p}: no footer (file cut at byte {pos})")
                break
            op, ln = _REC_HEAD.unpack_from(buf, pos)
            end = pos + 9 + ln
            if end > size:
                self.rec.truncated = True
                self.rec.error(
                    "truncated",
                    f"{p}: record 0x{op:02x} at byte {pos} cut ({size - pos} bytes left)",
                )
                break
            body = buf[pos + 9 : end]
            if op == _OP_MESSAGE:
                if loose_start < 0:
                    loose_start = pos
                pos = end
                continue
            if loose_start >= 0:
                yield bytes(buf[loose_start:pos]), None
                loose_start = -1
            if op == _OP_SCHEMA:
                self._schema(body)
            elif op == _OP_CHANNEL:
                self._channel(body)
            elif op == _OP_CHUNK:
                region = self._decompress(body, pos)
                # the Message Index records the writer puts right after the chunk
                index: dict[int, npt.NDArray[np.uint64]] = {}
                q = end
                while q + 9 <= size:
                    op2, ln2 = _REC_HEAD.unpack_from(buf, q)
                    if op2 != _OP_MESSAGE_INDEX or q + 9 + ln2 > size or ln2 < 6:
                        break
                    (cid,) = _U16.unpack_from(buf, q + 9)
                    (blen,) = _U32.unpack_from(buf, q + 11)
                    if blen % 16 or 6 + blen > ln2:
                        break
                    pairs = np.frombuffer(buf, dtype="<u8", count=blen // 8, offset=q + 15)
                    index[cid] = pairs[1::2].copy()
                    q += 9 + ln2
                end = q
                if region is not None:
                    self.rec.chunks += 1
                    yield region, (index or None)
            elif op in (_OP_DATA_END, _OP_FOOTER):
                return
            pos = end
        if loose_start >= 0:
            yield bytes(buf[loose_start:pos]), None

    def _decompress(self, body: memoryview, pos: int) -> bytes | None:
        try:
            _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
            comp, off = _str_at(body, 28)
            (rlen,) = _U64.unpack_from(body, off)
            data = body[off + 8 : off + 8 + rlen]
            if comp == "":
                out = bytes(data)
            elif comp == "zstd":
                import zstandard

                out = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
            elif comp == "lz4":
                import lz4.frame

                out = lz4.frame.decompress(bytes(data))
            else:
                self.rec.error(
                    "unknown_compression", f"{self.path}@{pos}: chunk compression {comp!r}"
                )
                return None
        except Exception as e:  # a corrupt chunk is skipped, the rest of the file is read
            self.rec.error("bad_chunk", f"{self.path}@{pos}: chunk cannot be decompressed: {e}")
            return None
        if len(out) != usize:
            self.rec.error("bad_chunk", f"{self.path}@{pos}: chunk size {len(out)} != {usize}")
            return None
        if crc and zlib.crc32(out) != crc:
            self.rec.error("bad_crc", f"{self.path}@{pos}: chunk CRC mismatch")
            return None
        return out

    def indexed(
        self, region: bytes, index: dict[int, npt.NDArray[np.uint64]]
    ) -> dict[int, tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]] | None:
        """Message data spans per channel of a chunk, found with its Message Index (numpy,
        no per-message Python); the non-message records between them (schemas, channels)
        are parsed. None when the index does not account for the chunk exactly (then the
        caller walks the records instead)."""
        buf = np.frombuffer(region, dtype=np.uint8)
        n = len(region)
        parts = [v.astype(np.int64) for v in index.values()]
        cids = (
            np.concatenate([np.full(len(v), c, dtype=np.int64) for c, v in index.items()])
            if parts
            else np.zeros(0, dtype=np.int64)
        )
        off = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        order = np.argsort(off, kind="stable")
        off, cids = off[order], cids[order]
        if len(off):
            if int(off[0]) < 0 or int(off[-1]) + 31 > n or bool(np.any(buf[off] != _OP_MESSAGE)):
                return None
            ln = _gather_le(buf, off + 1, 8).astype(np.int64)
            ends = off + 9 + ln
            if int(ends.max()) > n or bool(np.any(ln < 22)):
                return None
            ch = _gather_le(buf, off + 9, 2).astype(np.int64)
            if not np.array_equal(ch, cids):
                return None
            g_start = np.concatenate([[0], ends])
            g_end = np.concatenate([off, [n]])
        else:
            ln = ends = off
            g_start = np.array([0])
            g_end = np.array([n])
        if bool(np.any(g_end < g_start)):
            return None
        for a, b in zip(
            g_start[g_end > g_start].tolist(), g_end[g_end > g_start].tolist(), strict=True
        ):
            for _m in self.messages(region[a:b]):
                return None  # a message the index does not list
        out: dict[int, tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]] = {}
        for c in index:
            m = cids == c
            out[c] = (off[m] + 31, ends[m])
        return out

    def messages(self, region: bytes) -> Iterator[tuple[int, int, int, int, int, int]]:
        """(channel id, sequence, log time, publish time, data offset, data end) of every
        message in a region; schemas and channels inside the region are registered."""
        pos = 0
        n = len(region)
        mv = memoryview(region)
        head = _REC_HEAD.unpack_from
        msg = _MSG_HEAD.unpack_from
        while pos + 9 <= n:
            op, ln = head(region, pos)
            end = pos + 9 + ln
            if end > n:
                self.rec.error("bad_chunk", f"{self.path}: record cut inside a chunk")
                return
            if op == _OP_MESSAGE:
                cid, seq, lt, pt = msg(region, pos + 9)
                yield cid, seq, lt, pt, pos + 31, end
            elif op == _OP_SCHEMA:
                self._schema(mv[pos + 9 : end])
            elif op == _OP_CHANNEL:
                self._channel(mv[pos + 9 : end])
            pos = end


def _expand(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(paths, str | Path):
        paths = [paths]
    out: list[Path] = []
    for p in paths:
        q = Path(p)
        if q.is_dir():
            out.extend(sorted(q.glob("*.mcap")))
        else:
            out.append(q)
    if not out:
        raise NavtestError(f"no MCAP files in {', '.join(str(p) for p in paths)}")
    return out


def iter_messages(
    paths: str | Path | Sequence[str | Path], rec: Recording | None = None
) -> Iterator[RawMessage]:
    """Every message of one or more MCAP files (file order; payload bytes unchanged).
    Problems are counted in `rec.errors` when a Recording is given."""
    rec = rec if rec is not None else Recording()
    for p in _expand(paths):
        sc = _Scanner(p, rec)
        rec.paths.append(str(p))
        for region, _index in sc.chunks():
            for cid, seq, lt, pt, a, b in sc.messages(region):
                ch = sc.channels.get(cid)
                if ch is None:
                    rec.error("unknown_channel", f"{p}: message on undeclared channel {cid}")
                    continue
                yield RawMessage(ch.topic, ch.schema_name, ch.encoding, lt, pt, seq, region[a:b])


# ---------------------------------------------------------------- bulk decoding of fixes

#: Fix fields -> FixArray columns
_FIX_TO_COL = {
    "t_gnss_ns": "t_ns",
    "lat_deg": "lat_deg",
    "lon_deg": "lon_deg",
    "h_m": "h_m",
    "quality": "quality",
    "sats": "sats",
    "hdop": "hdop",
    "h_acc_m": "h_acc_m",
    "speed_mps": "speed_mps",
    "course_deg": "course_deg",
    "corr_age_s": "corr_age_s",
    "seq": "seq",
}


class _FixSink:
    """Collects fixes per rover from decoded maps or vectorised column blocks."""

    def __init__(self, rec: Recording) -> None:
        self.rec = rec
        self.blocks: dict[str, list[dict[str, np.ndarray[Any, Any]]]] = {}

    def add_maps(self, maps: list[dict[str, Any]], where: str) -> None:
        """Validate fix maps one by one (general path); invalid ones are counted."""
        good: dict[str, list[schema.Fix]] = {}
        for d in maps:
            try:
                f = schema.from_dict(d, schema.Fix)
            except SchemaError as e:
                self.rec.error(f"fix_{e.reason}", f"{where}: {e}")
                continue
            good.setdefault(f.rover, []).append(f)
        for rover, fs in good.items():
            cols: dict[str, np.ndarray[Any, Any]] = {}
            for fname, col in _FIX_TO_COL.items():
                dt, fill = COLUMNS[col]
                vals = [getattr(f, fname) for f in fs]
                cols[col] = np.array([fill if v is None else v for v in vals], dtype=dt)
            cols["t_pub_ns"] = np.array([f.t_pub_ns for f in fs], dtype=np.int64)
            self.blocks.setdefault(rover, []).append(cols)

    def add_block(self, rover: str, cols: dict[str, np.ndarray[Any, Any]]) -> None:
        self.blocks.setdefault(rover, []).append(cols)

    def finish(self) -> None:
        for rover, blocks in self.blocks.items():
            cat = {k: np.concatenate([b[k] for b in blocks]) for k in blocks[0]}
            t_pub = cat.pop("t_pub_ns")
            self.rec.fixes[rover] = FixArray(**cat)
            self.rec.fix_t_pub_ns[rover] = t_pub


def _decode_generic(payloads: list[bytes], sink: _FixSink, where: str) -> None:
    maps: list[dict[str, Any]] = []
    for pl in payloads:
        try:
            d = msgpack.unpackb(pl, raw=False, strict_map_key=False)
        except Exception as e:
            sink.rec.error(
                "not_msgpack",
                f"{where}: fix payload of {len(pl)} bytes is not msgpack ({type(e).__name__}: {e})",
            )
            continue
        if isinstance(d, dict):
            maps.append(d)
        else:
            sink.rec.error("fix_not_a_map", f"{where}: fix payload is a {type(d).__name__}")
    sink.add_maps(maps, where)


_OTHER_DECODED = ("navtest.fix_batch", "navtest.control", "navtest.final")


def read_recording(paths: str | Path | Sequence[str | Path]) -> Recording:
    """Read a recording or journal (one file, several rotated files, or a folder of them).

    Returns a Recording: fixes per rover (from `fix` and `fix_batch` messages, validated;
    file order), controls, finals, per-topic counts and errors by reason. Never raises for
    damaged content (counted instead); raises NavtestError when a file is missing or is not
    MCAP at all."""
    rec = Recording()
    sink = _FixSink(rec)
    fast = _FastFixDecoder(sink)
    for p in _expand(paths):
        sc = _Scanner(p, rec)
        rec.paths.append(str(p))
        where = str(p)
        for region, index in sc.chunks():
            spans = sc.indexed(region, index) if index else None
            if spans is not None:
                for cid, (a_arr, b_arr) in spans.items():
                    ch = sc.channels.get(cid)
                    rec.messages += len(a_arr)
                    if ch is None:
                        rec.error(
                            "unknown_channel",
                            f"{where}: {len(a_arr)} messages on undeclared channel {cid}",
                        )
                        continue
                    rec.topics[ch.topic] += len(a_arr)
                    sname = ch.schema_name
                    if sname == "navtest.fix":
                        fast.add_arrays(region, a_arr, b_arr, where)
                    elif sname in _OTHER_DECODED or (
                        sname == "" and ch.encoding == MESSAGE_ENCODING
                    ):
                        for a, b in zip(a_arr.tolist(), b_arr.tolist(), strict=True):
                            lt = _U64.unpack_from(region, a - 16)[0]
                            _decode_other(region[a:b], lt, rec, sink, where)
                continue
            fix_spans: list[tuple[int, int]] = []
            for cid, _seq, lt, _pt, a, b in sc.messages(region):
                rec.messages += 1
                ch = sc.channels.get(cid)
                if ch is None:
                    rec.error("unknown_channel", f"{where}: message on undeclared channel {cid}")
                    continue
                rec.topics[ch.topic] += 1
                sname = ch.schema_name
                if sname == "navtest.fix":
                    fix_spans.append((a, b))
                elif sname in _OTHER_DECODED or (sname == "" and ch.encoding == MESSAGE_ENCODING):
                    _decode_other(region[a:b], lt, rec, sink, where)
            if fix_spans:
                sp = np.array(fix_spans, dtype=np.int64)
                fast.add_arrays(region, sp[:, 0], sp[:, 1], where)
        fast.flush()
    sink.finish()
    return rec


def _decode_other(
    payload: bytes, log_time_ns: int, rec: Recording, sink: _FixSink, where: str
) -> None:
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as e:
        rec.error(
            "not_msgpack",
            f"{where}: payload of {len(payload)} bytes is not msgpack ({type(e).__name__}: {e})",
        )
        return
    t = peek_type(d)
    if t == "fix":
        sink.add_maps([d], where)
    elif t == "fix_batch":
        try:
            fb = schema.from_dict(d, schema.FixBatch)
        except SchemaError as e:
            rec.error(f"fix_batch_{e.reason}", f"{where}: {e}")
            return
        sink.add_maps(list(fb.fixes), where)
    elif t == "control":
        try:
            c = schema.from_dict(d, schema.Control)
        except SchemaError as e:
            rec.error(f"control_{e.reason}", f"{where}: {e}")
            return
        rec.controls.append(ControlRecord(c.rover, c.action, c.t_pub_ns, log_time_ns, c.sender))
    elif t == "final":
        try:
            fr = schema.from_dict(d, schema.FinalReport)
        except SchemaError as e:
            rec.error(f"final_{e.reason}", f"{where}: {e}")
            return
        rec.finals.append(fr.to_dict())


def read_fixes(paths: str | Path | Sequence[str | Path]) -> dict[str, FixArray]:
    """Rover id -> its fixes from a recording or journal, in GNSS-time order with duplicate
    epochs (same rover and GNSS time, e.g. after a backfill) counted once. Every complete
    chunk of a truncated file is used."""
    rec = read_recording(paths)
    out: dict[str, FixArray] = {}
    for rover, fx in rec.fixes.items():
        order = np.argsort(fx.t_ns, kind="stable")
        s = fx.take(order)
        keep = np.ones(len(s), dtype=bool)
        keep[1:] = s.t_ns[1:] != s.t_ns[:-1]
        out[rover] = s.take(keep)
    return out


# ---------------------------------------------------------------- the vectorised fast path


class _FastFixDecoder:
    """Decodes many fix payloads at once with numpy, for payloads in the exact canonical
    layout of `schema.Fix.encode()` (msgpack map, keys in dataclass order, every key present).
    Each payload's key bytes and value type bytes are checked; any payload that deviates in
    any way goes through msgpack + full schema validation instead, so the result is the same
    as the general path, only faster. Batches regions to amortise numpy call overhead."""

    BATCH_BYTES = 32 << 20

    def __init__(self, sink: _FixSink) -> None:
        self.sink = sink
        self.regions: list[bytes] = []
        self.starts: list[npt.NDArray[np.int64]] = []
        self.ends: list[npt.NDArray[np.int64]] = []
        self.size = 0
        self.where = ""

    def add_arrays(
        self,
        region: bytes,
        start: npt.NDArray[np.int64],
        end: npt.NDArray[np.int64],
        where: str,
    ) -> None:
        """Queue the fix payloads at region[start[i]:end[i]]."""
        base = self.size
        self.regions.append(region)
        self.starts.append(start + base)
        self.ends.append(end + base)
        self.size += len(region)
        self.where = where
        if self.size >= self.BATCH_BYTES:
            self.flush()

    def flush(self) -> None:
        if not self.starts:
            self.regions.clear()
            self.size = 0
            return
        buf = np.frombuffer(b"".join(self.regions), dtype=np.uint8)
        start = np.concatenate(self.starts)
        end = np.concatenate(self.ends)
        self.regions.clear()
        self.starts.clear()
        self.ends.clear()
        self.size = 0
        _decode_fast(buf, start, end, self.sink, self.where)


def _fixstr(name: str) -> bytes:
    b = name.encode()
    assert len(b) < 32
    return bytes([0xA0 | len(b)]) + b


def _canonical_fields() -> list[tuple[str, str]]:
    """(field name, kind) in the order schema.Fix.encode() writes them; kind is the value
    class the fast path accepts: "str", "int", "float", "opt_float", "opt_int"."""
    import dataclasses

    out = [("type", "const"), ("v", "const")]
    for name, tp, optional, _chk, _d in schema.Fix._SPEC:
        if tp is str:
            kind = "opt_str" if optional else "str"
        elif tp is int:
            kind = "opt_int" if optional else "int"
        elif tp is float:
            kind = "opt_float" if optional else "float"
        else:
            kind = "other"
        out.append((name, kind))
    assert [f for f, _ in out[2:]] == [f.name for f in dataclasses.fields(schema.Fix)]
    return out


def _gather_le(
    buf: npt.NDArray[np.uint8], pos: npt.NDArray[np.int64], width: int
) -> npt.NDArray[np.uint64]:
    """Little-endian unsigned integers of `width` bytes at byte positions `pos`."""
    idx = pos[:, None] + np.arange(width, dtype=np.int64)[None, :]
    b = buf[idx].astype(np.uint64)
    out = np.zeros(len(pos), dtype=np.uint64)
    for k in range(width - 1, -1, -1):
        out = (out << np.uint64(8)) | b[:, k]
    return out


def _windows(buf: npt.NDArray[np.uint8], dtype: str, width: int) -> npt.NDArray[Any]:
    """A view whose element i is the `width` bytes at byte i read as `dtype` (big endian
    for numbers): one fancy index then gathers unaligned values at any positions."""
    n = max(len(buf) - width + 1, 0)
    return np.ndarray(shape=(n,), dtype=np.dtype(dtype), buffer=buf, offset=0, strides=(1,))


@dataclass(frozen=True)
class _Field:
    name: str
    pos: int  # offset of the value's type byte in the payload
    code: int  # the type byte (for fixint/fixstr: its class marker, see kind)
    kind: str  # "fixint" | "uint" | "int" | "float" | "nil" | "str"
    width: int  # value bytes after the type byte (str: content length)


@dataclass(frozen=True)
class _Layout:
    """Where each field of one msgpack fix payload sits, and which bytes are structure."""

    length: int
    fields: dict[str, _Field]
    struct: npt.NDArray[np.int64]


_REQUIRED = ("rover", "seq", "t_gnss_ns", "t_pub_ns", "lat_deg", "lon_deg")


def _layout(p: bytes) -> _Layout | None:
    """The layout of a fix payload whose every key is a Fix field (or type/v) and every
    value a plain scalar, or None (such payloads go the general path)."""
    spec = {name: (tp, optional) for name, tp, optional, _c, _d in schema.Fix._SPEC}
    try:
        t = p[0]
        if 0x80 <= t <= 0x8F:
            count, pos = t & 0x0F, 1
        elif t == 0xDE:
            count, pos = int.from_bytes(p[1:3], "big"), 3
        else:
            return None
        struct = list(range(pos))
        fields: dict[str, _Field] = {}
        for _ in range(count):
            k = p[pos]
            if not 0xA0 <= k <= 0xBF:
                return None

            kl = k & 0x1F
            name = p[pos + 1 : pos + 1 + kl].decode()
            struct.extend(range(pos, pos + 1 + kl))
            pos += 1 + kl
            t = p[pos]
            if name in ("type", "v"):
                if name == "type" and p[pos : pos + 4] == b"\xa3fix":
                    struct.extend(range(pos, pos + 4))
                    pos += 4
                elif name == "v" and t == schema.Fix.VERSION:
                    struct.append(pos)
                    pos += 1
                else:
                    return None
                continue
            if name not in spec or name in fields:
                return None
            struct.append(pos)
            if t <= 0x7F:
                f = _Field(name, pos, t, "fixint", 0)
                struct.pop()  # a fixint's type byte is its value
            elif 0xA0 <= t <= 0xBF:
                f = _Field(name, pos, t, "str", t & 0x1F)
            elif t == 0xC0:
                f = _Field(name, pos, t, "nil", 0)
            elif t in (0xCC, 0xCD, 0xCE, 0xCF):
                f = _Field(name, pos, t, "uint", 1 << (t - 0xCC))
            elif t in (0xD0, 0xD1, 0xD2, 0xD3):
                f = _Field(name, pos, t, "int", 1 << (t - 0xD0))
            elif t in (0xCA, 0xCB):
                f = _Field(name, pos, t, "float", 4 if t == 0xCA else 8)
            else:
                return None
            tp, optional = spec[name]
            if f.kind == "nil" and not optional:
                return None
            if f.kind == "str" and tp is not str:
                return None
            if f.kind != "str" and tp is str and f.kind != "nil":
                return None
            if f.kind == "float" and tp is not float:
                return None
            if tp not in (int, float, str):
                return None
            fields[name] = f
            pos += 1 + f.width
        if pos != len(p) or any(r not in fields for r in _REQUIRED):
            return None
    except (IndexError, UnicodeDecodeError):
        return None
    return _Layout(len(p), fields, np.array(struct, dtype=np.int64))


def _column(m: npt.NDArray[np.uint8], f: _Field) -> tuple[npt.NDArray[Any], npt.NDArray[np.bool_]]:
    """A field's values from the payload matrix (rows = payloads of one layout), and a mask
    of rows whose value is acceptable."""
    rows = m.shape[0]
    good = np.ones(rows, dtype=bool)
    if f.kind == "fixint":
        v = m[:, f.pos].astype(np.int64)
        good &= v <= 0x7F
        return v, good
    if f.kind == "nil":
        return np.full(rows, -1, dtype=np.int64), good
    a, b = f.pos + 1, f.pos + 1 + f.width
    raw = np.ascontiguousarray(m[:, a:b])
    if f.kind == "uint":
        u = raw.view(f">u{f.width}").ravel()
        if f.width == 8:
            good &= u <= np.uint64(2**63 - 1)
        return u.astype(np.int64), good
    if f.kind == "int":
        return raw.view(f">i{f.width}").ravel().astype(np.int64), good
    return raw.view(f">f{f.width}").ravel().astype(np.float64), good


def _decode_fast(
    buf: npt.NDArray[np.uint8],
    start: npt.NDArray[np.int64],
    end: npt.NDArray[np.int64],
    sink: _FixSink,
    where: str,
) -> None:
    """Decode fix payloads by layout: payloads with the same byte structure as a template
    (same keys in the same order, same value types; checked byte for byte on every key and
    type byte) are decoded together from a payload matrix with fixed column offsets. What
    matches no template goes the general path (msgpack + schema validation)."""
    n = len(start)
    # every span lies inside buf (the record walk and the index check made sure), so the
    # windows of a span's length never reach past its end
    pad = buf
    lengths = end - start
    remaining = np.arange(n)
    general: list[npt.NDArray[np.int64]] = []
    tried = 0
    while remaining.size:
        if tried >= 32:  # many layouts at once: not worth it, the rest decoded one by one
            general.append(remaining)
            break
        tried += 1
        i0 = int(remaining[0])
        tmpl = bytes(buf[start[i0] : end[i0]])
        lay = _layout(tmpl)
        same_len = remaining[lengths[remaining] == len(tmpl)]
        if lay is None:
            general.append(np.array([i0]))
            remaining = remaining[1:]
            continue
        L = lay.length
        mat = _windows(pad, f"V{L}", L)[start[same_len]].view(np.uint8).reshape(-1, L)
        tb = np.frombuffer(tmpl, dtype=np.uint8)
        match = np.all(mat[:, lay.struct] == tb[lay.struct][None, :], axis=1)
        sel = same_len[match]
        mat = mat[match]
        done = np.zeros(n, dtype=bool)
        done[sel] = True
        remaining = remaining[~done[remaining]]
        _decode_matrix(mat, sel, lay, sink, general)
    if general:
        idx = np.concatenate(general)
        raw_all = buf.tobytes() if len(idx) > 64 else None
        payloads = [
            (
                raw_all[start[i] : end[i]]
                if raw_all is not None
                else buf[start[i] : end[i]].tobytes()
            )
            for i in idx.tolist()
        ]
        _decode_generic(payloads, sink, where)


def _decode_matrix(
    mat: npt.NDArray[np.uint8],
    rows: npt.NDArray[np.int64],
    lay: _Layout,
    sink: _FixSink,
    general: list[npt.NDArray[np.int64]],
) -> None:
    m = len(rows)
    ok = np.ones(m, dtype=bool)
    vals: dict[str, npt.NDArray[Any]] = {}
    for name, f in lay.fields.items():
        if f.kind == "str":
            continue
        v, good = _column(mat, f)
        ok &= good
        vals[name] = v
    int_fields = {"seq", "t_gnss_ns", "t_pub_ns", "quality", "sats"}
    out: dict[str, npt.NDArray[Any]] = {}
    for fname, col in _FIX_TO_COL.items():
        dt, fill = COLUMNS[col]
        fld = lay.fields.get(fname)
        if fld is None:
            # an absent field: its schema default (h_m 0.0, quality 0) or missing
            default = {"h_m": 0.0, "quality": 0}.get(fname, fill)
            out[col] = np.full(m, default, dtype=dt)
            continue
        v = vals[fname]
        if fld.kind == "nil":
            out[col] = np.full(m, fill, dtype=dt)
            continue
        if fname in int_fields:
            if fld.kind == "float":
                ok[:] = False  # a float in an integer field: the general path says so
            out[col] = v.astype(dt)
        else:
            fv = v.astype(np.float64)
            ok &= np.isfinite(fv)  # non-finite numbers are schema errors
            out[col] = fv
    tp = vals["t_pub_ns"]
    if lay.fields["t_pub_ns"].kind == "float":
        ok[:] = False
    ok &= (out["seq"] >= 0) & (out["t_ns"] >= 0) & (tp >= 0)
    ok &= (out["lat_deg"] >= -90.0) & (out["lat_deg"] <= 90.0)
    ok &= (out["lon_deg"] >= -180.0) & (out["lon_deg"] <= 360.0)
    ok &= (out["quality"] >= 0) & (out["quality"] <= 9)
    rf = lay.fields["rover"]
    if rf.width == 0:
        ok[:] = False
    if not ok.all():
        general.append(rows[~ok])
    if not ok.any():
        return
    ids = (
        np.ascontiguousarray(mat[ok, rf.pos + 1 : rf.pos + 1 + rf.width])
        .view(f"S{rf.width}")
        .ravel()
    )
    uniq, inv = np.unique(ids, return_inverse=True)
    okr = np.flatnonzero(ok)
    for k, u in enumerate(uniq.tolist()):
        sel = okr[inv == k]
        cols = {c: a[sel] for c, a in out.items()}
        cols["t_pub_ns"] = tp[sel].astype(np.int64)
        sink.add_block(bytes(u).decode("utf-8", "replace"), cols)
