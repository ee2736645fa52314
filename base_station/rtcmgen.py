"""RTCM3 message bits for the simulated base, and the few fields the base reads back.

Builds real RTCM 10403.3 payloads bit by bit (field widths from the standard, as tabulated by
pyrtcm) and wraps them with navtest.rtcm.build_frame (header + CRC-24Q):
- 1005: stationary antenna reference point (ECEF, 0.1 mm),
- MSM4 / MSM7 (1074/1077 GPS, 1084/1087 GLONASS, 1094/1097 Galileo, 1124/1127 BeiDou) with
  observation-like content for a plausible set of satellites, so frame sizes are realistic,
- 1230: GLONASS code-phase biases.
Also decodes 1005/1006 (antenna position) and the epoch time / multiple-message bit of
observation messages, which the base uses for status, epoch batching and replay pacing.
Pure functions over bytes; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pyproj import Transformer

from navtest.frame import Origin
from navtest.rtcm import HEADER_LEN, build_frame, message_type

_ECEF_TO_LLH = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
_LLH_TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)

SPEED_OF_LIGHT_MPS = 299_792_458.0
#: one millisecond of range (m), the unit of MSM rough ranges
RANGE_MS_M = SPEED_OF_LIGHT_MPS / 1000.0

#: MSM message numbers per constellation: (MSM4, MSM7)
MSM_NUMBERS = {"GPS": (1074, 1077), "GLO": (1084, 1087), "GAL": (1094, 1097), "BDS": (1124, 1127)}
#: observation message numbers whose bit 54 (GPS-like) or 51 (GLONASS 1009-1012) says whether
#: more observation messages of the same epoch follow
_MSM_RANGES = [(1071, 1077), (1081, 1087), (1091, 1097), (1101, 1107), (1111, 1117),
               (1121, 1127), (1131, 1137)]  # fmt: skip


def geodetic_to_ecef(o: Origin) -> tuple[float, float, float]:
    """ECEF (x, y, z) metres of a WGS84 point."""
    x, y, z = _LLH_TO_ECEF.transform(o.lon_deg, o.lat_deg, o.h_m)
    return float(x), float(y), float(z)


def ecef_to_geodetic(x: float, y: float, z: float) -> Origin:
    """WGS84 (lat_deg, lon_deg, h_m) of an ECEF point in metres."""
    lon, lat, h = _ECEF_TO_LLH.transform(x, y, z)
    return Origin(float(lat), float(lon), float(h))


# ----------------------------------------------------------------------------- bit I/O


class BitWriter:
    """MSB-first bit packer."""

    def __init__(self) -> None:
        self._v = 0
        self.nbits = 0

    def u(self, value: int, n: int) -> BitWriter:
        """Append an unsigned n-bit field (raises if it does not fit)."""
        if value < 0 or value >= (1 << n):
            raise ValueError(f"{value} does not fit in {n} unsigned bits")
        self._v = (self._v << n) | value
        self.nbits += n
        return self

    def s(self, value: int, n: int) -> BitWriter:
        """Append a two's-complement signed n-bit field."""
        if not -(1 << (n - 1)) <= value < (1 << (n - 1)):
            raise ValueError(f"{value} does not fit in {n} signed bits")
        return self.u(value & ((1 << n) - 1), n)

    def to_bytes(self) -> bytes:
        """The bits, zero-padded to whole bytes."""
        pad = (-self.nbits) % 8
        return (self._v << pad).to_bytes((self.nbits + pad) // 8, "big")


def get_bits(payload: bytes, start: int, n: int, *, signed: bool = False) -> int:
    """The n-bit field at bit `start` (MSB first) of `payload`; raises ValueError if short."""
    if start + n > len(payload) * 8:
        raise ValueError(f"field at bit {start}+{n} beyond a {len(payload)}-byte payload")
    first, last = start // 8, (start + n - 1) // 8
    chunk = int.from_bytes(payload[first : last + 1], "big")
    shift = (last + 1) * 8 - (start + n)
    v = (chunk >> shift) & ((1 << n) - 1)
    if signed and v >> (n - 1):
        v -= 1 << n
    return v


# ----------------------------------------------------------------------------- 1005 / 1006


def msg_1005(station_id: int, ecef_m: tuple[float, float, float]) -> bytes:
    """A 1005 frame: stationary RTK reference station ARP, GPS+GLONASS+Galileo indicated."""
    x, y, z = (round(c * 10000.0) for c in ecef_m)  # DF025-027: 0.0001 m
    w = BitWriter()
    w.u(1005, 12).u(station_id, 12).u(0, 6)  # DF002, DF003, DF021 ITRF year
    w.u(1, 1).u(1, 1).u(1, 1).u(0, 1)  # DF022 GPS, DF023 GLO, DF024 GAL, DF141 reference station
    w.s(x, 38).u(0, 1).u(0, 1)  # DF025, DF142 single oscillator, DF001 reserved
    w.s(y, 38).u(0, 2)  # DF026, DF364 quarter cycle indicator
    w.s(z, 38)  # DF027
    return build_frame(w.to_bytes())


@dataclass(frozen=True)
class StationPosition:
    """Antenna reference point from a 1005/1006 message."""

    station_id: int
    ecef_m: tuple[float, float, float]
    antenna_height_m: float | None

    def geodetic(self) -> Origin:
        """WGS84 lat/lon/h of the ARP."""
        return ecef_to_geodetic(*self.ecef_m)


def parse_station(payload: bytes) -> StationPosition | None:
    """The ARP of a 1005/1006 payload (None for other message types); ValueError if short."""
    mt = message_type(payload)
    if mt not in (1005, 1006):
        return None
    sid = get_bits(payload, 12, 12)
    x = get_bits(payload, 34, 38, signed=True) * 1e-4
    y = get_bits(payload, 74, 38, signed=True) * 1e-4
    z = get_bits(payload, 114, 38, signed=True) * 1e-4
    ah = get_bits(payload, 152, 16) * 1e-4 if mt == 1006 else None
    return StationPosition(sid, (x, y, z), ah)


def is_observation(mt: int) -> bool:
    """True for observation messages (legacy 1001-1004/1009-1012 and every MSM)."""
    return 1001 <= mt <= 1004 or 1009 <= mt <= 1012 or any(a <= mt <= b for a, b in _MSM_RANGES)


def obs_epoch(payload: bytes) -> tuple[int, bool] | None:
    """(epoch time field in ms, more observation messages of this epoch follow) of an
    observation payload; None for other messages. GLONASS epochs are ms of the day (DF034),
    the others ms of the week (DF004; BeiDou in BDT)."""
    mt = message_type(payload)
    if not is_observation(mt):
        return None
    try:
        if 1009 <= mt <= 1012:
            return get_bits(payload, 24, 27), bool(get_bits(payload, 51, 1))
        if 1081 <= mt <= 1087:
            return get_bits(payload, 27, 27), bool(get_bits(payload, 54, 1))
        return get_bits(payload, 24, 30), bool(get_bits(payload, 54, 1))
    except ValueError:
        return None


def frame_epoch(frame: bytes) -> tuple[int, bool] | None:
    """obs_epoch of a whole frame (header + payload + CRC)."""
    n = ((frame[1] & 0x03) << 8) | frame[2]
    return obs_epoch(frame[HEADER_LEN : HEADER_LEN + n])


# ----------------------------------------------------------------------------- MSM


@dataclass
class SimSatellite:
    """A satellite in the simulated sky: range (m) oscillating around `mid_m` by `amp_m` with
    the orbital period, so it stays in the physical 20,000-26,000 km band forever."""

    prn: int
    mid_m: float
    amp_m: float
    phase_rad: float
    cnr_dbhz: float
    glo_channel: int = 0
    range_m: float = 0.0
    rate_mps: float = 0.0
    lock_s: float = 0.0


#: signal ids per constellation (RTCM DF395 bit positions 1..32): L1C+L2W / L1C+L2C / E1C+E5b /
#: B1I+B2I, as common dual-frequency bases send
SIGNALS = {"GPS": (2, 15), "GLO": (2, 9), "GAL": (2, 14), "BDS": (2, 14)}
_FREQ_HZ = {"GPS": 1575.42e6, "GLO": 1602.0e6, "GAL": 1575.42e6, "BDS": 1561.098e6}
#: orbital period used for the range oscillation (s), ~ half a sidereal day
_PERIOD_S = 43_082.0


class Sky:
    """A plausible set of satellites per constellation (deterministic seed); `at(t)` sets each
    satellite's range and range rate for Unix time t."""

    def __init__(self, seed: int = 7) -> None:
        rng = np.random.default_rng(seed)
        self.sats: dict[str, list[SimSatellite]] = {}
        self._t0: float | None = None
        counts = {"GPS": (32, 10), "GLO": (24, 7), "GAL": (36, 8), "BDS": (46, 9)}
        for gnss, (n_prn, n_vis) in counts.items():
            prns = sorted(int(p) for p in rng.choice(np.arange(1, n_prn + 1), n_vis, replace=False))
            self.sats[gnss] = [
                SimSatellite(
                    prn=p,
                    mid_m=float(rng.uniform(22.5e6, 23.5e6)),
                    amp_m=float(rng.uniform(1.5e6, 2.5e6)),
                    phase_rad=float(rng.uniform(0, 2 * math.pi)),
                    cnr_dbhz=float(rng.uniform(36, 50)),
                    glo_channel=int(rng.integers(-7, 7)) if gnss == "GLO" else 0,
                )
                for p in prns
            ]

    def at(self, t_unix_s: float) -> None:
        """Set every satellite's range, range rate and lock time for time t."""
        if self._t0 is None:
            self._t0 = t_unix_s
        w = 2 * math.pi / _PERIOD_S
        for sats in self.sats.values():
            for s in sats:
                a = w * t_unix_s + s.phase_rad
                s.range_m = s.mid_m + s.amp_m * math.sin(a)
                s.rate_mps = s.amp_m * w * math.cos(a)
                s.lock_s = t_unix_s - self._t0


def _lock_indicator_msm4(lock_s: float) -> int:
    # DF402: 0 <32 ms ... 15 >= 524.288 s (roughly doubling)
    if lock_s < 0.032:
        return 0
    return min(15, int(math.log2(lock_s / 0.032)) + 1)


def msg_msm(
    gnss: str,
    msm: int,
    station_id: int,
    epoch_ms: int,
    sats: list[SimSatellite],
    *,
    more_follow: bool,
    iods: int = 0,
) -> bytes:
    """An MSM4 or MSM7 frame for `sats` of `gnss` (GPS|GLO|GAL|BDS) at epoch `epoch_ms`
    (ms of week; GLONASS: ms of day, with day of week 0), every satellite tracked on both
    signals of SIGNALS[gnss]."""
    if msm not in (4, 7):
        raise ValueError(f"MSM{msm}: expected 4 or 7")
    number = MSM_NUMBERS[gnss][0 if msm == 4 else 1]
    sigs = SIGNALS[gnss]
    w = BitWriter()
    w.u(number, 12).u(station_id, 12)
    if gnss == "GLO":
        w.u(0, 3).u(epoch_ms % 86_400_000, 27)  # DF416 day of week, DF034 tk
    else:
        w.u(epoch_ms % 604_800_000, 30)  # DF004 (BDT for BeiDou: close enough here)
    w.u(1 if more_follow else 0, 1).u(iods, 3).u(0, 7)  # DF393, DF409, DF001
    w.u(0, 2).u(0, 2).u(0, 1).u(0, 3)  # DF411, DF412, DF417, DF418
    sat_mask = 0
    for s in sats:
        sat_mask |= 1 << (64 - s.prn)
    sig_mask = 0
    for sg in sigs:
        sig_mask |= 1 << (32 - sg)
    w.u(sat_mask, 64).u(sig_mask, 32)
    ordered = sorted(sats, key=lambda s: s.prn)
    ncell = len(ordered) * len(sigs)
    w.u((1 << ncell) - 1, ncell)  # DF396: every satellite on every signal
    rough_ms = []
    for s in ordered:
        r_ms = s.range_m / RANGE_MS_M
        whole = int(r_ms)
        frac = round((r_ms - whole) * 1024) % 1024
        rough_ms.append((whole, frac, (whole + frac / 1024.0) * RANGE_MS_M))
    for whole, _f, _r in rough_ms:
        w.u(min(whole, 254), 8)  # DF397
    if msm == 7:
        for s in ordered:
            w.u((s.glo_channel + 7) if gnss == "GLO" else 0, 4)  # extended sat info
    for _w, frac, _r in rough_ms:
        w.u(frac, 10)  # DF398
    if msm == 7:
        for s in ordered:
            w.s(max(-8191, min(8191, round(s.rate_mps))), 14)  # DF399
    # per cell: the fine part is the observation minus the rough range
    fine_pr, fine_ph, lock, cnr, fine_rate = [], [], [], [], []
    for (_w, _f, rough_m), s in zip(rough_ms, ordered, strict=True):
        for k, _sg in enumerate(sigs):
            d_m = s.range_m - rough_m + (0.3 if k else 0.0)  # inter-frequency bias
            wl = SPEED_OF_LIGHT_MPS / (_FREQ_HZ[gnss] * (0.78 if k else 1.0))
            # phase carries an arbitrary integer ambiguity; keep it inside the fine range
            ph_m = d_m + ((s.prn * 37 + k * 11) % 50) * wl * 0.01
            fine_pr.append(d_m / RANGE_MS_M)
            fine_ph.append(ph_m / RANGE_MS_M)
            lock.append(s.lock_s)
            cnr.append(s.cnr_dbhz - 3.0 * k)
            fine_rate.append(s.rate_mps - round(s.rate_mps))
    if msm == 4:
        for v in fine_pr:
            w.s(max(-16383, min(16383, round(v * 2**24))), 15)  # DF400
        for v in fine_ph:
            w.s(max(-(2**21) + 1, min(2**21 - 1, round(v * 2**29))), 22)  # DF401
        for v in lock:
            w.u(_lock_indicator_msm4(v), 4)  # DF402
        for _ in lock:
            w.u(0, 1)  # DF420
        for v in cnr:
            w.u(max(1, min(63, round(v))), 6)  # DF403
    else:
        for v in fine_pr:
            w.s(max(-(2**19) + 1, min(2**19 - 1, round(v * 2**29))), 20)  # DF405
        for v in fine_ph:
            w.s(max(-(2**23) + 1, min(2**23 - 1, round(v * 2**31))), 24)  # DF406
        for v in lock:
            w.u(min(1023, int(v * 1000 / 1024) // 64 + 1 if v > 0 else 0), 10)  # DF407
        for _ in lock:
            w.u(0, 1)  # DF420
        for v in cnr:
            w.u(max(1, min(1023, round(v * 16))), 10)  # DF408
        for v in fine_rate:
            w.s(max(-16383, min(16383, round(v * 10000))), 15)  # DF404
    return build_frame(w.to_bytes())


def msg_1230(station_id: int, biases_m: tuple[float, float, float, float]) -> bytes:
    """A 1230 frame: GLONASS L1 C/A, L1 P, L2 C/A, L2 P code-phase biases (0.02 m units)."""
    w = BitWriter()
    w.u(1230, 12).u(station_id, 12).u(1, 1).u(0, 3).u(0b1111, 4)
    for b in biases_m:
        w.s(round(b / 0.02), 16)
    return build_frame(w.to_bytes())
