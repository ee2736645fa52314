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
N/S/E/W, quality 0..9, satellites 0..32767, ddmmyy a calendar date [bad_field]. A line longer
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
    concat_records,
    days_from_civil,
    empty_records,
)

KNOT_MPS = 1852.0 / 3600.0
KMH_MPS = 1.0 / 3.6
#: a text line longer than this is rejected whole (real sentences are < 100 bytes)
MAX_LINE = 4096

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
    return np.lib.stride_tricks.sliding_window_view(padded, width)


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
        a, b = int(starts[i]), int(ends[i])
        rej.add(a, "line_too_long", f"a text line of {b - a} bytes (at most {MAX_LINE}) skipped")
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
    win = _windows(buf, 11)[np.minimum(dpos, max(L - 11, 0))] if L >= 11 else None
    if win is None:
        padded = np.concatenate((buf, np.zeros(11, np.uint8)))
        win = _windows(padded, 11)[dpos]
    col = np.arange(1, 11)[None, :]
    addr_chars_ok = np.asarray((_ADDR_OK[win[:, 1:]] | (col > addr_len[:, None])).all(axis=1))
    if L >= 11:
        # sentences within 11 bytes of the buffer end: the window was shifted; check directly
        for j in np.flatnonzero(dpos > L - 11).tolist():
            a = int(dpos[j])
            addr_chars_ok[j] = bool(_ADDR_OK[buf[a + 1 : int(addr_end[j])]].all())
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
    unused = three & np.isin(code, _UNUSED_CODES)
    if unused.any():
        codes, counts = np.unique(code[unused], return_counts=True)
        for c, m in zip(codes.tolist(), counts.tolist(), strict=True):
            messages[_CODE_NAMES[c]] = m
    other = ok & ~unused & ~np.isin(code, list(_USED_CODE))
    for j in np.flatnonzero(other).tolist():
        a = int(dpos[j])
        address = buf[a + 1 : addr_end[j]].tobytes().decode("ascii")
        if proprietary[j]:
            rej.add(a, "proprietary_sentence", f"proprietary sentence ${address}")
        else:
            fmt = address[2:] if len(address) == 5 else address
            rej.add(a, "unknown_sentence", f"unknown sentence type {fmt!r}")
    # -- the sentences we take ---------------------------------------------------------------
    n_fields = np.searchsorted(cpos, np.maximum(star, 0)) - kc
    tables: list[Records] = []
    for c, name in _USED_CODE.items():
        sel = np.flatnonzero(ok & (code == c))
        if sel.size == 0:
            continue
        recs, good = _FIELD_PARSERS[name](
            _Fields(buf, cpos, kc[sel], n_fields[sel], star[sel], dpos[sel], name, rej)
        )
        if good.size:
            recs["offset"] = dpos[sel[good]]
            tables.append(recs)
            messages[name] = messages.get(name, 0) + int(good.size)
    if not tables:
        records = empty_records(0)
    elif len(tables) == 1:
        records = tables[0]
    else:
        records = concat_records(tables)
        order = np.argsort(records["offset"], kind="stable")
        records = {k2: v[order] for k2, v in records.items()}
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


class _Fields:
    """Field access for m sentences of one type; records the first failing check of each."""

    def __init__(
        self,
        buf: npt.NDArray[np.uint8],
        cpos: npt.NDArray[np.int64],
        kc: npt.NDArray[np.int64],
        nf: npt.NDArray[np.int64],
        star: npt.NDArray[np.int64],
        dpos: npt.NDArray[np.int64],
        name: str,
        rej: _Rejects,
    ) -> None:
        self.buf, self.cpos, self.kc, self.nf, self.star = buf, cpos, kc, nf, star
        self.dpos, self.name, self.rej = dpos, name, rej
        self.m = kc.shape[0]
        self.ok = np.ones(self.m, dtype=bool)
        self.L = buf.shape[0]

    def need(self, n: int) -> None:
        bad = self.ok & (self.nf < n)
        for j in np.flatnonzero(bad).tolist():
            self.rej.add(
                int(self.dpos[j]),
                "bad_field",
                f"{self.name} with {int(self.nf[j])} fields, expected at least {n}",
            )
        self.ok &= ~bad

    def span(self, j: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """(start, length) of field j (0-based after the address); length 0 beyond the last."""
        has = j < self.nf
        ci = np.minimum(self.kc + j, self.cpos.shape[0] - 1)
        a = self.cpos[ci] + 1
        nxt = np.where(
            j + 1 < self.nf, self.cpos[np.minimum(ci + 1, self.cpos.shape[0] - 1)], self.star
        )
        return np.where(has, a, 0), np.where(has, nxt - a, 0)

    def check(self, good: npt.NDArray[np.bool_], j: int, what: str) -> None:
        """Reject (bad_field) the sentences still ok whose check `good` failed on field j."""
        bad = self.ok & ~good
        if bad.any():
            s, ln = self.span(j)
            for r in np.flatnonzero(bad).tolist():
                text = self.buf[s[r] : s[r] + min(int(ln[r]), 20)].tobytes()
                self.rej.add(
                    int(self.dpos[r]), "bad_field", f"{self.name} {what} {text!r} is not valid"
                )
            self.ok &= ~bad

    def num(self, j: int, what: str) -> npt.NDArray[np.float64]:
        s, ln = self.span(j)
        v, k = _field_matrix(self.buf, s, ln)
        self.check(k, j, what)
        return v

    def count(self, j: int, what: str, top: int) -> npt.NDArray[np.float64]:
        s, ln = self.span(j)
        v, k = _digits_count(self.buf, s, ln)
        k &= np.isnan(v) | ((v == np.floor(v)) & (v >= 0) & (v <= top))
        self.check(k, j, what)
        return v

    def tod(self, j: int) -> npt.NDArray[np.int64]:
        s, ln = self.span(j)
        v, k = _digits_tod(self.buf, s, ln)
        self.check(k, j, "time")
        return v

    def char(self, j: int) -> npt.NDArray[np.uint8]:
        """The field's one character; 0 when empty, 255 when longer."""
        s, ln = self.span(j)
        c = self.buf[np.clip(s, 0, self.L - 1)]
        return np.where(ln == 1, c, np.where(ln == 0, 0, 255)).astype(np.uint8)

    def coord(self, j: int, what: str, neg: str, pos: str, limit: float) -> npt.NDArray[np.float64]:
        v = self.num(j, what)
        out, k = _fast_coord(v, self.char(j + 1), ord(neg), ord(pos), limit)
        self.check(k, j, what)
        return out

    def finish(self, recs: Records) -> tuple[Records, npt.NDArray[np.int64]]:
        good = np.flatnonzero(self.ok)
        return {k: v[good] for k, v in recs.items()}, good


def _table(m: int, kind: int, **cols: Any) -> Records:
    recs = empty_records(m)
    recs["kind"][:] = kind
    for k, v in cols.items():
        recs[k] = np.asarray(v, dtype=recs[k].dtype) if np.ndim(v) else np.full(m, v, recs[k].dtype)
    return recs


def _gga(f: _Fields) -> tuple[Records, npt.NDArray[np.int64]]:
    f.need(14)
    tod = f.tod(0)
    lat = f.coord(1, "latitude", "S", "N", 90.0)
    lon = f.coord(3, "longitude", "W", "E", 180.0)
    q = f.count(5, "quality", 9)
    sats = f.count(6, "satellites", 32767)
    hdop = f.num(7, "hdop")
    alt = f.num(8, "altitude")
    sep = f.num(10, "geoid separation")
    age = f.num(12, "correction age")
    # GGA altitude is above the geoid; ellipsoidal height = altitude + separation.
    recs = _table(
        f.m,
        K_GGA,
        tod_ms=tod,
        lat_deg=lat,
        lon_deg=lon,
        h_m=alt + np.where(np.isnan(sep), 0.0, sep),
        quality=np.where(np.isnan(q), 0, q),
        sats=np.where(np.isnan(sats), -1, sats),
        hdop=hdop,
        corr_age_s=age,
    )
    return f.finish(recs)


def _rmc(f: _Fields) -> tuple[Records, npt.NDArray[np.int64]]:
    f.need(9)
    tod = f.tod(0)
    status = f.char(1)
    lat = f.coord(2, "latitude", "S", "N", 90.0)
    lon = f.coord(4, "longitude", "W", "E", 180.0)
    sog = f.num(6, "speed")
    cog = f.num(7, "course")
    ds, dl = f.span(8)
    L = f.L
    dig = f.buf[np.clip(ds[:, None] + np.arange(6)[None, :], 0, L - 1)].astype(np.int64) - 48
    okd = (dl == 6) & ((dig >= 0) & (dig <= 9)).all(axis=1)
    dd = dig[:, 0] * 10 + dig[:, 1]
    mo = dig[:, 2] * 10 + dig[:, 3]
    yy = dig[:, 4] * 10 + dig[:, 5]
    yy = yy + np.where(yy < 80, 2000, 1900)
    mdays = np.array((0, *_MDAYS), dtype=np.int64)
    leap = (yy % 4 == 0) & ((yy % 100 != 0) | (yy % 400 == 0))
    okd &= (mo >= 1) & (mo <= 12) & (dd >= 1) & (dd <= mdays[np.clip(mo, 0, 12)])
    okd &= ~((mo == 2) & (dd == 29) & ~leap)
    f.check(okd | (dl == 0), 8, "date")
    day = np.where(okd, days_from_civil(yy, np.clip(mo, 1, 12), np.clip(dd, 1, 31)), -1)
    # mode field (index 11) when present; its first character decides the quality
    ms, ml = f.span(11)
    mode = np.where(ml > 0, f.buf[np.clip(ms, 0, L - 1)], 0)
    qtab = np.zeros(256, dtype=np.int8)
    for ch, qq in _MODE_QUALITY.items():
        qtab[ch[0]] = qq
    q = np.where(ml > 0, qtab[mode], np.where(status == ord("A"), 1, 0))
    q = np.where(status == ord("V"), 0, q)
    recs = _table(
        f.m,
        K_RMC,
        tod_ms=tod,
        day=day,
        lat_deg=lat,
        lon_deg=lon,
        quality=q,
        speed_mps=sog * KNOT_MPS,
        course_deg=cog,
    )
    return f.finish(recs)


def _vtg(f: _Fields) -> tuple[Records, npt.NDArray[np.int64]]:
    f.need(8)
    cog = f.num(0, "course")
    kmh = f.num(6, "speed km/h")
    knots_s, knots_l = f.span(4)
    kn, k = _field_matrix(f.buf, knots_s, knots_l)
    # the knots field counts only where km/h is missing
    f.check(k | ~np.isnan(kmh), 4, "speed knots")
    speed = np.where(np.isnan(kmh), kn * KNOT_MPS, kmh * KMH_MPS)
    return f.finish(_table(f.m, K_VTG, speed_mps=speed, course_deg=cog))


def _gst(f: _Fields) -> tuple[Records, npt.NDArray[np.int64]]:
    f.need(8)
    tod = f.tod(0)
    sd_lat = f.num(5, "latitude sigma")
    sd_lon = f.num(6, "longitude sigma")
    return f.finish(_table(f.m, K_GST, tod_ms=tod, h_acc_m=np.hypot(sd_lat, sd_lon)))


_FIELD_PARSERS = {"GGA": _gga, "RMC": _rmc, "VTG": _vtg, "GST": _gst}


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
