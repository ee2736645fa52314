"""Reading MCAP files record by record: schemas, channels and the messages of every chunk.

This is navtest's one MCAP reader (recordings, rover journals, replay, recovery). It walks the
records itself because the `mcap` package's readers parse every record in Python and cannot
re-evaluate a 1,000,000-fix recording within 5 s (bench/bench_reeval.py times both); here a
chunk's messages are located from its Message Index with numpy, checked against its bytes.

Damage is counted, never raised: a file cut short (a crash, `kill -9`) gives every complete
chunk; a chunk that cannot be decompressed, fails its CRC, or declares more than
`MAX_CHUNK_BYTES` uncompressed is skipped; a short or malformed record is skipped. Each is
counted in `ReadLog.errors` by reason, with the file and byte offset in `error_examples`.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from navtest.errors import NavtestError
from navtest.recording.convention import MAGIC

I64 = npt.NDArray[np.int64]

#: the most a chunk may declare uncompressed (the recorder writes 256 KiB chunks, other
#: tools up to a few MiB): a corrupt or hostile size cannot make the reader allocate more
MAX_CHUNK_BYTES = 64 << 20

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_DATA_END = 0x0F

_REC_HEAD = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_MSG_HEAD_LEN = _MSG_HEAD.size  # 22
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc
_CHUNK_TIMES = struct.Struct("<QQ")  # a chunk's message start and end log times


class RecordError(Exception):
    """A record's body is shorter than its fields or inconsistent (internal: counted)."""


@dataclass
class ReadLog:
    """What reading found wrong, by reason (with a few examples naming file and byte offset),
    and how much was read."""

    errors: Counter[str] = field(default_factory=Counter)
    error_examples: list[str] = field(default_factory=list)
    truncated: bool = False
    chunks: int = 0
    #: chunks passed over unread (ending before a reader's `since_log_ns`)
    chunks_skipped: int = 0
    messages: int = 0
    paths: list[str] = field(default_factory=list)

    def error(self, reason: str, detail: str, n: int = 1) -> None:
        """Count a problem and keep a few examples."""
        self.errors[reason] += n
        if len(self.error_examples) < 20:
            self.error_examples.append(detail)


@dataclass(frozen=True, slots=True)
class SchemaInfo:
    """A Schema record."""

    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True, slots=True)
class ChannelInfo:
    """A Channel record, with its schema's name ("" when it has none)."""

    id: int
    schema_id: int
    topic: str
    encoding: str
    metadata: dict[str, str]
    schema_name: str


@dataclass(frozen=True)
class Messages:
    """The messages of one data region (a chunk's records, or records outside chunks):
    message i has channel `channel[i]`, ..., and its payload is `data[start[i]:end[i]]`.
    `offset` is the file byte offset of the region (for error messages)."""

    data: bytes
    offset: int
    channel: I64
    sequence: I64
    log_time_ns: I64
    publish_time_ns: I64
    start: I64
    end: I64

    def __len__(self) -> int:
        return len(self.start)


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


class _Body:
    """Bounds-checked field reads from one record body."""

    def __init__(self, buf: bytes, pos: int = 0) -> None:
        self.buf = buf
        self.pos = pos

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.buf):
            raise RecordError(f"needs {n} bytes at {self.pos}, {len(self.buf) - self.pos} left")
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out

    def uint(self, n: int) -> int:
        return int.from_bytes(self.take(n), "little")

    def string(self) -> str:
        try:
            return self.take(self.uint(4)).decode("utf-8")
        except UnicodeDecodeError as e:
            raise RecordError(f"a string is not UTF-8 ({e.reason})") from e

    def str_map(self) -> dict[str, str]:
        inner = _Body(self.take(self.uint(4)))
        out: dict[str, str] = {}
        while inner.pos < len(inner.buf):
            k = inner.string()
            out[k] = inner.string()
        return out


class McapReader:
    """Reads one MCAP file; `regions()` yields the messages of every readable data region in
    file order; `schemas` and `channels` fill as their records are met."""

    def __init__(
        self,
        path: str | Path,
        log: ReadLog | None = None,
        *,
        since_log_ns: int | None = None,
        times_only: bool = False,
    ) -> None:
        self.path = Path(path)
        self.log = log if log is not None else ReadLog()
        #: the messages of chunks that all have log times before this (ns) are passed over
        #: (their schema and channel records are still taken; messages outside chunks are
        #: always read); with `times_only` those chunks are not even decompressed
        self.since_log_ns = since_log_ns
        self.times_only = times_only
        #: the latest message end time of the chunks met (ns; None before the first)
        self.last_chunk_end_ns: int | None = None
        self.schemas: dict[int, SchemaInfo] = {}
        self.channels: dict[int, ChannelInfo] = {}
        #: end of the last complete record (what a recovery keeps), bytes from the start
        self.good_end = 0
        #: the Header record's profile and library (None until met)
        self.profile: str | None = None
        self.library: str | None = None

    def _bad(self, reason: str, pos: int, what: str) -> None:
        self.log.error(reason, f"{self.path}@byte {pos}: {what}")

    # ------------------------------------------------------------------ record bodies

    def _record(self, op: int, body: bytes, pos: int) -> None:
        """Register a schema or channel record (others are not needed here)."""
        try:
            b = _Body(body)
            if op == OP_SCHEMA:
                sid = b.uint(2)
                name, enc = b.string(), b.string()
                data = b.take(b.uint(4))
                self.schemas[sid] = SchemaInfo(sid, name, enc, data)
            elif op == OP_CHANNEL:
                cid, sid = b.uint(2), b.uint(2)
                topic, enc = b.string(), b.string()
                meta = b.str_map()
                sch = self.schemas.get(sid)
                sname = sch.name if sch is not None else ""
                self.channels[cid] = ChannelInfo(cid, sid, topic, enc, meta, sname)
        except RecordError as e:
            kind = "schema" if op == OP_SCHEMA else "channel"
            self._bad("bad_record", pos, f"{kind} record of {len(body)} bytes: {e}")

    def _decompress(self, body: bytes, pos: int) -> bytes | None:
        try:
            b = _Body(body)
            _start, _end, usize, crc = _CHUNK_HEAD.unpack(b.take(_CHUNK_HEAD.size))
            comp = b.string()
            data = b.take(b.uint(8))
        except (RecordError, struct.error) as e:
            self._bad("bad_chunk", pos, f"chunk record of {len(body)} bytes: {e}")
            return None
        if usize > MAX_CHUNK_BYTES:
            self._bad(
                "chunk_too_large",
                pos,
                f"chunk declares {usize} bytes uncompressed, more than the {MAX_CHUNK_BYTES} "
                "allowed: skipped",
            )
            return None
        try:
            if comp == "":
                out = data
            elif comp == "zstd":
                import zstandard

                # streamed with a bound: a one-shot decompress sizes its output from the
                # frame's own content size, which a hostile frame sets to gigabytes
                zr = zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True)
                parts, got = [], 0
                while got <= usize:
                    part = zr.read(usize + 1 - got)
                    if not part:
                        break
                    parts.append(part)
                    got += len(part)
                out = b"".join(parts)
            elif comp == "lz4":
                import lz4.frame

                d = lz4.frame.LZ4FrameDecompressor()
                out = d.decompress(data, max_length=usize)
                if not d.eof and usize and len(out) == usize:
                    raise ValueError("more data than the chunk declares")
            else:
                self._bad("unknown_compression", pos, f"chunk compression {comp!r:.40}")
                return None
        except Exception as e:  # each codec raises its own types for corrupt input
            self._bad("bad_chunk", pos, f"chunk cannot be decompressed: {type(e).__name__}: {e}")
            return None
        if len(out) != usize:
            self._bad("bad_chunk", pos, f"chunk holds {len(out)} bytes, declares {usize}")
            return None
        if crc and zlib.crc32(out) != crc:
            self._bad("bad_crc", pos, "chunk CRC mismatch")
            return None
        return bytes(out)

    # ------------------------------------------------------------------ the walk

    def regions(self) -> Iterator[Messages]:
        """Every readable data region's messages, in file order (see the module doc for
        what is skipped and counted). Raises NavtestError when the file cannot be opened or
        is not MCAP."""
        p = self.path
        self.log.paths.append(str(p))
        try:
            f = open(p, "rb")  # noqa: SIM115 (closed below)
        except OSError as e:
            raise NavtestError(f"{p}: cannot read recording: {e.strerror or e}") from e
        with f:
            size = p.stat().st_size
            if size < len(MAGIC):
                if size and not MAGIC.startswith(f.read(size)):
                    raise NavtestError(f"{p}: not an MCAP file ({size} bytes)")
                self.log.truncated = True
                self.log.error("truncated", f"{p}: {size} bytes, shorter than the MCAP magic")
                return
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                # only copies leave the map (slices of an mmap are bytes), so it closes cleanly
                yield from self._walk(mm, size)

    def _walk(self, mm: mmap.mmap, size: int) -> Iterator[Messages]:
        p = self.path
        if mm[:8] != MAGIC:
            raise NavtestError(
                f"{p}: not an MCAP file (starts with {mm[:8]!r}, expected {MAGIC!r})"
            )
        pos = self.good_end = 8
        loose = -1  # start of a run of message records outside chunks
        while True:
            if pos + 9 > size:
                self.log.truncated = True
                what = "no footer" if pos == size else "file ends inside a record header"
                self.log.error("truncated", f"{p}@byte {pos}: {what} (file cut)")
                break
            op, ln = _REC_HEAD.unpack_from(mm, pos)
            end = pos + 9 + ln
            if end > size:
                self.log.truncated = True
                self.log.error(
                    "truncated", f"{p}@byte {pos}: record 0x{op:02x} cut ({size - pos} bytes left)"
                )
                break
            if op == OP_MESSAGE:
                loose = pos if loose < 0 else loose
                pos = self.good_end = end
                continue
            if loose >= 0:
                yield from self._loose(mm[loose:pos], loose)
                loose = -1
            if op in (OP_SCHEMA, OP_CHANNEL):
                self._record(op, mm[pos + 9 : end], pos)
            elif op == OP_HEADER:
                try:
                    b = _Body(mm[pos + 9 : end])
                    self.profile, self.library = b.string(), b.string()
                except RecordError as e:
                    self._bad("bad_record", pos, f"header record of {ln} bytes: {e}")
            elif op == OP_CHUNK:
                c_end = _CHUNK_TIMES.unpack_from(mm, pos + 9)[1] if ln >= 16 else None
                if c_end is not None:
                    le = self.last_chunk_end_ns
                    self.last_chunk_end_ns = c_end if le is None else max(le, c_end)
                since = self.since_log_ns
                skip = since is not None and c_end is not None and c_end < since
                if skip:
                    cids, after = self._index_channels(mm, end, size)
                    known = bool(cids) and all(c in self.channels for c in cids)
                if skip and (self.times_only or known):
                    # passed over unread (its messages' channels are known already)
                    if not self.times_only:
                        self.log.chunks_skipped += 1
                    pos = self.good_end = after
                    continue
                region = self._decompress(mm[pos + 9 : end], pos)
                index, end = self._message_index(mm, end, size)
                if skip:
                    # passed over, but it declares channels first used in it (a writer puts
                    # their records in that chunk): only those records are taken
                    if region is not None and (
                        not index or self._indexed(region, index, pos) is None
                    ):
                        self._scan(region, pos)
                    self.log.chunks_skipped += 1
                    pos = self.good_end = end
                    continue
                if region is not None:
                    msgs = self._indexed(region, index, pos) if index else None
                    if msgs is None:
                        msgs = self._scan(region, pos)
                    self.log.chunks += 1
                    yield msgs
            elif op in (OP_DATA_END, OP_FOOTER):
                self.good_end = end
                return
            pos = self.good_end = end
        if loose >= 0:
            yield from self._loose(mm[loose:pos], loose)

    def _loose(self, region: bytes, pos: int) -> Iterator[Messages]:
        msgs = self._scan(region, pos)
        if len(msgs):
            yield msgs

    def _index_channels(self, mm: mmap.mmap, q: int, size: int) -> tuple[list[int], int]:
        """The channels of the Message Index records right after a chunk (their offsets not
        read), and the file position after them."""
        cids: list[int] = []
        while q + 15 <= size:
            op, ln = _REC_HEAD.unpack_from(mm, q)
            if op != OP_MESSAGE_INDEX or ln < 6 or q + 9 + ln > size:
                break
            cids.append(struct.unpack_from("<H", mm, q + 9)[0])
            q += 9 + ln
        return cids, q

    def _message_index(self, mm: mmap.mmap, q: int, size: int) -> tuple[dict[int, I64], int]:
        """The Message Index records right after a chunk: channel -> message offsets in the
        chunk, and the file position after them."""
        index: dict[int, I64] = {}
        while q + 15 <= size:
            op, ln = _REC_HEAD.unpack_from(mm, q)
            if op != OP_MESSAGE_INDEX or ln < 6 or q + 9 + ln > size:
                break
            cid, blen = struct.unpack_from("<HI", mm, q + 9)
            if blen % 16 or 6 + blen > ln:
                break  # not a usable index: the chunk is scanned instead
            pairs = np.frombuffer(mm[q + 15 : q + 15 + blen], dtype="<u8")
            index[cid] = pairs[1::2].astype(np.int64)
            q += 9 + ln
        return index, q

    def _indexed(self, region: bytes, index: dict[int, I64], pos: int) -> Messages | None:
        """A chunk's messages located with its Message Index (numpy, no per-message Python),
        or None when the index does not account for the chunk exactly (then it is scanned)."""
        buf = np.frombuffer(region, dtype=np.uint8)
        n = len(region)
        cids = np.concatenate([np.full(len(v), c, dtype=np.int64) for c, v in index.items()])
        off = np.concatenate(list(index.values()))
        order = np.argsort(off, kind="stable")
        off, cids = off[order], cids[order]
        if not len(off) or off[0] < 0 or off[-1] + 9 + _MSG_HEAD_LEN > n:
            return None
        if np.any(buf[off] != OP_MESSAGE):
            return None
        ln = _le(buf, off + 1, 8)
        ends = off + 9 + ln
        if np.any(ln < _MSG_HEAD_LEN) or np.any(ln > n) or ends.max() > n:
            return None
        if np.any(off[1:] < ends[:-1]) or not np.array_equal(_le(buf, off + 9, 2), cids):
            return None
        # the records between messages (schemas, channels) are read; a message the index
        # does not list would be among them: then the index is not trusted
        gaps_a = np.concatenate([[0], ends])
        gaps_b = np.concatenate([off, [n]])
        gap = gaps_b > gaps_a
        for a, b in zip(gaps_a[gap].tolist(), gaps_b[gap].tolist(), strict=True):
            if len(self._scan(region[a:b], pos)):
                return None
        return Messages(
            region,
            pos,
            cids,
            _le(buf, off + 11, 4),
            _le(buf, off + 15, 8),
            _le(buf, off + 23, 8),
            off + 9 + _MSG_HEAD_LEN,
            ends,
        )

    def _scan(self, region: bytes, pos: int) -> Messages:
        """The messages of a region found by walking its records one by one (schemas and
        channels met on the way are registered)."""
        cols: list[tuple[int, int, int, int, int, int]] = []
        i, n = 0, len(region)
        head, msg = _REC_HEAD.unpack_from, _MSG_HEAD.unpack_from
        while i < n:
            if i + 9 > n:
                self._bad("bad_record", pos, f"{n - i} stray bytes at the end of a chunk")
                break
            op, ln = head(region, i)
            end = i + 9 + ln
            if end > n:
                self._bad("bad_record", pos, f"record 0x{op:02x} of {ln} bytes cut inside a chunk")
                break
            if op == OP_MESSAGE:
                if ln < _MSG_HEAD_LEN:
                    self._bad("bad_record", pos, f"message record of {ln} bytes (< 22)")
                else:
                    cid, seq, lt, pt = msg(region, i + 9)
                    cols.append((cid, seq, lt, pt, i + 9 + _MSG_HEAD_LEN, end))
            elif op in (OP_SCHEMA, OP_CHANNEL):
                self._record(op, region[i + 9 : end], pos)
            i = end
        a = np.array(cols, dtype=np.uint64).reshape(-1, 6)
        # log and publish times above 2^63 wrap: they are nonsense either way
        c = [a[:, k].astype(np.int64) for k in range(6)]
        return Messages(region, pos, *c)


def _le(buf: npt.NDArray[np.uint8], pos: I64, width: int) -> I64:
    """Little-endian unsigned integers of `width` (2, 4 or 8) bytes at byte positions `pos`
    (as int64): a view whose element i is the bytes at i, then one gather."""
    n = max(len(buf) - width + 1, 0)
    win = np.ndarray(shape=(n,), dtype=f"<u{width}", buffer=buf, strides=(1,))
    return win[pos].astype(np.int64)


def last_log_time_ns(paths: str | Path | Sequence[str | Path]) -> int | None:
    """The latest chunk end log time (ns) of these files, from the chunk headers alone
    (nothing decompressed); None when no chunk has one. Raises NavtestError as `regions`."""
    best: int | None = None
    for p in expand(paths):
        r = McapReader(p, ReadLog(), since_log_ns=(1 << 64), times_only=True)
        for _m in r.regions():  # (only messages outside chunks come out)
            pass
        if r.last_chunk_end_ns is not None:
            best = r.last_chunk_end_ns if best is None else max(best, r.last_chunk_end_ns)
    return best


def expand(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    """The MCAP files named: files as given, folders as their *.mcap files (sorted)."""
    if isinstance(paths, str | Path):
        paths = [paths]
    out: list[Path] = []
    for p in paths:
        q = Path(p)
        out.extend(sorted(q.glob("*.mcap")) if q.is_dir() else [q])
    if not out:
        raise NavtestError(f"no MCAP files in {', '.join(str(p) for p in paths)}")
    return out


def iter_messages(
    paths: str | Path | Sequence[str | Path], log: ReadLog | None = None
) -> Iterator[RawMessage]:
    """Every message of one or more MCAP files (file order; payload bytes unchanged).
    Problems are counted in `log` when one is given."""
    log = log if log is not None else ReadLog()
    for p in expand(paths):
        r = McapReader(p, log)
        for m in r.regions():
            log.messages += len(m)
            for cid, seq, lt, pt, a, b in zip(
                m.channel.tolist(),
                m.sequence.tolist(),
                m.log_time_ns.tolist(),
                m.publish_time_ns.tolist(),
                m.start.tolist(),
                m.end.tolist(),
                strict=True,
            ):
                ch = r.channels.get(cid)
                if ch is None:
                    log.error("unknown_channel", f"{p}: message on undeclared channel {cid}")
                    continue
                yield RawMessage(ch.topic, ch.schema_name, ch.encoding, lt, pt, seq, m.data[a:b])
