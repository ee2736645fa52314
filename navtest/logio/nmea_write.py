"""NMEA 0183 writer: GGA, RMC and GST sentences of fixes (the one NMEA writer).

`nmea_epochs(fixes, ...)` writes the sentences of a FixArray; the simulated receivers, the
synthetic logs and the GGA a base station sends to an NTRIP caster (`gga_sentence`) all come
from it. `nmea_checksum(body)` gives the checksum digits of a sentence body.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from navtest.fixes import FixArray
from navtest.logio.nmea import xor_checksum
from navtest.logio.nmea_fields import KNOT_MPS

# GGA quality code -> RMC mode indicator (the writer)
_QUALITY_MODE = "NADARFEMSD"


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


def nmea_checksum(body: str) -> str:
    """The two hex digits of an NMEA checksum over `body` (between '$' and '*')."""
    return f"{xor_checksum(body.encode('ascii')):02X}"


def gga_sentence(
    t_utc_s: float,
    lat_deg: float,
    lon_deg: float,
    h_m: float,
    *,
    quality: int = 1,
    sats: int = 12,
    hdop: float = 0.9,
    geoid_sep_m: float = 0.0,
    corr_age_s: float | None = None,
    station_id: int | None = None,
    talker: str = "GN",
) -> bytes:
    """One GGA sentence (by `nmea_epochs`, the one NMEA writer). `h_m` is the
    ellipsoidal height; it is written as altitude above the geoid (h - geoid_sep_m) plus the
    separation, as receivers do, so h = alt + sep."""
    fix = FixArray.from_columns(
        t_ns=[round(t_utc_s * 1e9)],
        lat_deg=[lat_deg],
        lon_deg=[lon_deg],
        h_m=[h_m],
        quality=[quality],
        sats=[sats],
        hdop=[hdop],
        corr_age_s=[math.nan if corr_age_s is None else corr_age_s],
    )
    return nmea_epochs(
        fix, sentences=("GGA",), talker=talker, geoid_sep_m=geoid_sep_m, station_id=station_id
    )
