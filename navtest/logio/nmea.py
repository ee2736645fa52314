r"""NMEA 0183: the one sentence parser (vectorised, for files and live streams).

`parse_lines(buf, starts, ends)` parses the text lines buf[starts[i]:ends[i]] (no line end,
no byte >= 0x80) at once with numpy and returns a `TextParse`: the records of the GGA, RMC,
VTG and GST sentences (see records.py), the count per sentence type, each rejected sentence
with its reason and position, and the pieces of text outside any sentence. The batch reader
and the live StreamDecoder both call it (the stream on what each chunk completes), so a file
and a stream cut anywhere give the same records.

This module frames the sentences; the values of the fields are read by
`navtest.logio.nmea_fields` (its doc gives the field rules [bad_field]). The writer is
`navtest.logio.nmea_write`.

Rules (the reason counted for a reject in brackets): a sentence runs from '$' to the next '$'
or the line end, trailing spaces/tabs/CR/NUL removed; it ends in '*hh' [truncated]; its
address is 3-10 of [A-Z0-9] [bad_header]; the XOR of the bytes between '$' and '*' is hh
[bad_checksum]. Standard types we take nothing from are counted; others are rejected
[unknown_sentence, proprietary_sentence]. A line longer than MAX_LINE is rejected whole
[line_too_long]. A line of Android's GnssLogger, "NMEA,<sentence>,<unix ms>", is its
sentence: the prefix is no garbage and the ",<unix ms>" after the '*hh' is no part of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from navtest.logio.nmea_fields import KIND_NAME, Rejects, take_records
from navtest.logio.records import Records, empty_records

#: a text line longer than this is rejected whole (real sentences are < 100 bytes)
MAX_LINE = 4096
LINE_TOO_LONG = f"a text line longer than {MAX_LINE} bytes skipped to its end"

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
_TAKEN_CODES = np.array(sorted(_code(n.encode()) for n in KIND_NAME.values()), dtype=np.int64)
_KIND_OF = np.array(
    [next(k for k, n in KIND_NAME.items() if _code(n.encode()) == c) for c in _TAKEN_CODES],
    dtype=np.int8,
)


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


def _member(values: npt.NDArray[np.int64], table: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """values in `table` (sorted, non-empty): np.isin without its set-up cost."""
    i = np.minimum(np.searchsorted(table, values), table.shape[0] - 1)
    return np.asarray(table[i] == values)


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


#: the line prefix of Android GnssLogger's NMEA records ("NMEA,<sentence>,<unix ms>")
LOGGER_PREFIX = b"NMEA,"
_DIGIT = np.zeros(256, dtype=bool)
_DIGIT[list(b"0123456789")] = True


def _wrapped_lines(
    buf: npt.NDArray[np.uint8], starts: npt.NDArray[np.int64], pre_end: npt.NDArray[np.int64]
) -> npt.NDArray[np.bool_]:
    """Which lines are GnssLogger NMEA records: exactly `LOGGER_PREFIX` before the line's
    first '$' (`pre_end`)."""
    k = len(LOGGER_PREFIX)
    out = pre_end - starts == k
    idx = np.flatnonzero(out)
    if idx.size:
        got = buf[starts[idx, None] + np.arange(k)]
        out[idx] = (got == np.frombuffer(LOGGER_PREFIX, dtype=np.uint8)).all(axis=1)
    return np.asarray(out)


def _cut_logger_time(
    buf: npt.NDArray[np.uint8],
    dpos: npt.NDArray[np.int64],
    li: npt.NDArray[np.int64],
    star: npt.NDArray[np.int64],
    seg_end: npt.NDArray[np.int64],
    wrapped: npt.NDArray[np.bool_],
) -> npt.NDArray[np.int64]:
    """seg_end of the last sentence of each wrapped line moved back to its '*hh' when the
    rest is ",<digits>" (the logger's time); any other ending is left for the framing rules."""
    j = np.flatnonzero(wrapped[li] & (star >= 0) & (seg_end - star > 4))
    if j.size:
        last = np.ones(dpos.size, dtype=bool)
        last[:-1] = li[1:] != li[:-1]
        j = j[last[j] & (buf[np.minimum(star[j] + 3, buf.shape[0] - 1)] == 44)]
    if j.size:
        digits = np.concatenate(([0], np.cumsum(_DIGIT[buf], dtype=np.int64)))
        a, b = star[j] + 4, seg_end[j]
        j = j[digits[b] - digits[a] == b - a]
        seg_end = seg_end.copy()
        seg_end[j] = star[j] + 3
    return seg_end


def parse_lines(
    buf: npt.NDArray[np.uint8], starts: npt.NDArray[np.int64], ends: npt.NDArray[np.int64]
) -> TextParse:
    """Parse the text lines buf[starts[i]:ends[i]] (ascending, disjoint, no b"\\n", no byte
    >= 0x80). Returns a TextParse (see the module doc for the rules and reasons)."""
    rej = Rejects(buf)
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
    # Android's GnssLogger writes each sentence as "NMEA,<sentence>,<unix ms>": its prefix
    # is no garbage, and its time after the '*hh' is cut off the sentence (below)
    wrapped = _wrapped_lines(buf, starts, pre_end)
    g_lines = np.flatnonzero((pre_end > starts) & ~wrapped)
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
    if wrapped.any():
        seg_end = _cut_logger_time(buf, dpos, li, star, seg_end, wrapped)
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
        records = take_records(buf, cpos, kc[take], n_fields, star[take], dpos[take], kind, rej)
        names, counts = np.unique(records["kind"], return_counts=True)
        for k, cnt in zip(names.tolist(), counts.tolist(), strict=True):
            messages[KIND_NAME[k]] = cnt
    return _result(records, messages, rej, dpos, g_pos, g_n)


def _no_garbage() -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    return np.empty(0, np.int64), np.empty(0, np.int64)


def _result(
    records: Records,
    messages: dict[str, int],
    rej: Rejects,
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
