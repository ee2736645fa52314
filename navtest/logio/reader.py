"""Whole-file readers: the format is found from the content, then bytes -> (FixArray, report).

* Receiver logs (NMEA text, UBX, RTCM3, any mix) go through StreamDecoder, the same code
  rover_agent runs on a live receiver, fed in large chunks.
* CSV of fixes (header row) and TUM trajectories are recognised from their first data line.
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from navtest.errors import ParseError
from navtest.fixes import COLUMN_NAMES, COLUMNS, FixArray
from navtest.frame import LocalFrame
from navtest.logio import tum
from navtest.logio.report import MAX_EXAMPLES, InputReport, read_input_bytes
from navtest.logio.stream import StreamDecoder
from navtest.quality import QUALITY_NAMES

_RTCM_START = re.compile(rb"\xd3[\x00-\x03]")
#: bytes of NMEA text processed per vectorised block (bounds the temporary memory)
CHUNK_BYTES = 8 << 20
_WS = b" \t\r\n\x00"

ASSUMED_QUALITY_NOTE = (
    "{what} carries no solution type: every fix was taken as RTK fixed (quality 4)"
)


def skip_header(data: bytes) -> tuple[int, int]:
    """(offset of the first data byte, lines skipped): leading blank and '#' comment lines,
    by the same rule as StreamDecoder."""
    pos = 0
    n = len(data)
    lines = 0
    while pos < n:
        b = data[pos]
        if b in _WS:
            if b == 0x0A:
                lines += 1
            pos += 1
        elif b == 0x23:
            nl = data.find(b"\n", pos)
            if nl < 0:
                pos = n
            else:
                pos = nl + 1
                lines += 1
        else:
            break
    # back up to the start of the line holding the first data byte (keeps line numbers and
    # the careful path's view of that line identical to the stream's)
    ls = data.rfind(b"\n", 0, pos) + 1
    return ls, lines


def _parse_stream(data: bytes, source: str) -> tuple[FixArray, InputReport]:
    """Receiver bytes of a whole file through the live StreamDecoder, fed in CHUNK_BYTES
    pieces (bounds the temporary memory of the vectorised parse)."""
    dec = StreamDecoder(source, max_pending=None, date_fallback="epoch")
    parts = []
    view = memoryview(data)
    for i in range(0, len(data), CHUNK_BYTES):
        parts.append(dec.feed_array(view[i : i + CHUNK_BYTES]))
    parts.append(dec.flush_array())
    return FixArray.concat(parts), dec.report()


# --------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------

#: accepted CSV column names (lower case) -> canonical name
CSV_COLUMNS: dict[str, str] = {
    **dict.fromkeys(("t_ns", "time_ns", "timestamp_ns"), "t_ns"),
    **dict.fromkeys(("t_s", "time", "timestamp", "t", "unix_s", "time_s", "utc"), "t_s"),
    **dict.fromkeys(("lat_deg", "lat", "latitude"), "lat_deg"),
    **dict.fromkeys(("lon_deg", "lon", "lng", "long", "longitude"), "lon_deg"),
    **dict.fromkeys(("h_m", "h", "height", "height_m", "alt", "alt_m", "altitude"), "h_m"),
    **dict.fromkeys(("east_m", "e", "x", "x_m"), "east_m"),
    **dict.fromkeys(("north_m", "n", "y", "y_m"), "north_m"),
    **dict.fromkeys(("up_m", "u", "z", "z_m"), "up_m"),
    **dict.fromkeys(("quality", "fix_quality", "fix", "solution", "fix_type"), "quality"),
    **dict.fromkeys(("sats", "num_sats", "satellites", "num_sv", "numsv"), "sats"),
    "hdop": "hdop",
    **dict.fromkeys(("h_acc_m", "hacc_m", "h_acc"), "h_acc_m"),
    **dict.fromkeys(("speed_mps", "speed", "sog_mps"), "speed_mps"),
    "speed_kmh": "speed_kmh",
    **dict.fromkeys(("course_deg", "course", "cog", "cog_deg"), "course_deg"),
    **dict.fromkeys(("corr_age_s", "age", "diff_age"), "corr_age_s"),
    "seq": "seq",
}
_QUALITY_WORDS: dict[str, int] = {
    **QUALITY_NAMES,
    "fixed": 4,
    "rtk": 4,
    "float": 5,
    "dgnss": 2,
    "differential": 2,
    "gps": 1,
    "autonomous": 1,
    "3d": 1,
    "none": 0,
    "no_fix": 0,
    "dr": 6,
    "dead_reckoning": 6,
}


def _csv_time_ns(text: str) -> int:
    """Unix seconds (number) or ISO 8601 UTC ('Z' or no zone) -> ns since the epoch."""
    try:
        v = float(text)
    except ValueError:
        pass
    else:
        if not math.isfinite(v):
            raise ValueError(f"time {text!r} is not finite")
        return round(v * 1e9)
    s = text.strip()
    if s.endswith(("Z", "z")):
        s = s[:-1]
    elif s.endswith("+00:00"):
        s = s[:-6]
    t = np.datetime64(s, "ns")
    if np.isnat(t):
        raise ValueError(f"time {text!r} is not unix seconds or ISO 8601")
    return int(t.astype(np.int64))


def _csv_quality(text: str) -> int:
    t = text.strip().lower().replace(" ", "_").replace("-", "_")
    if t in _QUALITY_WORDS:
        return _QUALITY_WORDS[t]
    v = float(t)
    if v != int(v) or not 0 <= v <= 9:
        raise ValueError(f"quality {text!r} is not a GGA code 0..9 or a name")
    return int(v)


def _csv_float(text: str) -> float:
    t = text.strip()
    return math.nan if t == "" or t.lower() in ("nan", "none", "null", "na") else float(t)


_INT64 = 1 << 63
_POSITION = ("lat_deg", "lon_deg", "h_m")
#: the float columns a CSV row gives by their FixArray names (NaN when absent)
_CSV_FLOATS = tuple(
    k for k, (dt, _fill) in COLUMNS.items() if dt is np.float64 and k not in _POSITION
)
#: largest |east|, |north|, |up| of an ENU CSV row (further is not a place in a trial frame)
MAX_ENU_M = 1e7


def _bad_row(rep: InputReport, source: str, row_no: int, why: str) -> None:
    rep.errors["bad_row"] = rep.errors.get("bad_row", 0) + 1
    if len(rep.error_examples) < MAX_EXAMPLES:
        rep.error_examples.append(f"{source}:{row_no}: bad_row: {why}")


def _check_csv_row(
    t_ns: int,
    a: float,
    b: float,
    c: float,
    enu: bool,
    sats: int,
    seq: int,
    vals: tuple[float, ...],
) -> None:
    """Raise ValueError for a value out of its range: a time beyond int64 nanoseconds, a
    latitude beyond +-90 deg or longitude beyond +-180 deg (east/north/up beyond MAX_ENU_M),
    an infinite number, a satellite count beyond 0..32767, a negative or too large seq."""
    if not -_INT64 < t_ns < _INT64:
        raise ValueError(f"time {t_ns} ns is beyond the int64 nanosecond range")
    if any(math.isinf(x) for x in (a, b, c, *vals)):
        raise ValueError("a value is infinite")
    if enu:
        if max(abs(a), abs(b), abs(c)) > MAX_ENU_M:
            raise ValueError(f"east/north/up ({a}, {b}, {c}) m beyond {MAX_ENU_M:g} m")
    elif abs(a) > 90.0 or abs(b) > 180.0:
        raise ValueError(f"latitude {a} / longitude {b} deg out of range")
    if not -1 <= sats <= 32767:
        raise ValueError(f"satellite count {sats} is not 0..32767")
    if not -1 <= seq < _INT64:
        raise ValueError(f"seq {seq} is not 0..2^63-1")


def parse_csv_bytes(
    data: bytes, source: str = "<bytes>", *, frame: LocalFrame | None = None
) -> tuple[FixArray, InputReport]:
    """A CSV of fixes with a header row (column names: see CSV_COLUMNS / docs/inputs.md).

    Bad rows are counted ("bad_row") and skipped. Raises ParseError when the header names
    no time or no position column, or ENU columns are given without a frame.
    """
    rep = InputReport(source=source, format="csv", bytes_total=len(data))
    start, header_lines = skip_header(data)
    text = data[start:].decode("utf-8", "replace")
    sample = text[:4096]
    delim = (
        ";"
        if sample.count(";") > sample.count(",")
        else ("\t" if "\t" in sample.split("\n")[0] and "," not in sample.split("\n")[0] else ",")
    )
    # one item per line (a bare CR inside a line stays in it: that row is then bad_row)
    lines = [ln[:-1] if ln.endswith("\r") else ln for ln in text.split("\n")]
    reader = csv.reader(iter(lines), delimiter=delim)
    try:
        header = next(reader)
    except StopIteration:
        raise ParseError("bad_header", "CSV without a header row", source=source) from None
    except csv.Error as e:
        raise ParseError("bad_header", f"CSV header row: {e}", source=source) from None
    cols: dict[str, int] = {}
    unknown = []
    for i, name in enumerate(header):
        key = name.strip().lower()
        canon = CSV_COLUMNS.get(key)
        if canon is None:
            unknown.append(name)
        elif canon not in cols:
            cols[canon] = i
    hdr_line = header_lines + 1
    if "t_ns" not in cols and "t_s" not in cols:
        raise ParseError(
            "bad_header",
            f"CSV header {header!r} names no time column (t_ns, t_s/time/timestamp: unix "
            "seconds or ISO 8601)",
            source=source,
            line=hdr_line,
        )
    enu = "lat_deg" not in cols and "east_m" in cols and "north_m" in cols
    if not enu and not ("lat_deg" in cols and "lon_deg" in cols):
        raise ParseError(
            "bad_header",
            f"CSV header {header!r} names no position (lat_deg+lon_deg, or east_m+north_m)",
            source=source,
            line=hdr_line,
        )
    if enu and frame is None:
        raise ParseError(
            "needs_frame",
            "CSV positions are east_m/north_m: the trial's frame is needed to read them",
            source=source,
        )
    if unknown:
        rep.notes.append(f"CSV columns ignored: {', '.join(unknown)}")
    # one list per FixArray column; in an ENU CSV the position columns hold east/north/up
    # until the frame converts them below
    out: dict[str, list[Any]] = {k: [] for k in COLUMN_NAMES}
    pa, pb, pc = ("east_m", "north_m", "up_m") if enu else _POSITION
    while True:
        try:
            row = next(reader)
        except StopIteration:
            break
        except csv.Error as e:
            _bad_row(rep, source, hdr_line + reader.line_num - 1, str(e))
            continue
        row_no = hdr_line + reader.line_num - 1
        if not row or all(not c.strip() for c in row):
            continue
        if row[0].lstrip().startswith("#"):
            continue
        try:
            if len(row) < len(header):
                raise ValueError(f"{len(row)} values, the header has {len(header)}")

            def get(name: str, row: list[str] = row) -> str:
                i = cols.get(name)
                return row[i] if i is not None else ""

            t = int(get("t_ns")) if "t_ns" in cols else _csv_time_ns(get("t_s"))
            a, b = _csv_float(get(pa)), _csv_float(get(pb))
            c = _csv_float(get(pc)) if pc in cols else math.nan
            if enu and math.isnan(c):  # no up: on the frame's plane (NaN would void the fix)
                c = 0.0
            q = _csv_quality(get("quality")) if "quality" in cols and get("quality").strip() else 4
            sats = int(_csv_float(get("sats"))) if get("sats").strip() else -1
            floats = {k: _csv_float(get(k)) for k in _CSV_FLOATS}
            if "speed_mps" not in cols and "speed_kmh" in cols:
                floats["speed_mps"] = _csv_float(get("speed_kmh")) / 3.6
            seq = int(get("seq")) if get("seq").strip() else -1
            _check_csv_row(t, a, b, c, enu, sats, seq, tuple(floats.values()))
        except (ValueError, OverflowError) as e:
            _bad_row(rep, source, row_no, str(e))
            continue
        fix = {"t_ns": t, "lat_deg": a, "lon_deg": b, "h_m": c, "quality": q, "sats": sats}
        fix.update(floats, seq=seq)
        for k, v in fix.items():
            out[k].append(v)
    if "quality" not in cols:
        rep.notes.append(ASSUMED_QUALITY_NOTE.format(what="the CSV"))
    arrays = {k: np.asarray(v, dtype=COLUMNS[k][0]) for k, v in out.items()}
    if enu:
        assert frame is not None
        geodetic = frame.to_geodetic(*(arrays[k] for k in _POSITION))
        arrays.update(zip(_POSITION, geodetic, strict=True))
    fixes = FixArray.from_columns(**arrays)
    rep.epochs = len(fixes)
    rep.messages = {"csv_row": len(fixes)}
    return fixes, rep


def looks_like_csv(head: bytes) -> bool:
    """True if the first data line is a header row naming a known time column."""
    start, _ = skip_header(head)
    first = head[start:].split(b"\n", 1)[0].decode("utf-8", "replace")
    delim = (
        ";"
        if first.count(";") > first.count(",")
        else ("\t" if "\t" in first and "," not in first else ",")
    )
    names = {c.strip().lower() for c in first.split(delim)}
    return any(CSV_COLUMNS.get(n) in ("t_ns", "t_s") for n in names) and len(names) >= 3


# --------------------------------------------------------------------------------------------
# TUM
# --------------------------------------------------------------------------------------------


def tum_to_fixes(
    traj: tum.TumTrajectory, frame: LocalFrame | None, source: str = "<tum>"
) -> FixArray:
    """Fixes from a TUM trajectory: lat/lon files directly, ENU metres through `frame`.

    TUM has no solution type: quality is set to 4 (RTK fixed). Raises ParseError
    ("needs_frame") for an ENU trajectory without a frame, ("out_of_range") naming the first
    row whose time or position is out of range.
    """
    if traj.latlon:
        lat, lon, h = traj.xyz_m[:, 0], traj.xyz_m[:, 1], traj.xyz_m[:, 2]
    else:
        if frame is None:
            raise ParseError(
                "needs_frame",
                "TUM positions are ENU metres in the trial frame; give the trial (its origin) "
                "or mark the file lat/lon ('# timestamp lat lon h' header)",
                source=source,
            )
        lat, lon, h = frame.to_geodetic(traj.xyz_m[:, 0], traj.xyz_m[:, 1], traj.xyz_m[:, 2])
    n = len(traj)
    bad = np.abs(traj.t_s) >= _INT64 / 1e9
    what = "timestamp beyond the int64 nanosecond range"
    if traj.latlon:
        bad2 = (np.abs(traj.xyz_m[:, 0]) > 90.0) | (np.abs(traj.xyz_m[:, 1]) > 180.0)
        what2 = "latitude beyond +-90 deg or longitude beyond +-180 deg"
    else:
        bad2 = np.abs(traj.xyz_m).max(axis=1, initial=0.0) > MAX_ENU_M
        what2 = f"x, y or z beyond {MAX_ENU_M:g} m"
    for mask, why in ((bad, what), (bad2, what2)):
        if mask.any():
            row = int(np.flatnonzero(mask)[0])
            raise ParseError(
                "out_of_range",
                f"data row {row + 1}: {why}: {float(traj.t_s[row])} {traj.xyz_m[row].tolist()}",
                source=source,
            )
    return FixArray.from_columns(
        t_ns=np.rint(traj.t_s * 1e9).astype(np.int64),
        lat_deg=np.asarray(lat, dtype=np.float64),
        lon_deg=np.asarray(lon, dtype=np.float64),
        h_m=np.asarray(h, dtype=np.float64),
        quality=np.full(n, 4, dtype=np.int8),
    )


# --------------------------------------------------------------------------------------------
# entry points
# --------------------------------------------------------------------------------------------


def detect_format(data: bytes) -> str:
    """ "stream" (binary receiver protocols), "nmea", "csv", "tum" or "unknown"."""
    start, _ = skip_header(data)
    head = data[start : start + 65536]
    if not data.isascii():
        # Binary frames can span lines: only the stream decoder handles them. Text with
        # stray non-ASCII bytes but no UBX/RTCM3 frame start stays on the (faster) text path,
        # which gives the same result (the stray bytes are garbage either way).
        if b"\xb5\x62" in data or _RTCM_START.search(data) is not None or b"$" not in head:
            return "stream"
        return "nmea"
    if b"$" in head:
        return "nmea"
    if tum.looks_like_tum(head):
        return "tum"
    if looks_like_csv(head):
        return "csv"
    return "unknown"


def parse_log_bytes(
    data: bytes,
    source: str = "<bytes>",
    *,
    frame: LocalFrame | None = None,
    latlon: bool | None = None,
) -> tuple[FixArray, InputReport]:
    """Parse a whole receiver log / CSV / TUM held in memory. Returns (fixes, report).

    Malformed content is counted in the report; raises ParseError only when the content is
    none of the known formats or a TUM/CSV needs a frame that was not given.
    """
    kind = detect_format(data)
    if kind in ("stream", "nmea"):
        return _parse_stream(data, source)
    if kind == "csv":
        return parse_csv_bytes(data, source, frame=frame)
    if kind == "tum":
        traj = tum.parse_tum_bytes(data, source, latlon=latlon)
        fixes = tum_to_fixes(traj, frame, source)
        rep = InputReport(
            source=source,
            format="tum",
            bytes_total=len(data),
            epochs=len(fixes),
            messages={"pose": len(fixes)},
            notes=[ASSUMED_QUALITY_NOTE.format(what="TUM")],
        )
        return fixes, rep
    if not data.strip():
        return FixArray.empty(0), InputReport(source=source, format="empty", bytes_total=0)
    start, lines = skip_header(data)
    first = data[start : start + 60]
    raise ParseError(
        "unknown_format",
        f"not NMEA, UBX, RTCM3, CSV (header row with a time column) or TUM "
        f"(timestamp x y z qx qy qz qw); first data line starts {first!r}",
        source=source,
        line=lines + 1,
    )


def read_log(
    path: str | Path,
    *,
    frame: LocalFrame | None = None,
    latlon: bool | None = None,
) -> tuple[FixArray, InputReport]:
    """Read a receiver log, CSV of fixes or TUM trajectory (format from the content).

    `frame` converts ENU inputs (TUM, CSV east_m/north_m) to lat/lon; `latlon` forces the TUM
    lat/lon interpretation. Raises SourceError if the file cannot be read, ParseError for an
    unknown format (malformed content inside a known format is only counted).
    """
    p = Path(path)
    return parse_log_bytes(read_input_bytes(p), str(p), frame=frame, latlon=latlon)
