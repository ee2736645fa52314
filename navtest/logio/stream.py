"""Incremental receiver-byte decoding: NMEA + UBX + RTCM3 in one stream, any chunking.

`StreamDecoder` is what rover_agent runs on serial/TCP bytes and what the batch readers run on
files that hold binary protocols. It splits the bytes into NMEA sentences (``$``..line end),
UBX frames (0xB5 0x62) and RTCM3 frames (0xD3, via navtest.rtcm), counts everything else, and
hands decoded records to `EpochAssembler`, which emits one fix per completed epoch.

Bad input never raises: it is counted per reason in `errors` (see docs/inputs.md), the first
examples are kept in `error_examples` with line and byte offset, and decoding goes on.
"""

from __future__ import annotations

import re
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from navtest import rtcm
from navtest.fixes import FixArray
from navtest.logio import ubx
from navtest.logio.nmea import SentenceError, fast_sentence, parse_sentence
from navtest.logio.records import (
    MS_PER_DAY,
    DayState,
    FixRow,
    Record,
    Records,
    assemble,
    assemble_rows,
    concat_records,
    epoch_starts,
    fix_dict,
    fixes_of_rows,
    records_from_tuples,
    rows_of_records,
    split_epochs,
    take_records,
)
from navtest.logio.report import MAX_EXAMPLES, InputReport, format_of

#: a text line longer than this without a line end is cut (real sentences are < 100 bytes)
MAX_LINE = 4096
_TEXT_END = re.compile(rb"[\n\x80-\xff]")
_NEXT_SYNC = re.compile(rb"[\n$\xb5\xd3]")
_WS_BYTES = b" \t\r\n\x00"
_WS = frozenset(_WS_BYTES)

NO_DATE_NOTE = (
    "no date in the input (no RMC date, no NAV-PVT with validDate): times of day were placed "
    "on {day}"
)


def _skip_after_bad(buf: bytearray, pos: int, total: int, final: bool, sync_len: int) -> int:
    """How many bytes to drop after a frame at pos failed its check: the whole frame when
    another frame or sentence starts right after it (its length was right, a payload byte
    was corrupted), else only the sync bytes, to resynchronise inside it. 0 = wait."""
    end = pos + total
    if len(buf) < end + 2 and not final:
        return 0
    if end >= len(buf):
        return total
    nxt = bytes(buf[end : end + 2])
    if nxt == ubx.SYNC or nxt[:1] in (b"$", b"\xd3"):
        return total
    return sync_len


def host_fallback_day(tod_ms: int) -> int:
    """The day (since 1970-01-01) that puts time of day `tod_ms` nearest to the host clock."""
    now_ms = int(time.time() * 1000)
    today = now_ms // MS_PER_DAY
    best = min((today - 1, today, today + 1), key=lambda d: abs(d * MS_PER_DAY + tod_ms - now_ms))
    return int(best)


#: below this many records an assembly runs on tuples in plain Python (`assemble_rows`), above
#: it on columns with numpy (`assemble`); both give the same fixes
SCALAR_MAX_ROWS = 256


class EpochAssembler:
    """Collects records and assembles completed epochs into fixes (see records.assemble).

    While no date is known, completed epochs are held (so that a date that arrives later
    places them, as the batch reader does) up to `max_pending` epochs (None = no limit);
    beyond that they are placed with `fallback_day` (days since 1970-01-01, or a function of
    the first held epoch's time of day).

    Records come as tuples (`add_rows`, the live path: a few per epoch) or as column tables
    (`add`, the batch readers); they are kept as tuples while few, and each assembly runs the
    scalar or the vectorised assembler by size. Both give the same fixes.
    """

    def __init__(
        self, max_pending: int | None = None, fallback_day: int | Callable[[int], int] = 0
    ) -> None:
        self.max_pending = max_pending
        self.fallback_day = fallback_day
        self.state = DayState()
        self.used_fallback_day: int | None = None
        self._open: list[Record] = []  # records of the epoch still open
        self._held: list[list[Record] | Records] = []  # complete epochs waiting for a date
        self._held_rows = 0
        self._held_epochs = 0

    def _fallback(self, first_tod_ms: int) -> int:
        if callable(self.fallback_day):
            return self.fallback_day(first_tod_ms)
        return self.fallback_day

    @staticmethod
    def _first_tod(parts: list[list[Record] | Records]) -> int:
        for p in parts:
            if isinstance(p, list):
                for r in p:
                    if r[1] >= 0:
                        return r[1]
            else:
                tod = p["tod_ms"][p["tod_ms"] >= 0]
                if tod.size:
                    return int(tod[0])
        return 0

    def _assemble(
        self, parts: list[list[Record] | Records], n_rows: int
    ) -> list[FixRow] | FixArray:
        fb = self._fallback(self._first_tod(parts)) if self.state.day is None else 0
        fixes: list[FixRow] | FixArray
        if n_rows <= SCALAR_MAX_ROWS:
            rows: list[Record] = []
            for p in parts:
                rows.extend(p if isinstance(p, list) else rows_of_records(p))
            fixes, self.state, used = assemble_rows(rows, self.state, fallback_day=fb)
        else:
            tables = [records_from_tuples(p) if isinstance(p, list) else p for p in parts]
            recs = tables[0] if len(tables) == 1 else concat_records(tables)
            fixes, self.state, used = assemble(recs, self.state, fallback_day=fb)
        if used and self.used_fallback_day is None:
            self.used_fallback_day = fb
        return fixes

    def _complete(self, starts: list[int], complete: list[Record] | Records, n: int) -> bool:
        """Hold a run of complete epochs; True when the held ones can be assembled now."""
        self._held.append(complete)
        self._held_rows += n
        self._held_epochs += len(starts) - 1
        if isinstance(complete, list):
            has_day = any(r[2] >= 0 for r in complete)
        else:
            has_day = bool((complete["day"] >= 0).any())
        return (
            self.state.day is not None
            or has_day
            or (self.max_pending is not None and self._held_epochs >= self.max_pending)
        )

    def add_rows(self, rows: list[Record]) -> list[FixRow] | FixArray:
        """Add record tuples (in stream order); return the fixes of epochs completed by them
        (FixRow tuples, or a FixArray when they were many)."""
        if not rows:
            return []
        pending = self._open + rows if self._open else rows
        if len(pending) > SCALAR_MAX_ROWS:
            return self.add(records_from_tuples(pending), _with_open=False)
        starts, _ = split_epochs(pending)
        if len(starts) < 2:
            self._open = pending
            return []
        last = starts[-1]
        complete = pending[:last]
        self._open = pending[last:]
        if not self._complete(starts, complete, last):
            return []
        return self._assemble(*self._take_held())

    def add(self, recs: Records, *, _with_open: bool = True) -> FixArray:
        """Add records (a column table, in stream order); return the fixes of epochs
        completed by them."""
        if recs["kind"].shape[0] == 0:
            return FixArray.empty(0)
        if _with_open and self._open:
            pending = concat_records([records_from_tuples(self._open), recs])
        else:
            pending = recs
        starts = np.flatnonzero(epoch_starts(pending))
        if starts.size < 2:
            self._open = rows_of_records(pending)
            return FixArray.empty(0)
        last = int(starts[-1])
        complete = take_records(pending, slice(0, last))
        self._open = rows_of_records(take_records(pending, slice(last, None)))
        if not self._complete(starts.tolist(), complete, last):
            return FixArray.empty(0)
        return _as_array(self._assemble(*self._take_held()))

    def _take_held(self) -> tuple[list[list[Record] | Records], int]:
        held, n = self._held, self._held_rows
        self._held, self._held_rows, self._held_epochs = [], 0, 0
        return held, n

    def finish_rows(self) -> list[FixRow] | FixArray:
        """End of input: assemble whatever is left (FixRow tuples or a FixArray)."""
        self._held.append(self._open)
        self._held_rows += len(self._open)
        self._open = []
        parts, n = self._take_held()
        if n == 0:
            return []
        return self._assemble(parts, n)

    def finish(self) -> FixArray:
        """End of input: assemble whatever is left."""
        return _as_array(self.finish_rows())


def _as_array(fixes: list[FixRow] | FixArray) -> FixArray:
    return fixes if isinstance(fixes, FixArray) else fixes_of_rows(fixes)


def _as_dicts(fixes: list[FixRow] | FixArray) -> list[dict[str, Any]]:
    if isinstance(fixes, FixArray):
        return [fixes.record(i) for i in range(len(fixes))]
    return [fix_dict(r) for r in fixes]


class StreamDecoder:
    """Receiver bytes (NMEA / UBX / RTCM3, any chunking) -> fixes, one per epoch.

    `feed(data)` returns the epochs completed so far as dicts keyed by FixArray column names
    (None = missing); `flush()` ends the stream and returns the last epoch. An epoch is
    complete when a message of a later time arrives, so a fix is emitted one message late.

    Without any date in the stream, epochs are held for up to `max_pending` epochs waiting
    for one, then placed on the host's current UTC date (`date_fallback="host"`, right for a
    live receiver) or on 1970-01-01 (`"epoch"`, what file readers do); a note says so.
    """

    def __init__(
        self,
        source: str = "stream",
        *,
        max_pending: int | None = 50,
        date_fallback: str = "host",
    ) -> None:
        if date_fallback not in ("host", "epoch"):
            raise ValueError(f"date_fallback {date_fallback!r}; expected 'host' or 'epoch'")
        self.source = source
        self.errors: Counter[str] = Counter()
        self.messages: Counter[str] = Counter()
        self.last_error: str | None = None
        self.error_examples: list[str] = []
        self.notes: list[str] = []
        self.bytes_total = 0
        self.epochs = 0
        self.assembler = EpochAssembler(
            max_pending, host_fallback_day if date_fallback == "host" else 0
        )
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._line = 1  # line number at _buf[0]
        self._in_header = True
        self._records: list[Record] = []
        self._garbage_start = -1
        self._garbage_line = 0
        self._garbage_n = 0

    # -- error bookkeeping ----------------------------------------------------------------
    def _error(self, reason: str, message: str, line: int, offset: int) -> None:
        self._end_garbage()
        self.errors[reason] += 1
        where = f"{self.source}:{line}@byte {offset}"
        self.last_error = f"{where}: {reason}: {message}"
        if len(self.error_examples) < MAX_EXAMPLES:
            self.error_examples.append(self.last_error)

    def _garbage(self, data: bytes | bytearray, line: int, offset: int) -> None:
        n = len(bytes(data).translate(None, _WS_BYTES))
        if not n:
            return
        self.errors["garbage_bytes"] += n
        if self._garbage_n == 0:
            self._garbage_start, self._garbage_line = offset, line
        self._garbage_n += n

    def _end_garbage(self) -> None:
        if self._garbage_n:
            where = f"{self.source}:{self._garbage_line}@byte {self._garbage_start}"
            self.last_error = (
                f"{where}: garbage_bytes: {self._garbage_n} byte(s) outside any NMEA sentence, "
                "UBX or RTCM3 frame skipped"
            )
            if len(self.error_examples) < MAX_EXAMPLES:
                self.error_examples.append(self.last_error)
            self._garbage_n = 0

    # -- text -----------------------------------------------------------------------------
    def text_line(self, line: bytes, line_no: int, offset: int) -> None:
        """Handle one text line (no b"\\n", no bytes >= 0x80): sentences and garbage.

        A '$' inside a line starts a new sentence; what came before it is parsed as a
        (probably truncated) sentence of its own.
        """
        i = 0
        n = len(line)
        while i < n:
            d = line.find(b"$", i)
            if d < 0:
                self._garbage(line[i:], line_no, offset + i)
                return
            if d > i:
                self._garbage(line[i:d], line_no, offset + i)
            e = line.find(b"$", d + 1)
            if e < 0:
                e = n
            seg = line[d:e].rstrip(b" \t\r\x00")
            self.sentence(seg, line_no, offset + d)
            i = e

    def sentence(self, seg: bytes, line_no: int, offset: int) -> None:
        """Parse one '$' sentence (no line ending) into a record, counting what it is."""
        fast = fast_sentence(seg)
        if fast is not None:  # a clean GGA/RMC/GST (the common case): same record
            if self._garbage_n:
                self._end_garbage()
            self.messages[fast[0]] += 1
            self._records.append(fast[1])
            return
        try:
            name, rec = parse_sentence(seg)
        except SentenceError as e:
            self._error(e.reason, str(e), line_no, offset)
            return
        self._end_garbage()
        self.messages[name] += 1
        if rec is not None:
            self._records.append(rec)

    # -- binary frames --------------------------------------------------------------------
    def _ubx(self, buf: bytearray, pos: int, final: bool, line: int) -> int:
        """Try a UBX frame at pos. Returns bytes consumed, or 0 to wait for more data."""
        n = len(buf)
        off = self._base + pos
        if n - pos < 6:
            if not final:
                return 0
            self._error(
                "truncated", f"stream ended inside a UBX header ({n - pos} bytes)", line, off
            )
            return n - pos
        length = buf[pos + 4] | (buf[pos + 5] << 8)
        cls, mid = buf[pos + 2], buf[pos + 3]
        name = ubx.name_of(cls, mid)
        if length > ubx.MAX_PAYLOAD:
            self._error(
                "bad_ubx_length",
                f"{name} header claims a {length}-byte payload (at most {ubx.MAX_PAYLOAD}); "
                "skipped the sync bytes",
                line,
                off,
            )
            return 2
        total = 8 + length
        if n - pos < total:
            if not final:
                return 0
            self._error(
                "truncated",
                f"stream ended inside {name} ({n - pos} of {total} bytes)",
                line,
                off,
            )
            return 2
        frame = bytes(buf[pos : pos + total])
        ck = ubx.checksum(frame[2:-2])
        if ck != frame[-2:]:
            skip = _skip_after_bad(buf, pos, total, final, 2)
            if skip == 0:
                return 0
            self._error(
                "bad_ubx_checksum",
                f"{name} checksum {frame[-2:].hex()}, computed {ck.hex()}; dropped "
                + ("the frame" if skip == total else "2 bytes, resynchronising"),
                line,
                off,
            )
            return skip
        self._end_garbage()
        self.messages[name] += 1
        if (cls, mid) == (0x01, 0x07):
            try:
                rec = ubx.parse_nav_pvt(frame[6:-2])
            except ValueError as e:
                self._error("bad_field", str(e), line, off)
            else:
                if rec is not None:
                    self._records.append(rec)
                else:
                    self.errors["no_time"] += 1
        return total

    def _rtcm(self, buf: bytearray, pos: int, final: bool, line: int) -> int:
        """Try an RTCM3 frame at pos. Returns bytes consumed, or 0 to wait for more data."""
        n = len(buf)
        off = self._base + pos
        if n - pos < rtcm.HEADER_LEN:
            if not final:
                return 0
            self._garbage(buf[pos:], line, off)
            return n - pos
        if buf[pos + 1] & 0xFC:
            # not an RTCM3 header: a stray 0xD3 byte
            self._garbage(buf[pos : pos + 1], line, off)
            return 1
        length = ((buf[pos + 1] & 0x03) << 8) | buf[pos + 2]
        total = rtcm.HEADER_LEN + length + rtcm.CRC_LEN
        if n - pos < total:
            if not final:
                return 0
            self._error(
                "truncated",
                f"stream ended inside an RTCM3 frame ({n - pos} of {total} bytes)",
                line,
                off,
            )
            return 1
        frame = bytes(buf[pos : pos + total])
        if rtcm.crc24q(frame) != 0:
            skip = _skip_after_bad(buf, pos, total, final, 1)
            if skip == 0:
                return 0
            mt = rtcm.message_type(frame[3:-3])
            self._error(
                "bad_crc",
                f"RTCM3 frame (type {mt}, {length}-byte payload) fails CRC-24Q; dropped "
                + ("the frame" if skip == total else "1 byte, resynchronising"),
                line,
                off,
            )
            return skip
        self._end_garbage()
        self.messages[f"RTCM3-{rtcm.message_type(frame[3:-3])}"] += 1
        return total

    # -- main loop ------------------------------------------------------------------------
    def _scan(self, final: bool) -> None:
        buf = self._buf
        n = len(buf)
        pos = 0
        line = self._line
        while pos < n:
            b = buf[pos]
            if self._in_header:
                # '#' comment lines (gpsd logs) and blank lines before the data are skipped
                if b in _WS:
                    used = 1
                elif b == 0x23:
                    nl = buf.find(b"\n", pos)
                    if nl < 0 and not final:
                        break
                    used = (n if nl < 0 else nl + 1) - pos
                else:
                    self._in_header = False
                    continue
            elif b == 0xB5 and pos + 1 < n and buf[pos + 1] == 0x62:
                used = self._ubx(buf, pos, final, line)
            elif b == 0xB5 and pos + 1 >= n and not final:
                break
            elif b == 0xD3:
                used = self._rtcm(buf, pos, final, line)
            elif b >= 0x80:
                m = _NEXT_SYNC.search(buf, pos + 1)
                end = n if m is None else m.start()
                self._garbage(buf[pos:end], line, self._base + pos)
                used = end - pos
            else:
                m = _TEXT_END.search(buf, pos)
                if m is None:
                    if not final and n - pos < MAX_LINE:
                        break
                    end = n
                else:
                    end = m.start()
                if end - pos > MAX_LINE:
                    end = pos + MAX_LINE
                self.text_line(bytes(buf[pos:end]), line, self._base + pos)
                used = end - pos
                if end < n and buf[end] == 0x0A:
                    used += 1
            if used == 0:
                break
            line += buf.count(b"\n", pos, pos + used)
            pos += used
        if pos:
            del buf[:pos]
            self._base += pos
        self._line = line

    def scan_segment(self, seg: bytes, line_no: int, offset: int, *, final: bool) -> None:
        """Scan `seg` (whole lines at stream offset `offset`, holding no binary frame) as
        the stream would; used by the batch reader for lines with stray non-ASCII bytes."""
        self._buf = bytearray(seg)
        self._base = offset
        self._line = line_no
        self._scan(final=final)
        self._buf.clear()

    def _take(self) -> list[FixRow] | FixArray:
        """Fixes of the epochs the records decoded so far complete."""
        rows, self._records = self._records, []
        fixes = self.assembler.add_rows(rows)
        self.epochs += len(fixes)
        return fixes

    def _finish(self) -> list[FixRow] | FixArray:
        self._scan(final=True)
        self._end_garbage()
        parts = [self._take(), self.assembler.finish_rows()]
        self.epochs += len(parts[1])
        self._note_fallback()
        if not len(parts[0]):
            return parts[1]
        if not len(parts[1]):
            return parts[0]
        if isinstance(parts[0], list) and isinstance(parts[1], list):
            return parts[0] + parts[1]
        return FixArray.concat([_as_array(p) for p in parts])

    def _feed(self, data: bytes | bytearray | memoryview) -> list[FixRow] | FixArray:
        self.bytes_total += len(data)
        self._buf += data
        self._scan(final=False)
        if not self._records:
            return []
        fixes = self._take()
        self._note_fallback()
        return fixes

    def feed_array(self, data: bytes | bytearray | memoryview) -> FixArray:
        """Like `feed`, but returns the completed fixes as a FixArray."""
        return _as_array(self._feed(data))

    def flush_array(self) -> FixArray:
        """Like `flush`, as a FixArray."""
        return _as_array(self._finish())

    def _note_fallback(self) -> None:
        fb = self.assembler.used_fallback_day
        if fb is not None and not any(n.startswith("no date") for n in self.notes):
            day = np.datetime64(int(fb), "D")
            self.notes.append(NO_DATE_NOTE.format(day=day))

    def feed(self, data: bytes | bytearray | memoryview) -> list[dict[str, Any]]:
        """Add receiver bytes; return the epochs they completed (see class doc)."""
        return _as_dicts(self._feed(data))

    def flush(self) -> list[dict[str, Any]]:
        """End of stream (or of a burst): parse what is buffered, as if the stream ended
        there, and emit the pending epoch(s). Feeding may go on afterwards; a message of the
        flushed epoch's time arriving later then makes an epoch of its own."""
        return _as_dicts(self._finish())

    def report(self, fmt: str | None = None) -> InputReport:
        """An InputReport of everything decoded so far."""
        return InputReport(
            source=self.source,
            format=fmt or format_of(self.messages),
            bytes_total=self.bytes_total,
            epochs=self.epochs,
            messages=dict(self.messages),
            errors=dict(self.errors),
            error_examples=list(self.error_examples),
            notes=list(self.notes),
        )
