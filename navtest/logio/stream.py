"""Incremental receiver-byte decoding: NMEA + UBX + RTCM3 in one stream, any chunking.

`StreamDecoder` is what rover_agent runs on serial/TCP bytes and what the file readers run on
every receiver log (fed in large chunks). It splits the bytes into text lines (NMEA, parsed
all at once per chunk by `nmea.parse_lines`), UBX frames (0xB5 0x62) and RTCM3 frames (0xD3,
via navtest.rtcm), counts everything else, and hands the records, in stream order, to
`EpochAssembler`, which emits one fix per completed epoch.

Bad input never raises: it is counted per reason in `errors` (see docs/inputs.md), the first
examples are kept in `error_examples` with line and byte offset, and decoding goes on. What
is buffered stays bounded whatever arrives: a text line without an end is dropped once it is
longer than MAX_LINE (counted "line_too_long"), a '#' header comment is dropped as it
arrives, a frame waits for at most its declared length (UBX <= 8 kB, RTCM3 <= 1 kB), and an
epoch keeps at most MAX_EPOCH_RECORDS records (the rest counted "stuck_time": a receiver
repeating one time of day).
"""

from __future__ import annotations

import re
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from navtest import rtcm
from navtest.fixes import FixArray
from navtest.logio import ubx
from navtest.logio.nmea import LINE_TOO_LONG, MAX_LINE, parse_lines
from navtest.logio.records import (
    MS_PER_DAY,
    DayState,
    Records,
    assemble,
    concat_records,
    empty_records,
    epoch_starts,
    records_from_dicts,
    take_records,
)
from navtest.logio.report import MAX_EXAMPLES, InputReport, format_of

#: records one epoch may hold (real receivers send < 20 per epoch: GGA, RMC, GST, VTG, PVT..)
MAX_EPOCH_RECORDS = 64
_TEXT_END = re.compile(rb"[\n\x80-\xff]")
_NEXT_SYNC = re.compile(rb"[\n$\xb5\xd3]")
_WS = frozenset(b" \t\r\n\x00")

NO_DATE_NOTE = (
    "no date in the input (no RMC date, no NAV-PVT with validDate): times of day were placed "
    "on {day}"
)


def _skip_after_bad(buf: bytes, pos: int, total: int, final: bool, sync_len: int) -> int:
    """How many bytes to drop after a frame at pos failed its check: the whole frame when
    another frame or sentence starts right after it (its length was right, a payload byte
    was corrupted), else only the sync bytes, to resynchronise inside it. 0 = wait."""
    end = pos + total
    if len(buf) < end + 2 and not final:
        return 0
    if end >= len(buf):
        return total
    nxt = buf[end : end + 2]
    if nxt == ubx.SYNC or nxt[:1] in (b"$", b"\xd3"):
        return total
    return sync_len


def host_fallback_day(tod_ms: int) -> int:
    """The day (since 1970-01-01) that puts time of day `tod_ms` nearest to the host clock."""
    now_ms = int(time.time() * 1000)
    today = now_ms // MS_PER_DAY
    best = min((today - 1, today, today + 1), key=lambda d: abs(d * MS_PER_DAY + tod_ms - now_ms))
    return int(best)


class EpochAssembler:
    """Collects records (column tables, in stream order) and assembles completed epochs into
    fixes (see records.assemble).

    While no date is known, completed epochs are held (so that a date that arrives later
    places them, as a whole-file read does) up to `max_pending` epochs (None = no limit);
    beyond that they are placed with `fallback_day` (days since 1970-01-01, or a function of
    the first held epoch's time of day). An epoch keeps its first `max_epoch_records`
    records; `dropped` lists (offset of the first dropped record, number dropped) per epoch
    that overflowed, for the caller to report.
    """

    def __init__(
        self,
        max_pending: int | None = None,
        fallback_day: int | Callable[[int], int] = 0,
        max_epoch_records: int = MAX_EPOCH_RECORDS,
    ) -> None:
        self.max_pending = max_pending
        self.fallback_day = fallback_day
        self.max_epoch_records = max_epoch_records
        self.state = DayState()
        self.used_fallback_day: int | None = None
        self.dropped: list[tuple[int, int]] = []
        self._open = empty_records(0)  # records of the epoch still open
        self._held: list[Records] = []  # complete epochs waiting for a date
        self._held_epochs = 0

    def _fallback(self, first_tod_ms: int) -> int:
        if callable(self.fallback_day):
            return self.fallback_day(first_tod_ms)
        return self.fallback_day

    def _assemble(self, parts: list[Records]) -> FixArray:
        recs = parts[0] if len(parts) == 1 else concat_records(parts)
        fb = 0
        if self.state.day is None:
            tod = recs["tod_ms"][recs["tod_ms"] >= 0]
            fb = self._fallback(int(tod[0]) if tod.size else 0)
        fixes, self.state, used = assemble(recs, self.state, fallback_day=fb)
        if used and self.used_fallback_day is None:
            self.used_fallback_day = fb
        return fixes

    def _cap(self, pending: Records, starts: npt.NDArray[np.int64]) -> Records:
        """`pending` without the records beyond the first max_epoch_records of an epoch (and
        without records before the first epoch: they belong to none)."""
        n = pending["kind"].shape[0]
        if starts.size == 0:
            return take_records(pending, slice(0, 0))
        own_start = starts[np.maximum(np.searchsorted(starts, np.arange(n), side="right") - 1, 0)]
        rank = np.arange(n) - own_start
        over = rank >= self.max_epoch_records
        keep = (np.arange(n) >= starts[0]) & ~over
        if over.any():
            first = over & (rank == self.max_epoch_records)
            # an epoch already at its cap in the open part drops from its first new record
            if not first.any() or np.flatnonzero(over)[0] < np.flatnonzero(first)[0]:
                first[np.flatnonzero(over)[0]] = True
            for eid_start in np.flatnonzero(first).tolist():
                e = own_start[eid_start]
                k = int(np.count_nonzero(over & (own_start == e)))
                self.dropped.append((int(pending["offset"][eid_start]), k))
        if keep.all():
            return pending
        return take_records(pending, keep)

    def add(self, recs: Records) -> FixArray:
        """Add records (a column table, in stream order); return the fixes of epochs
        completed by them."""
        if recs["kind"].shape[0] == 0:
            return FixArray.empty(0)
        pending = concat_records([self._open, recs]) if self._open["kind"].size else recs
        starts = np.flatnonzero(epoch_starts(pending))
        if starts.size and (
            starts[0] > 0
            or np.diff(np.append(starts, pending["kind"].size)).max() > self.max_epoch_records
        ):
            pending = self._cap(pending, starts)
            starts = np.flatnonzero(epoch_starts(pending))
        if starts.size < 2:
            self._open = pending
            return FixArray.empty(0)
        last = int(starts[-1])
        complete = take_records(pending, slice(0, last))
        self._open = take_records(pending, slice(last, None))
        self._held.append(complete)
        self._held_epochs += int(starts.size) - 1
        if not (
            self.state.day is not None
            or bool((complete["day"] >= 0).any())
            or (self.max_pending is not None and self._held_epochs >= self.max_pending)
        ):
            return FixArray.empty(0)
        return self._assemble(self._take_held())

    def _take_held(self) -> list[Records]:
        held = self._held
        self._held, self._held_epochs = [], 0
        return held

    def finish(self) -> FixArray:
        """End of input: assemble whatever is left."""
        parts = [*self._take_held(), self._open]
        self._open = empty_records(0)
        parts = [p for p in parts if p["kind"].size]
        if not parts:
            return FixArray.empty(0)
        return self._assemble(parts)


class _Scan:
    """What one pass over the buffer found, in buffer positions: text spans to parse, binary
    messages and records, rejects, garbage pieces, and the positions that end a garbage run."""

    def __init__(self, data: bytes, base: int) -> None:
        self.data = data
        self.base = base
        self.span_a: list[int] = []
        self.span_b: list[int] = []
        self.records: list[dict[str, Any]] = []
        self.messages: Counter[str] = Counter()
        self.rej_pos: list[int] = []
        self.rej_reason: list[str] = []
        self.rej_text: list[str] = []
        self.g_pos: list[int] = []
        self.g_n: list[int] = []
        self.breaks: list[int] = []

    def text(self, a: int, b: int) -> None:
        self.span_a.append(a)
        self.span_b.append(b)

    def message(self, pos: int, name: str) -> None:
        self.messages[name] += 1
        self.breaks.append(pos)

    def reject(self, pos: int, reason: str, text: str) -> None:
        self.rej_pos.append(pos)
        self.rej_reason.append(reason)
        self.rej_text.append(text)

    def garbage(self, pos: int, data: bytes) -> None:
        k = len(data.translate(None, bytes(_WS)))
        if k:
            self.g_pos.append(pos)
            self.g_n.append(k)


def _as_dicts(fixes: FixArray) -> list[dict[str, Any]]:
    return [fixes.record(i) for i in range(len(fixes))]


class StreamDecoder:
    """Receiver bytes (NMEA / UBX / RTCM3, any chunking) -> fixes, one per epoch.

    `feed(data)` returns the epochs completed so far as dicts keyed by FixArray column names
    (None = missing); `flush()` ends the stream and returns the last epoch (`feed_array` /
    `flush_array`: the same as a FixArray). An epoch is complete when a message of a later
    time arrives, so a fix is emitted one message late.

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
        self._in_comment = False  # inside a '#' header line
        self._skip_line = False  # inside a text line already rejected as too long
        self._garbage_start = -1  # an open run of garbage: its offset, line, bytes
        self._garbage_line = 0
        self._garbage_n = 0

    @property
    def buffered_bytes(self) -> int:
        """Bytes held waiting for the rest of a line or frame (bounded: see module doc)."""
        return len(self._buf)

    @property
    def open_records(self) -> int:
        """Records of the epoch still open (at most MAX_EPOCH_RECORDS)."""
        return int(self.assembler._open["kind"].shape[0])

    # -- error bookkeeping ----------------------------------------------------------------
    def _example(self, text: str) -> None:
        self.last_error = text
        if len(self.error_examples) < MAX_EXAMPLES:
            self.error_examples.append(text)

    def _end_garbage(self) -> None:
        if self._garbage_n:
            where = f"{self.source}:{self._garbage_line}@byte {self._garbage_start}"
            self._example(
                f"{where}: garbage_bytes: {self._garbage_n} byte(s) outside any NMEA sentence, "
                "UBX or RTCM3 frame skipped"
            )
            self._garbage_n = 0

    # -- binary frames --------------------------------------------------------------------
    def _ubx(self, sc: _Scan, pos: int, final: bool) -> int:
        """Try a UBX frame at pos. Returns bytes consumed, or 0 to wait for more data."""
        buf = sc.data
        n = len(buf)
        if n - pos < 6:
            if not final:
                return 0
            sc.reject(pos, "truncated", f"stream ended inside a UBX header ({n - pos} bytes)")
            return n - pos
        length = buf[pos + 4] | (buf[pos + 5] << 8)
        cls, mid = buf[pos + 2], buf[pos + 3]
        name = ubx.name_of(cls, mid)
        if length > ubx.MAX_PAYLOAD:
            sc.reject(
                pos,
                "bad_ubx_length",
                f"{name} header claims a {length}-byte payload (at most {ubx.MAX_PAYLOAD}); "
                "skipped the sync bytes",
            )
            return 2
        total = 8 + length
        if n - pos < total:
            if not final:
                return 0
            sc.reject(pos, "truncated", f"stream ended inside {name} ({n - pos} of {total} bytes)")
            return 2
        frame = buf[pos : pos + total]
        ck = ubx.checksum(frame[2:-2])
        if ck != frame[-2:]:
            skip = _skip_after_bad(buf, pos, total, final, 2)
            if skip == 0:
                return 0
            sc.reject(
                pos,
                "bad_ubx_checksum",
                f"{name} checksum {frame[-2:].hex()}, computed {ck.hex()}; dropped "
                + ("the frame" if skip == total else "2 bytes, resynchronising"),
            )
            return skip
        sc.message(pos, name)
        if (cls, mid) == (0x01, 0x07):
            try:
                rec = ubx.parse_nav_pvt(frame[6:-2])
            except ValueError as e:
                sc.reject(pos, "bad_field", str(e))
            else:
                if rec is not None:
                    rec["offset"] = self._base + pos
                    sc.records.append(rec)
                else:
                    self.errors["no_time"] += 1
        return total

    def _rtcm(self, sc: _Scan, pos: int, final: bool) -> int:
        """Try an RTCM3 frame at pos. Returns bytes consumed, or 0 to wait for more data."""
        buf = sc.data
        n = len(buf)
        if n - pos < rtcm.HEADER_LEN:
            if not final:
                return 0
            sc.garbage(pos, buf[pos:])
            return n - pos
        if buf[pos + 1] & 0xFC:
            # not an RTCM3 header: a stray 0xD3 byte
            sc.garbage(pos, buf[pos : pos + 1])
            return 1
        length = ((buf[pos + 1] & 0x03) << 8) | buf[pos + 2]
        total = rtcm.HEADER_LEN + length + rtcm.CRC_LEN
        if n - pos < total:
            if not final:
                return 0
            sc.reject(
                pos, "truncated", f"stream ended inside an RTCM3 frame ({n - pos} of {total} bytes)"
            )
            return 1
        frame = buf[pos : pos + total]
        if rtcm.crc24q(frame) != 0:
            skip = _skip_after_bad(buf, pos, total, final, 1)
            if skip == 0:
                return 0
            mt = rtcm.message_type(frame[3:-3])
            sc.reject(
                pos,
                "bad_crc",
                f"RTCM3 frame (type {mt}, {length}-byte payload) fails CRC-24Q; dropped "
                + ("the frame" if skip == total else "1 byte, resynchronising"),
            )
            return skip
        sc.message(pos, f"RTCM3-{rtcm.message_type(frame[3:-3])}")
        return total

    # -- main loop ------------------------------------------------------------------------
    def _scan(self, final: bool) -> FixArray:
        """Decode what the buffer holds (all of it when `final`); return completed fixes."""
        data = bytes(self._buf)
        n = len(data)
        sc = _Scan(data, self._base)
        # positions of the bytes >= 0x80 (none in NMEA text: then no search at all)
        highs = (
            None if data.isascii() else np.flatnonzero(np.frombuffer(data, dtype=np.uint8) >= 0x80)
        )
        pos = 0
        while pos < n:
            if self._skip_line:
                m = _TEXT_END.search(data, pos)
                if m is None:
                    pos = n
                    break
                pos = m.start() + (data[m.start()] == 0x0A)
                self._skip_line = False
                continue
            b = data[pos]
            if self._in_header:
                # '#' comment lines (gpsd logs) and blank lines before the data are skipped
                if self._in_comment:
                    nl = data.find(b"\n", pos)
                    if nl < 0:
                        pos = n
                        break
                    pos = nl + 1
                    self._in_comment = False
                    continue
                if b in _WS:
                    pos += 1
                    continue
                if b == 0x23:
                    self._in_comment = True
                    pos += 1
                    continue
                self._in_header = False
            if b == 0xB5 and pos + 1 < n and data[pos + 1] == 0x62:
                used = self._ubx(sc, pos, final)
            elif b == 0xB5 and pos + 1 >= n and not final:
                break
            elif b == 0xD3:
                used = self._rtcm(sc, pos, final)
            elif b >= 0x80:
                m = _NEXT_SYNC.search(data, pos + 1)
                end = n if m is None else m.start()
                sc.garbage(pos, data[pos:end])
                used = end - pos
            else:
                # a run of text up to the next byte >= 0x80; unless final, only whole lines
                end = n
                if highs is not None:
                    k = int(np.searchsorted(highs, pos))
                    end = int(highs[k]) if k < highs.size else n
                if end == n and not final:
                    nl = data.rfind(b"\n", pos, n)
                    if nl < 0:
                        if n - pos <= MAX_LINE:
                            break  # wait for the rest of the line
                        sc.reject(
                            pos,
                            "line_too_long",
                            LINE_TOO_LONG,
                        )
                        self._skip_line = True
                        pos = n
                        break
                    end = nl + 1
                sc.text(pos, end)
                used = end - pos
            if used == 0:
                break
            pos += used
        if final:
            self._in_comment = self._skip_line = False
        fixes = self._book(sc, pos)
        if pos:
            del self._buf[:pos]
            self._base += pos
            self._line += data.count(b"\n", 0, pos)
        return fixes

    def _book(self, sc: _Scan, consumed: int) -> FixArray:
        """Parse the text of a scan, count and report everything, assemble its records."""
        arr = np.frombuffer(sc.data, dtype=np.uint8)
        nls = np.flatnonzero(arr[:consumed] == 10)
        tables: list[Records] = []
        g_pos = [np.asarray(sc.g_pos, dtype=np.int64)]
        g_n = [np.asarray(sc.g_n, dtype=np.int64)]
        breaks = [np.asarray(sc.breaks, dtype=np.int64)]
        rej_pos, rej_reason, rej_text = sc.rej_pos, sc.rej_reason, sc.rej_text
        if sc.span_a:
            sa = np.asarray(sc.span_a, dtype=np.int64)
            sb = np.asarray(sc.span_b, dtype=np.int64)
            si = np.searchsorted(sa, nls, side="right") - 1
            nl_in = nls[(si >= 0) & (nls < sb[np.maximum(si, 0)])]
            starts = np.sort(np.concatenate((sa, nl_in + 1)))
            ends = np.sort(np.concatenate((nl_in, sb)))
            keep = ends > starts
            tp = parse_lines(arr, starts[keep], ends[keep])
            for k, v in tp.messages.items():
                self.messages[k] += v
            if tp.records["kind"].size:
                tp.records["offset"] += self._base
                tables.append(tp.records)
            g_pos.append(tp.garbage_pos)
            g_n.append(tp.garbage_bytes)
            breaks.append(tp.sentence_pos)
            if tp.reject_pos:
                rej_pos = rej_pos + tp.reject_pos
                rej_reason = rej_reason + tp.reject_reason
                rej_text = rej_text + tp.reject_text
        for k, v in sc.messages.items():
            self.messages[k] += v
        if sc.records:
            tables.append(records_from_dicts(sc.records))
        # reports, in stream order: rejects, and runs of garbage (a run ends at a message)
        gp, gn = np.concatenate(g_pos), np.concatenate(g_n)
        br = np.sort(np.concatenate([*breaks, np.asarray(rej_pos, dtype=np.int64)]))
        events: list[tuple[int, int, str, str]] = []  # (pos, order, reason, text)
        for i in sorted(range(len(rej_pos)), key=rej_pos.__getitem__):
            events.append((rej_pos[i], 1, rej_reason[i], rej_text[i]))
        if gp.size:
            order = np.argsort(gp, kind="stable")
            gp, gn = gp[order], gn[order]
            self.errors["garbage_bytes"] += int(gn.sum())
            run = np.searchsorted(br, gp)
            newrun = np.ones(gp.size, dtype=bool)
            newrun[1:] = run[1:] != run[:-1]
            heads = np.flatnonzero(newrun)
            totals = np.add.reduceat(gn, heads)
            for h, tot in zip(heads.tolist(), totals.tolist(), strict=True):
                events.append((int(gp[h]), 0, "", str(tot)))
        events.sort(key=lambda e: (e[0], e[1]))
        # a run of garbage goes on while no message lies between its pieces (a run left open
        # at the end of the previous scan has seen no message of this one yet: 0)
        last_r: int | None = 0 if self._garbage_n else None
        for p, kind, reason, text in events:
            if kind == 0:
                r = int(np.searchsorted(br, p))
                if not (self._garbage_n and last_r is not None and r == last_r):
                    self._end_garbage()
                    self._garbage_start = self._base + p
                    self._garbage_line = self._line + int(np.searchsorted(nls, p))
                self._garbage_n += int(text)
                last_r = r
                continue
            self._end_garbage()
            last_r = None
            self.errors[reason] += 1
            line = self._line + int(np.searchsorted(nls, p))
            self._example(f"{self.source}:{line}@byte {self._base + p}: {reason}: {text}")
        if self._garbage_n and last_r is not None and br.size > last_r:
            self._end_garbage()
        if not tables:
            return FixArray.empty(0)
        recs = tables[0] if len(tables) == 1 else concat_records(tables)
        if len(tables) > 1:
            recs = take_records(recs, np.argsort(recs["offset"], kind="stable"))
        fixes = self.assembler.add(recs)
        self._report_dropped()
        return fixes

    def _report_dropped(self) -> None:
        for off, k in self.assembler.dropped:
            self.errors["stuck_time"] += k
            self._example(
                f"{self.source}:@byte {off}: stuck_time: {k} message(s) beyond "
                f"{self.assembler.max_epoch_records} with one time of day dropped"
            )
        self.assembler.dropped.clear()

    def _finish(self) -> FixArray:
        a = self._scan(final=True)
        self._end_garbage()
        b = self.assembler.finish()
        self._report_dropped()
        self._note_fallback()
        fixes = FixArray.concat([a, b]) if len(a) and len(b) else (a if len(a) else b)
        self.epochs += len(fixes)
        return fixes

    def _feed(self, data: bytes | bytearray | memoryview) -> FixArray:
        self.bytes_total += len(data)
        self._buf += data
        fixes = self._scan(final=False)
        self.epochs += len(fixes)
        if len(fixes):
            self._note_fallback()
        return fixes

    def feed_array(self, data: bytes | bytearray | memoryview) -> FixArray:
        """Like `feed`, but returns the completed fixes as a FixArray."""
        return self._feed(data)

    def flush_array(self) -> FixArray:
        """Like `flush`, as a FixArray."""
        return self._finish()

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
