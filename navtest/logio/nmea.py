"""NMEA 0183 sentences: the careful per-sentence parser and the vectorised bulk path.

`parse_sentence(line)` checks one ``$TTFFF,...*hh`` sentence (header, checksum, field syntax)
and returns a record (see records.py) or None for a valid sentence we do not use (GSV, GSA,
TXT...), raising SentenceError(reason, message) otherwise. `fast_records(buf, starts, ends)`
does the same for many GGA/RMC lines at once with numpy and reports which lines it could not
take, so those go through `parse_sentence` and errors are reported exactly as the careful path
would. Both use the same field rules, so they produce identical records.

Accepted numbers: optional sign, digits, optional decimal point (``[+-]?(\\d+\\.?\\d*|\\.\\d+)``);
anything else in a numeric field is "bad_field". An empty field is a missing value.
"""

from __future__ import annotations

import functools
import math
import re
from typing import Any

import numpy as np
import numpy.typing as npt

from navtest.logio.records import (
    K_GGA,
    K_GST,
    K_RMC,
    K_VTG,
    NO_TIME,
    Record,
    Records,
    day_of,
    days_from_civil,
)

KNOT_MPS = 1852.0 / 3600.0
KMH_MPS = 1.0 / 3.6
NAN = math.nan

_NUM_RE = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)\Z")
_ADDR_RE = re.compile(rb"[A-Z0-9]{3,10}\Z")
_HEX = b"0123456789ABCDEFabcdef"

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
_MODE_QUALITY = {
    b"A": 1,
    b"D": 2,
    b"P": 2,
    b"R": 4,
    b"F": 5,
    b"E": 6,
    b"M": 7,
    b"S": 8,
    b"N": 0,
}

# Days in each month (leap February allowed; validated against the year below).
_MDAYS = (31, 29, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31)


class SentenceError(Exception):
    """A sentence was rejected; `reason` is the counter key."""

    def __init__(self, reason: str, message: str, sentence_type: str = "") -> None:
        super().__init__(message)
        self.reason = reason
        self.sentence_type = sentence_type


def xor_checksum(data: bytes) -> int:
    """XOR of all bytes of `data` (the NMEA checksum of what lies between '$' and '*')."""
    # Fold the bytes as one big integer: ~10 bigint ops instead of a per-byte Python loop.
    x = int.from_bytes(data, "little")
    k = 8
    while (1 << k) <= x:
        k <<= 1
    while k > 8:
        k >>= 1
        x = (x >> k) ^ (x & ((1 << k) - 1))
    return x & 0xFF


def _num(field: bytes, what: str) -> float:
    if not field:
        return NAN
    if _NUM_RE.match(field) is None:
        raise SentenceError("bad_field", f"{what} {field[:20]!r} is not a number")
    return float(field)


def _tod_ms(field: bytes) -> int:
    """hhmmss[.sss] -> ms since midnight (same float arithmetic as the vectorised path)."""
    v = _num(field, "time")
    if v != v or v < 0:
        raise SentenceError("bad_field", f"time {field[:20]!r} is not hhmmss.ss")
    hh = math.floor(v / 10000.0)
    mm = math.floor((v - hh * 10000.0) / 100.0)
    ss = v - hh * 10000.0 - mm * 100.0
    if hh >= 24 or mm >= 60 or ss >= 61.0:
        raise SentenceError("bad_field", f"time {field[:20]!r} is not a valid hhmmss.ss")
    return round(hh * 3_600_000.0 + mm * 60_000.0 + ss * 1000.0)


def _coord(value: bytes, hemi: bytes, what: str, limit: float) -> float:
    """ddmm.mmmm / dddmm.mmmm + hemisphere -> signed degrees."""
    v = _num(value, what)
    if v != v:
        return NAN
    if v < 0:
        raise SentenceError("bad_field", f"{what} {value[:20]!r} is negative")
    deg = math.floor(v / 100.0)
    minutes = v - deg * 100.0
    out = deg + minutes / 60.0
    if minutes >= 60.0 or out > limit:
        raise SentenceError("bad_field", f"{what} {value[:20]!r} is not a valid (d)ddmm.mm")
    if hemi in (b"S", b"W"):
        return -out
    if hemi in (b"N", b"E"):
        return out
    raise SentenceError("bad_field", f"{what} hemisphere {hemi[:5]!r}, expected N/S or E/W")


@functools.lru_cache(maxsize=64)
def _date_day(field: bytes) -> int:
    """ddmmyy -> days since 1970-01-01 (yy < 80 -> 20yy); -1 when empty. Cached: a live
    receiver repeats one date all day (a rejected field raises again, uncached)."""
    if not field:
        return -1
    if len(field) != 6 or not field.isdigit():
        raise SentenceError("bad_field", f"date {field[:20]!r} is not ddmmyy")
    d, m, y = int(field[0:2]), int(field[2:4]), int(field[4:6])
    y += 2000 if y < 80 else 1900
    if not (1 <= m <= 12 and 1 <= d <= _MDAYS[m - 1]) or (
        m == 2 and d == 29 and not (y % 4 == 0 and (y % 100 != 0 or y % 400 == 0))
    ):
        raise SentenceError("bad_field", f"date {field[:20]!r} is not a calendar date")
    return day_of(y, m, d)


def _int_field(field: bytes, what: str) -> int:
    v = _num(field, what)
    if v != v:
        return -1
    if v != math.floor(v) or v < 0 or v > 32767:
        raise SentenceError("bad_field", f"{what} {field[:20]!r} is not a count")
    return int(v)


def split_sentence(line: bytes) -> tuple[bytes, list[bytes]]:
    """Check framing and checksum of one sentence (``$...*hh``, no line ending).

    Returns (formatter, fields) where formatter is e.g. b"GGA" (talker removed) or the whole
    address for proprietary sentences; raises SentenceError.
    """
    if not line.startswith(b"$"):
        raise SentenceError("bad_header", f"sentence does not start with '$': {line[:20]!r}")
    star = line.rfind(b"*")
    if star < 0 or len(line) - star < 3:
        raise SentenceError("truncated", f"no '*hh' checksum at the end: {line[:40]!r}...")
    tail = line[star + 1 :]
    if len(tail) != 2 or tail[0] not in _HEX or tail[1] not in _HEX:
        raise SentenceError("truncated", f"checksum {tail[:8]!r} is not two hex digits")
    body = line[1:star]
    want = int(tail, 16)
    got = xor_checksum(body)
    comma = body.find(b",")
    addr = body if comma < 0 else body[:comma]
    if _ADDR_RE.match(addr) is None:
        raise SentenceError("bad_header", f"address {addr[:12]!r} is not an NMEA talker+type")
    if got != want:
        raise SentenceError(
            "bad_checksum",
            f"checksum *{tail.decode('ascii', 'replace')}, computed *{got:02X}: {line[:40]!r}",
            addr.decode("ascii", "replace")[-3:],
        )
    fields = body.split(b",")[1:]
    if addr.startswith(b"P"):
        return addr, fields
    return addr[2:] if len(addr) == 5 else addr, fields


def parse_sentence(line: bytes) -> tuple[str, Record | None]:
    """Parse one sentence (no CR/LF). Returns (type name, record or None if unused).

    Raises SentenceError with reason "bad_header", "truncated", "bad_checksum",
    "unknown_sentence", "proprietary_sentence" or "bad_field".
    """
    fmt, f = split_sentence(line)
    name = fmt.decode("ascii")
    try:
        if name == "GGA":
            return name, _gga(f)
        if name == "RMC":
            return name, _rmc(f)
        if name == "VTG":
            return name, _vtg(f)
        if name == "GST":
            return name, _gst(f)
    except SentenceError as e:
        e.sentence_type = name
        raise
    except IndexError:
        raise SentenceError("bad_field", f"{name} with only {len(f)} fields", name) from None
    if name in KNOWN_UNUSED:
        return name, None
    if fmt.startswith(b"P"):
        raise SentenceError("proprietary_sentence", f"proprietary sentence ${name}", name)
    raise SentenceError("unknown_sentence", f"unknown sentence type {name!r}", name)


def _need(f: list[bytes], n: int, name: str) -> None:
    if len(f) < n:
        raise SentenceError("bad_field", f"{name} with {len(f)} fields, expected at least {n}")


def _gga(f: list[bytes]) -> Record:
    _need(f, 14, "GGA")
    tod = _tod_ms(f[0])
    lat = _coord(f[1], f[2], "latitude", 90.0)
    lon = _coord(f[3], f[4], "longitude", 180.0)
    q = _int_field(f[5], "quality")
    if q > 9:
        raise SentenceError("bad_field", f"quality {f[5][:8]!r} is not 0..9")
    q = max(q, 0)
    sats = _int_field(f[6], "satellites")
    hdop = _num(f[7], "hdop")
    alt = _num(f[8], "altitude")
    sep = _num(f[10], "geoid separation")
    # GGA altitude is above the geoid; ellipsoidal height = altitude + separation.
    h = alt + (0.0 if sep != sep else sep)
    age = _num(f[12], "correction age")
    return (K_GGA, tod, -1, NO_TIME, lat, lon, h, q, sats, hdop, NAN, NAN, NAN, age)


def _rmc(f: list[bytes]) -> Record:
    _need(f, 9, "RMC")
    tod = _tod_ms(f[0])
    lat = _coord(f[2], f[3], "latitude", 90.0)
    lon = _coord(f[4], f[5], "longitude", 180.0)
    sog = _num(f[6], "speed")
    cog = _num(f[7], "course")
    day = _date_day(f[8])
    status = f[1]
    mode = f[11] if len(f) > 11 else b""
    q = _MODE_QUALITY.get(mode[:1], 0) if mode else (1 if status == b"A" else 0)
    if status == b"V":
        q = 0
    return (K_RMC, tod, day, NO_TIME, lat, lon, NAN, q, -1, NAN, NAN, sog * KNOT_MPS, cog, NAN)


def _vtg(f: list[bytes]) -> Record:
    _need(f, 8, "VTG")
    cog = _num(f[0], "course")
    kmh = _num(f[6], "speed km/h")
    speed = kmh * KMH_MPS if kmh == kmh else _num(f[4], "speed knots") * KNOT_MPS
    return (K_VTG, -1, -1, NO_TIME, NAN, NAN, NAN, -1, -1, NAN, NAN, speed, cog, NAN)


def _gst(f: list[bytes]) -> Record:
    _need(f, 8, "GST")
    tod = _tod_ms(f[0])
    sd_lat = _num(f[5], "latitude sigma")
    sd_lon = _num(f[6], "longitude sigma")
    h_acc = math.hypot(sd_lat, sd_lon) if sd_lat == sd_lat and sd_lon == sd_lon else NAN
    return (K_GST, tod, -1, NO_TIME, NAN, NAN, NAN, -1, -1, NAN, h_acc, NAN, NAN, NAN)


# --------------------------------------------------------------------------------------------
# Vectorised bulk path
# --------------------------------------------------------------------------------------------

_WIDTH = 24  # widest numeric field the fast path takes; wider ones go the careful way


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
    """Time of day (ms) of hhmmss[.f[f[f]]] fields by digit arithmetic; other shapes and
    invalid times through the float route. Same results as the careful `_tod_ms` (up to
    3 decimals the value is a whole number of ms, so its float rounding cannot differ)."""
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


def fast_records(
    buf: npt.NDArray[np.uint8],
    starts: npt.NDArray[np.int64],
    ends: npt.NDArray[np.int64],
    *,
    ascii_only: bool = True,
) -> tuple[dict[str, Records], npt.NDArray[np.bool_], dict[str, int]]:
    """Vectorised parse of the lines buf[starts[i]:ends[i]] (no CR/LF) that are clean GGA or
    RMC sentences. Returns ({"GGA": recs, "RMC": recs} with a "line" column = line index),
    mask of lines taken, and per-type counts. Lines not taken must go to parse_sentence.
    `ascii_only=False` says the buffer holds bytes >= 0x80: lines with any are not taken."""
    n = starts.shape[0]
    taken = np.zeros(n, dtype=bool)
    out: dict[str, Records] = {}
    counts: dict[str, int] = {}
    if n == 0:
        return out, taken, counts
    L = buf.shape[0]
    length = ends - starts
    cand = (length >= 12) & (buf[starts] == 36)
    star = ends - 3
    cand &= buf[np.clip(star, 0, L - 1)] == 42
    # checksum: XOR prefix over the buffer; xor(s+1 .. star-1) = X[star] ^ X[s+1]
    got = _xor_ranges(buf, np.clip(starts + 1, 0, L), np.clip(star, 0, L))
    hexval = np.full(256, 255, dtype=np.int16)
    for i, c in enumerate(b"0123456789ABCDEF"):
        hexval[c] = i
    for i, c in enumerate(b"abcdef"):
        hexval[c] = 10 + i
    h1 = hexval[buf[np.clip(star + 1, 0, L - 1)]]
    h2 = hexval[buf[np.clip(star + 2, 0, L - 1)]]
    cand &= (h1 < 16) & (h2 < 16) & ((h1 * 16 + h2) == got)
    # talker: two uppercase letters, then the formatter, then a comma
    t1 = buf[np.clip(starts + 1, 0, L - 1)]
    t2 = buf[np.clip(starts + 2, 0, L - 1)]
    cand &= (t1 >= 65) & (t1 <= 90) & (t2 >= 65) & (t2 <= 90) & (t1 != 80)
    cand &= buf[np.clip(starts + 6, 0, L - 1)] == 44
    f3 = (
        buf[np.clip(starts + 3, 0, L - 1)].astype(np.int32) << 16
        | buf[np.clip(starts + 4, 0, L - 1)].astype(np.int32) << 8
        | buf[np.clip(starts + 5, 0, L - 1)].astype(np.int32)
    )
    code_gga = (ord("G") << 16) | (ord("G") << 8) | ord("A")
    code_rmc = (ord("R") << 16) | (ord("M") << 8) | ord("C")
    # commas / '*' / '$' inside each line, via prefix counts over the buffer
    comma_pos = np.flatnonzero(buf == 44)
    first_comma = np.searchsorted(comma_pos, starts)
    n_commas = np.searchsorted(comma_pos, star) - first_comma
    # A '$' inside a line makes the careful path split it: such lines are not for us. (A
    # second '*' needs no check: the careful path also takes the last one.)
    n_lead = int(np.count_nonzero(buf[np.minimum(starts, L - 1)] == 36))
    if int(np.count_nonzero(buf == 36)) != n_lead:
        dollars = np.flatnonzero(buf == 36)
        n_dollars = np.searchsorted(dollars, ends) - np.searchsorted(dollars, starts)
        cand &= n_dollars == 1

    if not ascii_only:
        # the stream scanner ends a text line at such a byte: leave those lines to it
        high = np.flatnonzero(buf >= 0x80)
        cand &= np.searchsorted(high, ends) == np.searchsorted(high, starts)

    for name, code, ncommas in (("GGA", code_gga, (14,)), ("RMC", code_rmc, (11, 12, 13))):
        sel = np.flatnonzero(cand & (f3 == code) & np.isin(n_commas, ncommas))
        if sel.size == 0:
            continue
        fc = first_comma[sel]
        nc = n_commas[sel]
        ncmax = int(nc.max())
        jj = np.arange(ncmax + 1)
        # column j: position of comma j of each line; column nc_i (and beyond): its '*'
        bounds = np.where(
            jj[None, :] < nc[:, None],
            comma_pos[np.minimum(fc[:, None] + jj[None, :], comma_pos.shape[0] - 1)],
            star[sel][:, None],
        )

        def field(j: int, bounds: Any = bounds, nc: Any = nc) -> tuple[Any, Any]:
            """(start, length) of field j (0-based after the address) for the selected lines;
            a field beyond the last comma has length 0."""
            if j + 1 > bounds.shape[1] - 1:
                z = np.zeros(bounds.shape[0], dtype=np.int64)
                return z, z
            a = bounds[:, j] + 1
            ln = np.where(j < nc, bounds[:, j + 1] - a, 0)
            return np.where(j < nc, a, 0), ln

        def num(j: int) -> tuple[Any, Any]:
            s, ln = field(j)
            return _field_matrix(buf, s.astype(np.int64), ln.astype(np.int64))

        def count(j: int) -> tuple[Any, Any]:
            s, ln = field(j)
            return _digits_count(buf, s.astype(np.int64), ln.astype(np.int64))

        def tod_of(j: int) -> tuple[Any, Any]:
            s, ln = field(j)
            return _digits_tod(buf, s.astype(np.int64), ln.astype(np.int64))

        def char(j: int) -> Any:
            s, ln = field(j)
            c = buf[np.clip(s, 0, L - 1)]
            return np.where(ln == 1, c, np.where(ln == 0, 0, 255)).astype(np.uint8)

        ok = np.ones(sel.size, dtype=bool)
        m = sel.size
        if name == "GGA":
            tod, k = tod_of(0)
            ok &= k
            lat_v, k = num(1)
            ok &= k
            lat, k = _fast_coord(lat_v, char(2), ord("S"), ord("N"), 90.0)
            ok &= k
            lon_v, k = num(3)
            ok &= k
            lon, k = _fast_coord(lon_v, char(4), ord("W"), ord("E"), 180.0)
            ok &= k
            qv, k = count(5)
            ok &= k & (np.isnan(qv) | ((qv == np.floor(qv)) & (qv >= 0) & (qv <= 9)))
            sv, k = count(6)
            ok &= k & (np.isnan(sv) | ((sv == np.floor(sv)) & (sv >= 0) & (sv <= 32767)))
            hdop, k = num(7)
            ok &= k
            alt, k = num(8)
            ok &= k
            sep, k = num(10)
            ok &= k
            age, k = num(12)
            ok &= k
            recs: Records = {
                "kind": np.full(m, K_GGA, np.int8),
                "tod_ms": tod,
                "day": np.full(m, -1, np.int64),
                "t_ns": np.full(m, NO_TIME, np.int64),
                "lat_deg": lat,
                "lon_deg": lon,
                "h_m": alt + np.where(np.isnan(sep), 0.0, sep),
                "quality": np.where(np.isnan(qv), 0, qv).astype(np.int8),
                "sats": np.where(np.isnan(sv), -1, sv).astype(np.int16),
                "hdop": hdop,
                "h_acc_m": np.full(m, np.nan),
                "speed_mps": np.full(m, np.nan),
                "course_deg": np.full(m, np.nan),
                "corr_age_s": age,
            }
        else:
            tod, k = tod_of(0)
            ok &= k
            status = char(1)
            lat_v, k = num(2)
            ok &= k
            lat, k = _fast_coord(lat_v, char(3), ord("S"), ord("N"), 90.0)
            ok &= k
            lon_v, k = num(4)
            ok &= k
            lon, k = _fast_coord(lon_v, char(5), ord("W"), ord("E"), 180.0)
            ok &= k
            sog, k = num(6)
            ok &= k
            cog, k = num(7)
            ok &= k
            ds, dl = field(8)
            ok &= (dl == 6) | (dl == 0)
            dig = buf[np.clip(ds[:, None] + np.arange(6)[None, :], 0, L - 1)].astype(np.int64) - 48
            ok &= ((dig >= 0) & (dig <= 9)).all(axis=1) | (dl == 0)
            dd = dig[:, 0] * 10 + dig[:, 1]
            mo = dig[:, 2] * 10 + dig[:, 3]
            yy = dig[:, 4] * 10 + dig[:, 5]
            yy = yy + np.where(yy < 80, 2000, 1900)
            mdays = np.array((0, *_MDAYS), dtype=np.int64)
            mo_c = np.clip(mo, 0, 12)
            leap = (yy % 4 == 0) & ((yy % 100 != 0) | (yy % 400 == 0))
            okd = (mo >= 1) & (mo <= 12) & (dd >= 1) & (dd <= mdays[mo_c])
            okd &= ~((mo == 2) & (dd == 29) & ~leap)
            ok &= okd | (dl == 0)
            day = np.where(dl == 6, days_from_civil(yy, np.clip(mo, 1, 12), dd), -1)
            # mode field (index 11) when present; its first character decides the quality
            ms, ml = field(11)
            mode = np.where(ml > 0, buf[np.clip(ms, 0, L - 1)], 0)
            qtab = np.zeros(256, dtype=np.int8)
            for ch, qq in _MODE_QUALITY.items():
                qtab[ch[0]] = qq
            q = np.where(ml > 0, qtab[mode], np.where(status == ord("A"), 1, 0))
            q = np.where(status == ord("V"), 0, q)
            recs = {
                "kind": np.full(m, K_RMC, np.int8),
                "tod_ms": tod,
                "day": day.astype(np.int64),
                "t_ns": np.full(m, NO_TIME, np.int64),
                "lat_deg": lat,
                "lon_deg": lon,
                "h_m": np.full(m, np.nan),
                "quality": q.astype(np.int8),
                "sats": np.full(m, -1, np.int16),
                "hdop": np.full(m, np.nan),
                "h_acc_m": np.full(m, np.nan),
                "speed_mps": sog * KNOT_MPS,
                "course_deg": cog,
                "corr_age_s": np.full(m, np.nan),
            }
        good = np.flatnonzero(ok)
        recs = {k2_: v[good] for k2_, v in recs.items()}
        recs["line"] = sel[good]
        taken[sel[good]] = True
        out[name] = recs
        counts[name] = int(good.size)
    return out, taken, counts


# --------------------------------------------------------------------------------------------
# Fast path for the sentences of a live epoch
# --------------------------------------------------------------------------------------------

# One regex per sentence type accepts a subset of what the careful path accepts (plain
# unsigned numbers, hemispheres present, the usual field counts); what it matches, the careful
# path would take too, with the same values (same arithmetic below). Anything else, and any
# range check that fails, goes to `parse_sentence`, so errors are reported exactly as before.
_U = rb"(?:\d+\.?\d*|\.\d+)"  # unsigned number (a subset of _NUM_RE)
_S = rb"-?" + _U  # signed
_ANY = rb"[^,*]*"
_HEAD = rb"\$(?:[A-OQ-Z0-9][A-Z0-9])"  # a talker not starting with P (proprietary)
_TAIL = rb"\*([0-9A-Fa-f]{2})\Z"
_FAST_GGA = re.compile(
    _HEAD + rb"GGA,(\d{6}(?:\.\d*)?),(" + _U + rb"),([NS]),(" + _U + rb"),([EW]),(\d),(\d{1,4}),"
    rb"("
    + _U
    + rb")?,("
    + _S
    + rb")?,"
    + _ANY
    + rb",("
    + _S
    + rb")?,"
    + _ANY
    + rb",("
    + _U
    + rb")?,"
    + _ANY
    + _TAIL
)
_FAST_RMC = re.compile(
    _HEAD + rb"RMC,(\d{6}(?:\.\d*)?),(" + _ANY + rb"),(" + _U + rb"),([NS]),(" + _U + rb"),([EW]),"
    rb"(" + _U + rb")?,(" + _U + rb")?,(\d{6})?," + _ANY + rb"," + _ANY + rb"(?:,(" + _ANY + rb"))?"
    rb"(?:," + _ANY + rb")?" + _TAIL
)
_FAST_GST = re.compile(
    _HEAD
    + rb"GST,(\d{6}(?:\.\d*)?),"
    + _ANY
    + rb","
    + _ANY
    + rb","
    + _ANY
    + rb","
    + _ANY
    + rb",("
    + _U
    + rb")?,("
    + _U
    + rb")?,"
    + _ANY
    + _TAIL
)
_FAST_BY_TYPE = {b"GGA": _FAST_GGA, b"RMC": _FAST_RMC, b"GST": _FAST_GST}


def _fnum(g: bytes | None) -> float:
    return NAN if not g else float(g)


def _ftod(g: bytes) -> int:
    """`_tod_ms` of a field known to be digits (-1: out of range, for the careful path)."""
    v = float(g)
    hh = math.floor(v / 10000.0)
    mm = math.floor((v - hh * 10000.0) / 100.0)
    ss = v - hh * 10000.0 - mm * 100.0
    if hh >= 24 or mm >= 60 or ss >= 61.0:
        return -1
    return round(hh * 3_600_000.0 + mm * 60_000.0 + ss * 1000.0)


def _fcoord(g: bytes, hemi: bytes, limit: float) -> float:
    """`_coord` of an unsigned number with a valid hemisphere (NaN: out of range)."""
    v = float(g)
    deg = math.floor(v / 100.0)
    minutes = v - deg * 100.0
    out = deg + minutes / 60.0
    if minutes >= 60.0 or out > limit:
        return NAN
    return -out if hemi in (b"S", b"W") else out


def fast_sentence(line: bytes) -> tuple[str, Record] | None:
    """(type, record) of a clean GGA, RMC or GST sentence, exactly as `parse_sentence` gives
    it, with one regex match instead of a check per field; None for anything else (then
    `parse_sentence` decides, and reports any error)."""
    rx = _FAST_BY_TYPE.get(line[3:6])
    if rx is None:
        return None
    m = rx.match(line)
    if m is None or int(m.group(rx.groups), 16) != xor_checksum(line[1:-3]):
        return None
    g = m.groups()
    tod = _ftod(g[0])
    if tod < 0:
        return None
    kind = line[3:6]
    if kind == b"GGA":
        lat = _fcoord(g[1], g[2], 90.0)
        lon = _fcoord(g[3], g[4], 180.0)
        if lat != lat or lon != lon:
            return None
        sep = _fnum(g[9])
        h = _fnum(g[8]) + (0.0 if sep != sep else sep)
        rec: Record = (
            K_GGA,
            tod,
            -1,
            NO_TIME,
            lat,
            lon,
            h,
            int(g[5]),
            int(g[6]),
            _fnum(g[7]),
            NAN,
            NAN,
            NAN,
            _fnum(g[10]),
        )
        return "GGA", rec
    if kind == b"RMC":
        lat = _fcoord(g[2], g[3], 90.0)
        lon = _fcoord(g[4], g[5], 180.0)
        if lat != lat or lon != lon:
            return None
        try:
            day = _date_day(g[8] or b"")
        except SentenceError:
            return None
        status = g[1]
        mode = g[9] or b""
        q = _MODE_QUALITY.get(mode[:1], 0) if mode else (1 if status == b"A" else 0)
        if status == b"V":
            q = 0
        sog = _fnum(g[6])
        rec = (
            K_RMC,
            tod,
            day,
            NO_TIME,
            lat,
            lon,
            NAN,
            q,
            -1,
            NAN,
            NAN,
            sog * KNOT_MPS,
            _fnum(g[7]),
            NAN,
        )
        return "RMC", rec
    sd_lat, sd_lon = _fnum(g[1]), _fnum(g[2])
    h_acc = math.hypot(sd_lat, sd_lon) if sd_lat == sd_lat and sd_lon == sd_lon else NAN
    return "GST", (K_GST, tod, -1, NO_TIME, NAN, NAN, NAN, -1, -1, NAN, h_acc, NAN, NAN, NAN)
