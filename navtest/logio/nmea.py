r"""NMEA 0183: the one sentence parser (vectorised, for files and live streams) and the writer.

`parse_lines(buf, starts, ends)` parses the text lines buf[starts[i]:ends[i]] (no line end,
no byte >= 0x80) at once with numpy and returns a `TextParse`: the records of the GGA, RMC,
VTG and GST sentences (see records.py), the count per sentence type, each rejected sentence
with its reason and position, and the pieces of text outside any sentence. The batch reader
and the live StreamDecoder both call it (the stream on what each chunk completes), so a file
and a stream cut anywhere give the same records.

Rules (the reason counted for a reject in brackets): a sentence runs from '$' to the next '$'
or the line end, trailing spaces/tabs/CR/NUL removed; it ends in '*hh' [truncated]; its
address is 3-10 of [A-Z0-9] [bad_header]; the XOR of the bytes between '$' and '*' is hh
[bad_checksum]. Standard types we take nothing from are counted; others are rejected
[unknown_sentence, proprietary_sentence]. GGA/RMC/VTG/GST fields: numbers are
``[+-]?(\d+\.?\d*|\.\d+)`` of at most 24 characters, an empty field is missing; time
hhmmss[.ss] < 24 h, (d)ddmm.mm with minutes < 60 and |lat| <= 90, |lon| <= 180, hemisphere
N/S/E/W, |altitude| and |geoid separation| <= 100 km, quality 0..9, satellites 0..32767, ddmmyy a calendar date [bad_field]. A line longer
than MAX_LINE is rejected whole [line_too_long].

`nmea_epochs(fixes, ...)` writes GGA (+ RMC, GST) sentences of fixes: the one NMEA writer
(simulated receivers, synthetic logs, the GGA a base station sends to a caster).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from navtest.fixes import FixArray
from navtest.logio.records import (
    K_GGA,
    K_GST,
    K_RMC,
    K_VTG,
    Records,
    days_from_civil,
    empty_records,
)

KNOT_MPS = 1852.0 / 3600.0
KMH_MPS = 1.0 / 3.6
#: the largest |altitude| or |geoid separation| a GGA may give (m)
MAX_HEIGHT_M = 100_000.0
#: a text line longer than this is rejected whole (real sentences are < 100 bytes)
MAX_LINE = 4096
LINE_TOO_LONG = f"a text line longer than {MAX_LINE} bytes skipped to its end"

_NUM_RE = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)\Z")

#: standard sentence formatters we recognise but take nothing from (counted in messages)
KNOWN_UNUSED = frozenset(
    [
        "GSA",
        "GSV",
        "GLL",
        "ZDA",
        "TXT",
        "GNS",
        "GBS",
        "GRS",
        "DTM",
        "VLW",
        "THS",
        "HDT",
        "ROT",
        "RMB",
        "RMA",
        "ALM",
        "GBQ",
        "GLQ",
        "GNQ",
        "GPQ",
        "VHW",
        "MWV",
        "DBT",
        "DPT",
        "HDG",
        "HDM",
        "MTW",
        "XTE",
        "APB",
        "BOD",
        "BWC",
        "RTE",
        "WPL",
        "AAM",
        "GFA",
        "RLM",
    ]
)
USED = frozenset(("GGA", "RMC", "VTG", "GST"))

# RMC/GNS mode indicator -> GGA quality code
_MODE_QUALITY = {b"A": 1, b"D": 2, b"P": 2, b"R": 4, b"F": 5, b"E": 6, b"M": 7, b"S": 8, b"N": 0}
# GGA quality code -> RMC mode indicator (the writer)
_QUALITY_MODE = "NADARFEMSD"

# Days in each month (leap February allowed; validated against the year below).
_MDAYS = (31, 29, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31)

_WS = np.zeros(256, dtype=bool)
_WS[list(b" \t\r\n\x00")] = True
_STRIP = np.zeros(256, dtype=bool)
_STRIP[list(b" \t\r\x00")] = True
_ADDR_OK = np.zeros(256, dtype=bool)
_ADDR_OK[list(b"ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789")] = True
_HEXVAL = np.full(256, 255, dtype=np.int16)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEXVAL[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEXVAL[_c] = 10 + _i


def _code(name: bytes) -> int:
    return (name[0] << 16) | (name[1] << 8) | name[2]


_USED_CODE = {_code(n.encode()): n for n in USED}
_UNUSED_CODES = np.array(sorted(_code(n.encode()) for n in KNOWN_UNUSED), dtype=np.int64)
_CODE_NAMES = {_code(n.encode()): n for n in KNOWN_UNUSED | USED}


def xor_checksum(data: bytes) -> int:
    """XOR of all bytes of `data` (the NMEA checksum of what lies between '$' and '*')."""
    a = np.frombuffer(data, dtype=np.uint8)
    return int(np.bitwise_xor.reduce(a)) if a.size else 0


@dataclass
class TextParse:
    """What `parse_lines` found. Positions are indices into the parsed buffer.

    records: one row per GGA/RMC/VTG/GST sentence, in buffer order ("offset": its '$');
    messages: count per sentence type taken (used or known-unused);
    reject_pos/reject_reason/reject_text: each rejected sentence or line, in buffer order;
    garbage_pos/garbage_bytes: pieces of text outside sentences (non-blank bytes counted);
    sentence_pos: positions of every sentence, taken or rejected (these end a garbage run).
    """

    records: Records
    messages: dict[str, int] = field(default_factory=dict)
    reject_pos: list[int] = field(default_factory=list)
    reject_reason: list[str] = field(default_factory=list)
    reject_text: list[str] = field(default_factory=list)
    garbage_pos: npt.NDArray[np.int64] = field(default_factory=lambda: np.empty(0, np.int64))
    garbage_bytes: npt.NDArray[np.int64] = field(default_factory=lambda: np.empty(0, np.int64))
    sentence_pos: npt.NDArray[np.int64] = field(default_factory=lambda: np.empty(0, np.int64))


#: widest numeric field accepted (real receivers write < 16 characters); wider is bad_field
_WIDTH = 24


_NOT_NUMERIC = np.ones(256, dtype=bool)
_NOT_NUMERIC[list(b"0123456789.+-")] = False


def _by_length(
    length: npt.NDArray[np.int64], lengths: tuple[int, ...] | None = None
) -> list[tuple[int, npt.NDArray[np.int64]]]:
    """[(l, rows whose field is l bytes long)] for l in 1.._WIDTH (or in `lengths`)."""
    ln = np.minimum(length, _WIDTH + 1).astype(np.int16)
    order = np.argsort(ln, kind="stable")  # radix sort for int16: O(m)
    counts = np.bincount(ln, minlength=_WIDTH + 2)
    ends = np.cumsum(counts)
    out = []
    for w in lengths or range(1, _WIDTH + 1):
        if counts[w]:
            out.append((w, order[ends[w] - counts[w] : ends[w]]))
    return out


def _windows(buf: npt.NDArray[np.uint8], width: int) -> npt.NDArray[np.uint8]:
    """All `width`-byte windows of buf as a (len, width) view (no copy)."""
    padded = buf if buf.shape[0] >= width else np.concatenate((buf, np.zeros(width, np.uint8)))
    n = padded.shape[0] - width + 1
    st = padded.strides[0]
    return np.lib.stride_tricks.as_strided(padded, (n, width), (st, st), writeable=False)


def _member(values: npt.NDArray[np.int64], table: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """values in `table` (sorted, non-empty): np.isin without its set-up cost."""
    i = np.minimum(np.searchsorted(table, values), table.shape[0] - 1)
    return np.asarray(table[i] == values)


def _field_matrix(
    buf: npt.NDArray[np.uint8], start: npt.NDArray[np.int64], length: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Parse fields buf[start:start+length] as numbers. Returns (values, ok); empty -> NaN,
    ok False where the text is not `_NUM_RE`-valid (or wider than `_WIDTH`)."""
    m = start.shape[0]
    vals = np.full(m, np.nan)
    ok = length <= _WIDTH
    # Rows grouped by field length: each group is one row gather from a sliding-window view
    # and one string->float conversion, with no padding to mask.
    for width, rows in _by_length(length):
        mat = _windows(buf, width)[start[rows]]
        # Restricted to [0-9.+-], numpy's string->float accepts exactly what _NUM_RE
        # accepts (exponents, inf, nan, '_' all need other characters).
        bad = _NOT_NUMERIC[mat].any(axis=1)
        if bad.any():
            ok[rows[bad]] = False
            rows, mat = rows[~bad], mat[~bad]
        strs = np.ascontiguousarray(mat).view(f"S{width}").reshape(-1)
        try:
            vals[rows] = strs.astype(np.float64)
        except ValueError:
            # some field is malformed ("1.2.3", "-"): find which, the slow way
            for r, text in zip(rows.tolist(), strs.tolist(), strict=True):
                if _NUM_RE.match(text) is None:
                    ok[r] = False
                else:
                    vals[r] = float(text)
    return vals, ok


def _digits_tod(
    buf: npt.NDArray[np.uint8], start: npt.NDArray[np.int64], length: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Time of day (ms) of hhmmss[.f[f[f]]] fields by digit arithmetic; other shapes
    through the float route (up to 3 decimals the value is a whole number of ms, so both
    routes round alike). ok False for an empty or invalid time."""
    tod = np.full(start.shape[0], -1, dtype=np.int64)
    done = np.zeros(start.shape[0], dtype=bool)
    for width, rows in _by_length(length, (6, 7, 8, 9, 10)):
        d = _windows(buf, width)[start[rows]].astype(np.int64) - 48
        digit = (d >= 0) & (d <= 9)
        good = digit[:, :6].all(axis=1)
        frac = np.zeros(rows.shape[0], dtype=np.int64)
        if width > 6:
            good &= d[:, 6] == ord(".") - 48
            if width > 7:
                good &= digit[:, 7:].all(axis=1)
                for col in range(7, width):
                    frac += d[:, col] * (100, 10, 1)[col - 7]
        hh = d[:, 0] * 10 + d[:, 1]
        mm = d[:, 2] * 10 + d[:, 3]
        ss = d[:, 4] * 10 + d[:, 5]
        good &= (hh < 24) & (mm < 60) & (ss <= 60)
        r = rows[good]
        tod[r] = ((hh[good] * 60 + mm[good]) * 60 + ss[good]) * 1000 + frac[good]
        done[r] = True
    rest = np.flatnonzero(~done)
    ok = done.copy()
    if rest.size:
        v, k = _field_matrix(buf, start[rest], length[rest])
        t, k2 = _fast_tod(v)
        tod[rest] = t
        ok[rest] = k & k2 & ~np.isnan(v)
    return tod, ok


def _digits_count(
    buf: npt.NDArray[np.uint8], start: npt.NDArray[np.int64], length: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Small counts (1-2 digit fields) by digit arithmetic, the rest through the float
    route. Returns (values with NaN for empty, ok) like `_field_matrix`."""
    vals = np.full(start.shape[0], np.nan)
    done = length == 0
    for width, rows in _by_length(length, (1, 2)):
        d = _windows(buf, width)[start[rows]].astype(np.int64) - 48
        good = ((d >= 0) & (d <= 9)).all(axis=1)
        v = d[:, 0] if width == 1 else d[:, 0] * 10 + d[:, 1]
        vals[rows[good]] = v[good]
        done[rows[good]] = True
    ok = done.copy()
    rest = np.flatnonzero(~done)
    if rest.size:
        v2, k = _field_matrix(buf, start[rest], length[rest])
        vals[rest] = v2
        ok[rest] = k
    return vals, ok


def _fast_tod(v: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    hh = np.floor(v / 10000.0)
    mm = np.floor((v - hh * 10000.0) / 100.0)
    ss = v - hh * 10000.0 - mm * 100.0
    ok = (v >= 0) & (hh < 24) & (mm < 60) & (ss < 61.0)
    ms = np.rint(hh * 3_600_000.0 + mm * 60_000.0 + ss * 1000.0)
    return np.where(ok, ms, -1).astype(np.int64), ok


def _fast_coord(
    v: npt.NDArray[np.float64], hemi: npt.NDArray[np.uint8], neg: int, pos: int, limit: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    deg = np.floor(v / 100.0)
    minutes = v - deg * 100.0
    out = deg + minutes / 60.0
    isnan = np.isnan(v)
    ok = isnan | ((v >= 0) & (minutes < 60.0) & (out <= limit) & ((hemi == neg) | (hemi == pos)))
    return np.where(hemi == neg, -out, out), ok


def _fold8(x: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint8]:
    """XOR of the 8 bytes of each uint64."""
    x = x ^ (x >> np.uint64(32))
    x = x ^ (x >> np.uint64(16))
    x = x ^ (x >> np.uint64(8))
    return (x & np.uint64(0xFF)).astype(np.uint8)


def _xor_ranges(
    buf: npt.NDArray[np.uint8], a: npt.NDArray[np.int64], b: npt.NDArray[np.int64]
) -> npt.NDArray[np.uint8]:
    """XOR of the bytes buf[a[i]:b[i]] for each i (a <= b), vectorised.

    One prefix-XOR over 8-byte words (8x fewer elements than over bytes), then per range
    the two partial words at its ends.
    """
    n = buf.shape[0]
    pad = (-n) % 8
    words = np.concatenate((buf, np.zeros(pad + 8, np.uint8))).view(np.uint64)
    pref = np.empty(words.shape[0] + 1, dtype=np.uint64)
    pref[0] = 0
    np.bitwise_xor.accumulate(words, out=pref[1:])
    # masks keeping the low k bytes of a little-endian word, k = 0..7
    low = np.array([(1 << (8 * k)) - 1 for k in range(8)], dtype=np.uint64)

    def prefix(i: npt.NDArray[np.int64]) -> npt.NDArray[np.uint8]:
        """XOR of buf[0:i]."""
        w = i >> 3
        part = words[w] & low[i & 7]
        if np.little_endian:
            return _fold8(pref[w] ^ part)
        raise NotImplementedError("big-endian hosts")  # pragma: no cover

    return prefix(b) ^ prefix(a)


def _rstrip(
    buf: npt.NDArray[np.uint8], lo: npt.NDArray[np.int64], hi: npt.NDArray[np.int64]
) -> npt.NDArray[np.int64]:
    """hi moved back over trailing spaces/tabs/CR/NUL, not below lo + 1 (linear: each pass
    works only on the segments still ending in such a byte)."""
    hi = hi.copy()
    idx = np.flatnonzero(hi > lo + 1)
    while idx.size:
        idx = idx[_STRIP[buf[hi[idx] - 1]]]
        hi[idx] -= 1
        idx = idx[hi[idx] > lo[idx] + 1]
    return hi


class _Rejects:
    """Rejected sentences of one parse, in no particular order (sorted at the end)."""

    def __init__(self, buf: npt.NDArray[np.uint8]) -> None:
        self.buf = buf
        self.pos: list[int] = []
        self.reason: list[str] = []
        self.text: list[str] = []

    def snippet(self, a: int, b: int) -> bytes:
        return self.buf[a : min(b, a + 40)].tobytes()

    def add(self, pos: int, reason: str, text: str) -> None:
        self.pos.append(pos)
        self.reason.append(reason)
        self.text.append(text)


def parse_lines(
    buf: npt.NDArray[np.uint8], starts: npt.NDArray[np.int64], ends: npt.NDArray[np.int64]
) -> TextParse:
    """Parse the text lines buf[starts[i]:ends[i]] (ascending, disjoint, no b"\\n", no byte
    >= 0x80). Returns a TextParse (see the module doc for the rules and reasons)."""
    rej = _Rejects(buf)
    starts = np.asarray(starts, dtype=np.int64)
    ends = np.asarray(ends, dtype=np.int64)
    too_long = np.flatnonzero(ends - starts > MAX_LINE)
    for i in too_long.tolist():
        rej.add(int(starts[i]), "line_too_long", LINE_TOO_LONG)
    if too_long.size:
        keep = ends - starts <= MAX_LINE
        starts, ends = starts[keep], ends[keep]
    n_lines = starts.shape[0]
    if n_lines == 0:
        return _result(empty_records(0), {}, rej, np.empty(0, np.int64), *_no_garbage())
    # -- sentences: '$' up to the next '$' of the line or its end --------------------------
    dpos = np.flatnonzero(buf == 36).astype(np.int64)
    li = np.searchsorted(starts, dpos, side="right") - 1
    inside = li >= 0
    inside[inside] = dpos[inside] < ends[li[inside]]
    dpos, li = dpos[inside], li[inside]
    seg_end = ends[li]
    if dpos.size > 1:
        same = li[1:] == li[:-1]
        seg_end[:-1][same] = dpos[1:][same]
    # -- garbage: text of a line before its first sentence ---------------------------------
    pre_end = ends.copy()
    if dpos.size:
        first = np.ones(dpos.size, dtype=bool)
        first[1:] = li[1:] != li[:-1]
        pre_end[li[first]] = dpos[first]
    g_lines = np.flatnonzero(pre_end > starts)
    g_pos = starts[g_lines]
    g_n = np.zeros(g_lines.size, dtype=np.int64)
    if g_lines.size:
        nonblank = np.concatenate(([0], np.cumsum(~_WS[buf], dtype=np.int64)))
        g_n = nonblank[pre_end[g_lines]] - nonblank[g_pos]
        keep_g = g_n > 0
        g_pos, g_n = g_pos[keep_g], g_n[keep_g]
    if dpos.size == 0:
        return _result(empty_records(0), {}, rej, dpos, g_pos, g_n)
    seg_end = _rstrip(buf, dpos, seg_end)
    L = buf.shape[0]
    # -- framing: '*hh' at the end -----------------------------------------------------------
    spos = np.flatnonzero(buf == 42).astype(np.int64)
    k = np.searchsorted(spos, seg_end) - 1
    star = np.where(k >= 0, spos[np.maximum(k, 0)] if spos.size else -1, -1)
    star = np.where(star > dpos, star, -1)
    ok = np.ones(dpos.size, dtype=bool)
    bad = (star < 0) | (seg_end - star < 3)
    for j in np.flatnonzero(bad).tolist():
        a = int(dpos[j])
        rej.add(a, "truncated", f"no '*hh' checksum at the end: {rej.snippet(a, seg_end[j])!r}...")
    ok &= ~bad
    h1 = _HEXVAL[buf[np.clip(star + 1, 0, L - 1)]]
    h2 = _HEXVAL[buf[np.clip(star + 2, 0, L - 1)]]
    bad = ok & ((seg_end - star != 3) | (h1 > 15) | (h2 > 15))
    for j in np.flatnonzero(bad).tolist():
        tail = buf[star[j] + 1 : min(seg_end[j], star[j] + 9)].tobytes()
        rej.add(int(dpos[j]), "truncated", f"checksum {tail!r} is not two hex digits")
    ok &= ~bad
    # -- address: up to the first comma (or the '*') ---------------------------------------
    cpos = np.flatnonzero(buf == 44).astype(np.int64)
    kc = np.searchsorted(cpos, dpos)
    fc = (
        np.where(kc < cpos.size, cpos[np.minimum(kc, max(cpos.size - 1, 0))], L)
        if cpos.size
        else np.full(dpos.size, L)
    )
    addr_end = np.where((star >= 0) & (fc > star), star, fc)
    addr_len = addr_end - dpos - 1
    col = np.arange(1, 11)
    chars = buf[np.minimum(dpos[:, None] + col, L - 1)]
    addr_chars_ok = np.asarray((_ADDR_OK[chars] | (col > addr_len[:, None])).all(axis=1))
    bad = ok & ((addr_len < 3) | (addr_len > 10) | ~addr_chars_ok)
    for j in np.flatnonzero(bad).tolist():
        addr = buf[dpos[j] + 1 : min(addr_end[j], dpos[j] + 13)].tobytes()
        rej.add(int(dpos[j]), "bad_header", f"address {addr!r} is not an NMEA talker+type")
    ok &= ~bad
    # -- checksum ----------------------------------------------------------------------------
    got = _xor_ranges(buf, dpos + 1, np.maximum(star, dpos + 1))
    bad = ok & ((h1 * 16 + h2) != got)
    for j in np.flatnonzero(bad).tolist():
        a = int(dpos[j])
        rej.add(
            a,
            "bad_checksum",
            f"checksum *{buf[star[j] + 1 : star[j] + 3].tobytes().decode('ascii', 'replace')}, "
            f"computed *{int(got[j]):02X}: {rej.snippet(a, seg_end[j])!r}",
        )
    ok &= ~bad
    # -- sentence type -----------------------------------------------------------------------
    proprietary = buf[np.minimum(dpos + 1, L - 1)] == 80
    fmt_at = np.where((addr_len == 5) & ~proprietary, dpos + 3, dpos + 1)
    three = ok & ~proprietary & ((addr_len == 5) | (addr_len == 3))
    code = np.full(dpos.size, -1, dtype=np.int64)
    t = np.flatnonzero(three)
    code[t] = (
        buf[fmt_at[t]].astype(np.int64) << 16
        | buf[fmt_at[t] + 1].astype(np.int64) << 8
        | buf[fmt_at[t] + 2].astype(np.int64)
    )
    messages: dict[str, int] = {}
    unused = three & _member(code, _UNUSED_CODES)
    if unused.any():
        codes, counts = np.unique(code[unused], return_counts=True)
        for c, m in zip(codes.tolist(), counts.tolist(), strict=True):
            messages[_CODE_NAMES[c]] = m
    other = ok & ~unused & ~_member(code, _TAKEN_CODES)
    for j in np.flatnonzero(other).tolist():
        a = int(dpos[j])
        address = buf[a + 1 : addr_end[j]].tobytes().decode("ascii")
        if proprietary[j]:
            rej.add(a, "proprietary_sentence", f"proprietary sentence ${address}")
        else:
            fmt = address[2:] if len(address) == 5 else address
            rej.add(a, "unknown_sentence", f"unknown sentence type {fmt!r}")
    # -- the sentences we take: one table, in buffer order ---------------------------------
    take = np.flatnonzero(ok & _member(code, _TAKEN_CODES))
    records = empty_records(0)
    if take.size:
        kind = _KIND_OF[np.searchsorted(_TAKEN_CODES, code[take])]
        n_fields = np.searchsorted(cpos, star[take]) - kc[take]
        records = _take(buf, cpos, kc[take], n_fields, star[take], dpos[take], kind, rej)
        names, counts = np.unique(records["kind"], return_counts=True)
        for k, cnt in zip(names.tolist(), counts.tolist(), strict=True):
            messages[_KIND_NAME[k]] = cnt
    return _result(records, messages, rej, dpos, g_pos, g_n)


def _no_garbage() -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    return np.empty(0, np.int64), np.empty(0, np.int64)


def _result(
    records: Records,
    messages: dict[str, int],
    rej: _Rejects,
    sentence_pos: npt.NDArray[np.int64],
    g_pos: npt.NDArray[np.int64],
    g_n: npt.NDArray[np.int64],
) -> TextParse:
    order = sorted(range(len(rej.pos)), key=rej.pos.__getitem__)
    return TextParse(
        records=records,
        messages=messages,
        reject_pos=[rej.pos[i] for i in order],
        reject_reason=[rej.reason[i] for i in order],
        reject_text=[rej.text[i] for i in order],
        garbage_pos=np.asarray(g_pos, dtype=np.int64),
        garbage_bytes=np.asarray(g_n, dtype=np.int64),
        sentence_pos=np.asarray(sentence_pos, dtype=np.int64),
    )


_KIND_NAME = {K_GGA: "GGA", K_RMC: "RMC", K_VTG: "VTG", K_GST: "GST"}
_TAKEN_CODES = np.array(sorted(_code(n.encode()) for n in _KIND_NAME.values()), dtype=np.int64)
_KIND_OF = np.array(
    [next(k for k, n in _KIND_NAME.items() if _code(n.encode()) == c) for c in _TAKEN_CODES],
    dtype=np.int8,
)
_NEED = {K_GGA: 14, K_RMC: 9, K_VTG: 8, K_GST: 8}
_MODE_Q = np.zeros(256, dtype=np.int8)
for _ch, _q in _MODE_QUALITY.items():
    _MODE_Q[_ch[0]] = _q
_MONTH_DAYS = np.array((0, *_MDAYS), dtype=np.int64)

# Values read, per sentence kind: (slot, field index, how, what the message calls it), in the
# order their checks run (a sentence is rejected for the first that fails). "num": a number;
# "tod": hhmmss.ss; "q"/"sats": counts up to 9 / 32767; "char": one character (no check).
_SLOTS: tuple[tuple[str, int, int, str, str], ...] = (
    ("gga_tod", K_GGA, 0, "tod", "time"),
    ("gga_lat", K_GGA, 1, "num", "latitude"),
    ("gga_ns", K_GGA, 2, "char", ""),
    ("gga_lon", K_GGA, 3, "num", "longitude"),
    ("gga_ew", K_GGA, 4, "char", ""),
    ("gga_q", K_GGA, 5, "q", "quality"),
    ("gga_sats", K_GGA, 6, "sats", "satellites"),
    ("gga_hdop", K_GGA, 7, "num", "hdop"),
    ("gga_alt", K_GGA, 8, "num", "altitude"),
    ("gga_sep", K_GGA, 10, "num", "geoid separation"),
    ("gga_age", K_GGA, 12, "num", "correction age"),
    ("rmc_tod", K_RMC, 0, "tod", "time"),
    ("rmc_status", K_RMC, 1, "char", ""),
    ("rmc_lat", K_RMC, 2, "num", "latitude"),
    ("rmc_ns", K_RMC, 3, "char", ""),
    ("rmc_lon", K_RMC, 4, "num", "longitude"),
    ("rmc_ew", K_RMC, 5, "char", ""),
    ("rmc_sog", K_RMC, 6, "num", "speed"),
    ("rmc_cog", K_RMC, 7, "num", "course"),
    ("rmc_date", K_RMC, 8, "date", "date"),
    ("rmc_mode", K_RMC, 11, "first", ""),
    ("vtg_cog", K_VTG, 0, "num", "course"),
    ("vtg_kmh", K_VTG, 6, "num", "speed km/h"),
    ("vtg_knots", K_VTG, 4, "num", "speed knots"),
    ("gst_tod", K_GST, 0, "tod", "time"),
    ("gst_sdlat", K_GST, 5, "num", "latitude sigma"),
    ("gst_sdlon", K_GST, 6, "num", "longitude sigma"),
)


# per kind: (slot names, field indices); per way of reading: [(kind, slot columns)]
_SLOTS_OF: dict[int, tuple[list[str], npt.NDArray[np.int64]]] = {
    k: (
        [sl[0] for sl in _SLOTS if sl[1] == k],
        np.array([sl[2] for sl in _SLOTS if sl[1] == k], dtype=np.int64),
    )
    for k in _KIND_NAME
}
_HOW_COLS: dict[str, list[tuple[int, list[int]]]] = {
    how: [
        (k, [c for c, sl in enumerate(sl2 for sl2 in _SLOTS if sl2[1] == k) if sl[3] in hows])
        for k in _KIND_NAME
    ]
    for how, hows in (("num", ("num",)), ("tod", ("tod",)), ("q", ("q", "sats")))
}
_HOW_COLS = {h: [(k, cols) for k, cols in v if cols] for h, v in _HOW_COLS.items()}


def _take(
    buf: npt.NDArray[np.uint8],
    cpos: npt.NDArray[np.int64],
    kc: npt.NDArray[np.int64],
    nf: npt.NDArray[np.int64],
    star: npt.NDArray[np.int64],
    dpos: npt.NDArray[np.int64],
    kind: npt.NDArray[np.int8],
    rej: _Rejects,
) -> Records:
    """Records of m framed GGA/RMC/VTG/GST sentences (`kind` each); rejects (bad_field) the
    sentences with too few fields or a field that fails its check. Every value of every
    sentence is read in one vectorised call per kind of field, whatever the mix."""
    m = kind.shape[0]
    L = buf.shape[0]
    jj = np.arange(14)
    if cpos.shape[0] == 0:  # no comma anywhere: every sentence has 0 fields
        cpos = np.zeros(1, dtype=np.int64)
    ci = np.minimum(kc[:, None] + jj, cpos.shape[0] - 1)
    # column j: position of comma j of each sentence, or its '*' (j >= number of fields)
    bnd = np.where(jj < nf[:, None], cpos[ci], star[:, None])
    rows_of = {k: np.flatnonzero(kind == k) for k in _KIND_NAME}
    # where each slot's field lies: one (sentences x slots) gather per kind
    spans: dict[str, tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]]
    spans = {}
    mats: dict[int, tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]] = {}
    for k, (names, js) in _SLOTS_OF.items():
        rows = rows_of[k]
        sub = bnd[rows]
        a = sub[:, js] + 1
        ln = np.where(nf[rows, None] > js, sub[:, js + 1] - a, 0)
        mats[k] = (a, ln)
        for c, slot in enumerate(names):
            spans[slot] = (rows, a[:, c], ln[:, c])
    val: dict[str, npt.NDArray[Any]] = {}
    good: dict[str, npt.NDArray[np.bool_]] = {}
    for how, parse in (("num", _field_matrix), ("tod", _digits_tod), ("q", _digits_count)):
        parts = [(k, cols) for k, cols in _HOW_COLS[how] if mats[k][0].shape[0]]
        if not parts:
            for k, cols in _HOW_COLS[how]:
                for c in cols:
                    val[_SLOTS_OF[k][0][c]] = np.empty(0)
                    good[_SLOTS_OF[k][0][c]] = np.empty(0, dtype=bool)
            continue
        starts = np.concatenate([mats[k][0][:, cols].ravel() for k, cols in parts])
        lens = np.concatenate([mats[k][1][:, cols].ravel() for k, cols in parts])
        v, k_ok = parse(buf, starts, lens)
        i = 0
        done = set()
        for k, cols in parts:
            n = mats[k][0].shape[0] * len(cols)
            vm = v[i : i + n].reshape(-1, len(cols))
            km = k_ok[i : i + n].reshape(-1, len(cols))
            i += n
            for ci, c in enumerate(cols):
                val[_SLOTS_OF[k][0][c]], good[_SLOTS_OF[k][0][c]] = vm[:, ci], km[:, ci]
            done.add(k)
        for k, cols in _HOW_COLS[how]:
            if k not in done:
                for c in cols:
                    val[_SLOTS_OF[k][0][c]] = np.empty(0)
                    good[_SLOTS_OF[k][0][c]] = np.empty(0, dtype=bool)
    # heights beyond any vehicle's (a corrupt field): bad_field, like a latitude of 91
    for slot, limit in (("gga_alt", MAX_HEIGHT_M), ("gga_sep", MAX_HEIGHT_M)):
        good[slot] = good[slot] & ~(np.abs(val[slot]) > limit)
    for slot, top in (("gga_q", 9), ("gga_sats", 32767)):
        v = val[slot]
        good[slot] = good[slot] & (np.isnan(v) | ((v == np.floor(v)) & (v >= 0) & (v <= top)))
    for slot, _k, _j, how, _what in _SLOTS:
        if how in ("char", "first"):
            _rows, a, ln = spans[slot]
            ch = buf[np.clip(a, 0, L - 1)]
            one = ln == 1 if how == "char" else ln > 0
            val[slot] = np.where(one, ch, np.where(ln == 0, 0, 255)).astype(np.uint8)
    # coordinates: the hemisphere decides the sign and must be N/S, E/W
    for lat, ns, lon, ew in (
        ("gga_lat", "gga_ns", "gga_lon", "gga_ew"),
        ("rmc_lat", "rmc_ns", "rmc_lon", "rmc_ew"),
    ):
        for value, hemi, neg, pos, limit in ((lat, ns, "S", "N", 90.0), (lon, ew, "W", "E", 180.0)):
            out, k_ok = _fast_coord(val[value], val[hemi], ord(neg), ord(pos), limit)
            val[value], good[value] = out, good[value] & k_ok
    # RMC date ddmmyy: a calendar date or empty
    _r, ds, dl = spans["rmc_date"]
    dig = buf[np.clip(ds[:, None] + np.arange(6)[None, :], 0, L - 1)].astype(np.int64) - 48
    okd = (dl == 6) & ((dig >= 0) & (dig <= 9)).all(axis=1)
    dd = dig[:, 0] * 10 + dig[:, 1]
    mo = dig[:, 2] * 10 + dig[:, 3]
    yy = dig[:, 4] * 10 + dig[:, 5]
    yy = yy + np.where(yy < 80, 2000, 1900)
    leap = (yy % 4 == 0) & ((yy % 100 != 0) | (yy % 400 == 0))
    okd &= (mo >= 1) & (mo <= 12) & (dd >= 1) & (dd <= _MONTH_DAYS[np.clip(mo, 0, 12)])
    okd &= ~((mo == 2) & (dd == 29) & ~leap)
    good["rmc_date"] = okd | (dl == 0)
    val["rmc_date"] = np.where(okd, days_from_civil(yy, np.clip(mo, 1, 12), np.clip(dd, 1, 31)), -1)
    # VTG: the knots field counts only where km/h is missing
    good["vtg_knots"] = good["vtg_knots"] | ~np.isnan(val["vtg_kmh"])
    # -- which sentences pass: too few fields first, then the first failing field ----------
    need = np.zeros(m, dtype=np.int64)
    for k, rows in rows_of.items():
        need[rows] = _NEED[k]
    alive = nf >= need
    for r in np.flatnonzero(~alive).tolist():
        name = _KIND_NAME[int(kind[r])]
        rej.add(
            int(dpos[r]),
            "bad_field",
            f"{name} with {int(nf[r])} fields, expected at least {int(need[r])}",
        )
    if not all(bool(g.all()) for g in good.values()):
        for slot, k, _j, _how, what in _SLOTS:
            if slot not in good:
                continue
            rows = rows_of[k]
            bad = alive[rows] & ~good[slot]
            if not bad.any():
                continue
            _rows, a, ln = spans[slot]
            for i in np.flatnonzero(bad).tolist():
                text = buf[a[i] : a[i] + min(int(ln[i]), 20)].tobytes()
                r = int(rows[i])
                rej.add(int(dpos[r]), "bad_field", f"{_KIND_NAME[k]} {what} {text!r} is not valid")
                alive[r] = False
    # -- the records ---------------------------------------------------------------------------
    recs = empty_records(m)
    recs["kind"][:] = kind

    def put(col: str, slot: str, v: Any = None) -> None:
        recs[col][spans[slot][0]] = val[slot] if v is None else v

    put("tod_ms", "gga_tod")
    put("tod_ms", "rmc_tod")
    put("tod_ms", "gst_tod")
    put("lat_deg", "gga_lat")
    put("lon_deg", "gga_lon")
    put("lat_deg", "rmc_lat")
    put("lon_deg", "rmc_lon")
    # GGA altitude is above the geoid; ellipsoidal height = altitude + separation.
    sep = val["gga_sep"]
    put("h_m", "gga_alt", val["gga_alt"] + np.where(np.isnan(sep), 0.0, sep))
    put("quality", "gga_q", np.where(np.isnan(val["gga_q"]), 0, val["gga_q"]))
    put("sats", "gga_sats", np.where(np.isnan(val["gga_sats"]), -1, val["gga_sats"]))
    put("hdop", "gga_hdop")
    put("corr_age_s", "gga_age")
    put("day", "rmc_date")
    status, mode = val["rmc_status"], val["rmc_mode"]
    # RMC quality: the mode indicator's when present, else from the status (V: no fix)
    q = np.where(mode > 0, _MODE_Q[mode], np.where(status == ord("A"), 1, 0))
    put("quality", "rmc_tod", np.where(status == ord("V"), 0, q))
    put("speed_mps", "rmc_sog", val["rmc_sog"] * KNOT_MPS)
    put("course_deg", "rmc_cog")
    kmh = val["vtg_kmh"]
    put("speed_mps", "vtg_kmh", np.where(np.isnan(kmh), val["vtg_knots"] * KNOT_MPS, kmh * KMH_MPS))
    put("course_deg", "vtg_cog")
    put("h_acc_m", "gst_sdlat", np.hypot(val["gst_sdlat"], val["gst_sdlon"]))
    recs["offset"] = dpos
    if alive.all():
        return recs
    keep = np.flatnonzero(alive)
    return {k: v[keep] for k, v in recs.items()}


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


def _dm(value_deg: npt.NDArray[np.float64], deg_digits: int) -> list[str]:
    """(d)ddmm.mmmmmmm fields (7 decimals of minutes, ~0.2 mm) of |value|."""
    a = np.abs(np.where(np.isfinite(value_deg), value_deg, 0.0))
    d = np.floor(a)
    m = np.round((a - d) * 60.0, 7)
    carry = m >= 60.0  # rounding can give 60.0000000 minutes: carry into the degrees
    d = d + carry
    m = np.where(carry, m - 60.0, m)
    fmt = f"{{:0{deg_digits}d}}{{:010.7f}}"
    return [fmt.format(int(x), float(y)) for x, y in zip(d.tolist(), m.tolist(), strict=True)]


def _opt(values: npt.NDArray[np.float64], fmt: str) -> list[str]:
    return [format(v, fmt) if v == v else "" for v in values.tolist()]


def nmea_epochs(
    fixes: FixArray,
    *,
    sentences: tuple[str, ...] = ("GGA", "RMC"),
    talker: str = "GN",
    geoid_sep_m: float = 0.0,
    station_id: int | None = None,
    v_acc_m: npt.NDArray[np.float64] | None = None,
) -> bytes:
    """NMEA 0183 sentences for each fix, in fix order: GGA, RMC and/or GST as `sentences`
    lists them, checksummed, CRLF line ends. Returns the bytes.

    GGA: UTC time, position, quality, satellites (0 when missing), hdop (99.99 when missing),
    altitude = h_m - geoid_sep_m (so h reads back as h_m), correction age and `station_id`
    when the age is known. RMC: status A (V for quality 0), speed in knots and course when
    known, ddmmyy date, mode from the quality (R fixed, F float, D differential, A single).
    GST: h_acc_m / sqrt(2) as the latitude and longitude sigma, `v_acc_m` as the height's.
    """
    n = len(fixes)
    t_ns = fixes.t_ns
    sec = t_ns // 1_000_000_000
    cs = (t_ns % 1_000_000_000) // 10_000_000
    days = sec // 86_400
    tod = sec % 86_400
    hh, mm, ss = tod // 3600, (tod % 3600) // 60, tod % 60
    times = [
        f"{h:02d}{m:02d}{s:02d}.{c:02d}"
        for h, m, s, c in zip(hh.tolist(), mm.tolist(), ss.tolist(), cs.tolist(), strict=True)
    ]
    lat, lon = _dm(fixes.lat_deg, 2), _dm(fixes.lon_deg, 3)
    ns_ = np.where(fixes.lat_deg < 0, "S", "N").tolist()
    ew = np.where(fixes.lon_deg < 0, "W", "E").tolist()
    q = np.clip(fixes.quality, 0, 9).tolist()
    bodies: list[list[str]] = []
    if "GGA" in sentences:
        sats = np.where(fixes.sats >= 0, fixes.sats, 0).tolist()
        hdop = np.where(np.isfinite(fixes.hdop), fixes.hdop, 99.99).tolist()
        alt = (np.where(np.isfinite(fixes.h_m), fixes.h_m, 0.0) - geoid_sep_m).tolist()
        age = _opt(np.minimum(fixes.corr_age_s, 999.0), ".1f")
        sid = "" if station_id is None else f"{station_id:04d}"
        bodies.append(
            [
                f"{talker}GGA,{times[i]},{lat[i]},{ns_[i]},{lon[i]},{ew[i]},{q[i]},"
                f"{sats[i]:02d},{hdop[i]:.2f},{alt[i]:.4f},M,{geoid_sep_m:.4f},M,{age[i]},"
                f"{sid if age[i] else ''}"
                for i in range(n)
            ]
        )
    if "RMC" in sentences:
        dates_np = (np.datetime64("1970-01-01") + days.astype("timedelta64[D]")).astype(str)
        dates = [f"{d[8:10]}{d[5:7]}{d[2:4]}" for d in dates_np.tolist()]
        sog = _opt(fixes.speed_mps / KNOT_MPS, ".3f")
        cog = _opt(fixes.course_deg, ".2f")
        bodies.append(
            [
                f"{talker}RMC,{times[i]},{'A' if q[i] else 'V'},{lat[i]},{ns_[i]},{lon[i]},"
                f"{ew[i]},{sog[i]},{cog[i]},{dates[i]},,,{_QUALITY_MODE[q[i]]}"
                for i in range(n)
            ]
        )
    if "GST" in sentences:
        sd = _opt(fixes.h_acc_m / math.sqrt(2.0), ".3f")
        sv = _opt(np.full(n, np.nan) if v_acc_m is None else np.asarray(v_acc_m), ".3f")
        bodies.append(
            [
                f"{talker}GST,{times[i]},{sd[i]},{sd[i]},{sd[i]},0.0,{sd[i]},{sd[i]},{sv[i]}"
                for i in range(n)
            ]
        )
    flat = [b for epoch in zip(*bodies, strict=True) for b in epoch]
    return _with_checksums(flat)


def _with_checksums(bodies: list[str]) -> bytes:
    """'$' + body + '*HH\\r\\n' per body, the XOR checksums computed with numpy."""
    if not bodies:
        return b""
    buf = np.frombuffer("".join(bodies).encode("ascii"), dtype=np.uint8)
    lens = np.fromiter((len(b) for b in bodies), dtype=np.int64, count=len(bodies))
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    cs = np.bitwise_xor.reduceat(buf, starts)
    cs = np.where(lens > 0, cs, 0)
    return "".join(f"${b}*{c:02X}\r\n" for b, c in zip(bodies, cs.tolist(), strict=True)).encode(
        "ascii"
    )
