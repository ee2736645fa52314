"""u-blox UBX frames: checksum and NAV-PVT decoding into records.

Frame: 0xB5 0x62, class, id, little-endian uint16 payload length, payload, CK_A, CK_B
(8-bit Fletcher over class..payload). Only NAV-PVT (0x01 0x07, 92 bytes) yields fixes; other
messages are counted by name.
"""

from __future__ import annotations

import math
import struct
from itertools import accumulate
from typing import Any

from navtest.logio.records import K_PVT, NO_TIME, NS_PER_DAY, day_of

SYNC = b"\xb5\x62"
#: the longest payload we accept; real receivers stay far below (bigger = a corrupt header)
MAX_PAYLOAD = 8192

NAMES = {
    (0x01, 0x01): "UBX-NAV-POSECEF",
    (0x01, 0x02): "UBX-NAV-POSLLH",
    (0x01, 0x03): "UBX-NAV-STATUS",
    (0x01, 0x04): "UBX-NAV-DOP",
    (0x01, 0x07): "UBX-NAV-PVT",
    (0x01, 0x11): "UBX-NAV-VELECEF",
    (0x01, 0x12): "UBX-NAV-VELNED",
    (0x01, 0x13): "UBX-NAV-HPPOSECEF",
    (0x01, 0x14): "UBX-NAV-HPPOSLLH",
    (0x01, 0x20): "UBX-NAV-TIMEGPS",
    (0x01, 0x21): "UBX-NAV-TIMEUTC",
    (0x01, 0x22): "UBX-NAV-CLOCK",
    (0x01, 0x26): "UBX-NAV-TIMELS",
    (0x01, 0x35): "UBX-NAV-SAT",
    (0x01, 0x36): "UBX-NAV-COV",
    (0x01, 0x3B): "UBX-NAV-SVIN",
    (0x01, 0x3C): "UBX-NAV-RELPOSNED",
    (0x01, 0x43): "UBX-NAV-SIG",
    (0x01, 0x61): "UBX-NAV-EOE",
    (0x02, 0x13): "UBX-RXM-SFRBX",
    (0x02, 0x15): "UBX-RXM-RAWX",
    (0x02, 0x32): "UBX-RXM-RTCM",
    (0x05, 0x00): "UBX-ACK-NAK",
    (0x05, 0x01): "UBX-ACK-ACK",
    (0x06, 0x8A): "UBX-CFG-VALSET",
    (0x06, 0x8B): "UBX-CFG-VALGET",
    (0x0A, 0x04): "UBX-MON-VER",
    (0x0A, 0x09): "UBX-MON-HW",
    (0x0A, 0x36): "UBX-MON-COMMS",
    (0x0A, 0x38): "UBX-MON-RF",
    (0x0D, 0x01): "UBX-TIM-TP",
    (0x10, 0x02): "UBX-ESF-MEAS",
    (0x10, 0x03): "UBX-ESF-RAW",
    (0x10, 0x10): "UBX-ESF-STATUS",
    (0x10, 0x15): "UBX-ESF-INS",
    (0x28, 0x01): "UBX-HNR-PVT",
}

_PVT = struct.Struct("<IHBBBBBBIiBBBBiiiiIIiiiiiIIHBBBBBBi")


def checksum(body: bytes) -> bytes:
    """The two UBX checksum bytes (CK_A, CK_B) of class + id + length + payload.

    CK_A is the byte sum and CK_B the sum of the running CK_A values (both mod 256); the
    mod can be taken at the end, so sum() and accumulate() do it at C speed.
    """
    return bytes((sum(body) & 0xFF, sum(accumulate(body)) & 0xFF))


def name_of(cls: int, mid: int) -> str:
    """Message name, e.g. "UBX-NAV-PVT", or "UBX-0x01-0x07" when unknown."""
    return NAMES.get((cls, mid), f"UBX-0x{cls:02X}-0x{mid:02X}")


def pvt_quality(fix_type: int, flags: int) -> int:
    """GGA quality code of a NAV-PVT solution.

    carrSoln 2 (fixed) -> 4, 1 (float) -> 5, diffSoln -> 2, 2D/3D/GNSS+DR -> 1,
    dead reckoning only -> 6, no fix / time only / gnssFixOK clear -> 0.
    """
    if fix_type == 1:
        return 6
    if fix_type not in (2, 3, 4) or not flags & 0x01:
        return 0
    carr = (flags >> 6) & 0x03
    if carr == 2:
        return 4
    if carr == 1:
        return 5
    if flags & 0x02:
        return 2
    return 1


def parse_nav_pvt(payload: bytes) -> dict[str, Any] | None:
    """A record ({record column: value}, see records.REC_COLUMNS) from a NAV-PVT payload (92
    bytes; longer is accepted). None when the receiver has no valid UTC time of day yet.
    Raises ValueError for a short payload or a value out of its range (latitude beyond
    +-90 deg, longitude beyond +-180 deg, height beyond +-100 km, negative ground speed,
    heading beyond +-360 deg, nano beyond +-1 s)."""
    if len(payload) < 92:
        raise ValueError(f"NAV-PVT payload of {len(payload)} bytes, expected 92")
    (
        _itow,
        year,
        month,
        day,
        hour,
        minute,
        sec,
        valid,
        _tacc,
        nano,
        fix_type,
        flags,
        _flags2,
        num_sv,
        lon,
        lat,
        height,
        _hmsl,
        h_acc,
        _v_acc,
        _vel_n,
        _vel_e,
        _vel_d,
        g_speed,
        head_mot,
        _s_acc,
        _head_acc,
        _pdop,
        _flags3,
        *_rest,
    ) = _PVT.unpack_from(payload)
    if not -1_000_000_000 <= nano <= 1_000_000_000:
        raise ValueError(f"NAV-PVT nano {nano} is outside +-1e9 ns")
    valid_date = bool(valid & 0x01)
    valid_time = bool(valid & 0x02)
    if not valid_time or hour > 23 or minute > 59 or sec > 60:
        return None
    tod_ns = ((hour * 60 + minute) * 60 + sec) * 1_000_000_000 + nano
    # The epoch key is the time of day to the ms (GGA of the same epoch matches it); `nano`
    # may carry it across midnight either way, so day and time of day are split afterwards.
    # (a year past 2200 is a corrupt frame: its time would not fit int64 nanoseconds)
    if valid_date and 1 <= month <= 12 and 1 <= day <= 31 and 1980 <= year <= 2200:
        dday = day_of(year, month, day)
        t_ns = dday * NS_PER_DAY + tod_ns
        total_ms = dday * 86_400_000 + round(tod_ns / 1e6)
        rec_day, tod_ms = divmod(total_ms, 86_400_000)
    else:
        rec_day = -1
        t_ns = NO_TIME
        tod_ms = round(tod_ns / 1e6) % 86_400_000
    q = pvt_quality(fix_type, flags)
    has_pos = fix_type in (2, 3, 4) and bool(flags & 0x01)
    if has_pos and not (abs(lat) <= 900_000_000 and abs(lon) <= 1_800_000_000):
        raise ValueError(f"NAV-PVT position lat {lat / 1e7} deg, lon {lon / 1e7} deg out of range")
    if has_pos and abs(height) > 100_000_000:
        raise ValueError(f"NAV-PVT height {height / 1e3} m is beyond +-100 km")
    if g_speed < 0 or abs(head_mot) > 36_000_000:
        raise ValueError(
            f"NAV-PVT ground speed {g_speed / 1e3} m/s / heading {head_mot / 1e5} deg out of range"
        )
    lat_deg = lat / 1e7 if has_pos else math.nan
    lon_deg = lon / 1e7 if has_pos else math.nan
    # ellipsoidal height (not hMSL): FixArray.h_m is the WGS84 height, like GGA alt + sep
    h_m = height / 1e3 if has_pos else math.nan
    return {
        "kind": K_PVT,
        "tod_ms": tod_ms,
        "day": rec_day,
        "t_ns": t_ns,
        "lat_deg": lat_deg,
        "lon_deg": lon_deg,
        "h_m": h_m,
        "quality": q,
        "sats": num_sv,
        "h_acc_m": h_acc / 1e3,
        "speed_mps": g_speed / 1e3,
        "course_deg": head_mot / 1e5,
    }
