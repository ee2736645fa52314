r"""NMEA 0183 field values: the GGA, RMC, VTG and GST fields of framed sentences into records.

`take_records(...)` is the second stage of `navtest.logio.nmea.parse_lines`: given sentences
already framed (checksum and address checked, type known), it reads every value of every
sentence in one vectorised call per kind of field, whatever the mix of types, and returns the
records (see records.py); a sentence with too few fields or a field that fails its check is
rejected [bad_field] into the parse's `Rejects`.

Field rules: numbers are ``[+-]?(\d+\.?\d*|\.\d+)`` of at most 24 characters, an empty field
is missing; time hhmmss[.ss] < 24 h, (d)ddmm.mm with minutes < 60 and |lat| <= 90,
|lon| <= 180, hemisphere N/S/E/W, |altitude| and |geoid separation| <= 100 km, quality 0..9,
satellites 0..32767, ddmmyy a calendar date.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import numpy.typing as npt

from navtest.logio.records import (
    K_GGA,
    K_GST,
    K_RMC,
    K_VTG,
    REC_COLUMNS,
    Records,
    days_from_civil,
    empty_records,
)

KNOT_MPS = 1852.0 / 3600.0
KMH_MPS = 1.0 / 3.6
#: the largest |altitude| or |geoid separation| a GGA may give (m)
MAX_HEIGHT_M = 100_000.0

#: each record column's missing value
_REC_FILL = {name: fill for name, _dt, fill in REC_COLUMNS}

_NUM_RE = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)\Z")

# RMC/GNS mode indicator -> GGA quality code
_MODE_QUALITY = {b"A": 1, b"D": 2, b"P": 2, b"R": 4, b"F": 5, b"E": 6, b"M": 7, b"S": 8, b"N": 0}

# Days in each month (leap February allowed; validated against the year below).
_MDAYS = (31, 29, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31)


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


class Rejects:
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


#: sentence kind (records' `kind`) -> sentence type
KIND_NAME = {K_GGA: "GGA", K_RMC: "RMC", K_VTG: "VTG", K_GST: "GST"}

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
    for k in KIND_NAME
}
_HOW_COLS: dict[str, list[tuple[int, list[int]]]] = {
    how: [
        (k, [c for c, sl in enumerate(sl2 for sl2 in _SLOTS if sl2[1] == k) if sl[3] in hows])
        for k in KIND_NAME
    ]
    for how, hows in (("num", ("num",)), ("tod", ("tod",)), ("q", ("q", "sats")))
}
_HOW_COLS = {h: [(k, cols) for k, cols in v if cols] for h, v in _HOW_COLS.items()}


def take_records(
    buf: npt.NDArray[np.uint8],
    cpos: npt.NDArray[np.int64],
    kc: npt.NDArray[np.int64],
    nf: npt.NDArray[np.int64],
    star: npt.NDArray[np.int64],
    dpos: npt.NDArray[np.int64],
    kind: npt.NDArray[np.int8],
    rej: Rejects,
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
    rows_of = {k: np.flatnonzero(kind == k) for k in KIND_NAME}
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
        name = KIND_NAME[int(kind[r])]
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
                rej.add(int(dpos[r]), "bad_field", f"{KIND_NAME[k]} {what} {text!r} is not valid")
                alive[r] = False
    # -- the records ---------------------------------------------------------------------------
    recs = empty_records(m)
    recs["kind"][:] = kind

    def put(col: str, slot: str, v: Any = None) -> None:
        x = val[slot] if v is None else v
        dst = recs[col]
        if dst.dtype.kind == "i" and x.dtype.kind == "f":
            # a NaN, infinite or huge value (of a sentence rejected above) gets the column's
            # missing value, not whatever a cast to int64 makes of it
            x = np.where(np.abs(x) < 2.0**62, x, _REC_FILL[col])
        dst[spans[slot][0]] = x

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
