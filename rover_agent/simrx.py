"""The simulated rover receiver: a ByteSource that behaves like an RTK receiver on a serial
port. It takes RTCM3 through `write()` (the same path corrections take to a real receiver),
frames it with navtest.rtcm, learns the base antenna from 1005/1006, and emits NMEA
GGA + RMC + GST for the simulated robot's true position plus an error that depends on the
corrections, exactly as a real receiver would be parsed (navtest.logio.StreamDecoder).

Error model (`RxModel`, per axis, metres):
- RTK fixed while observations are fresh (age <= float_after_s) and the receiver has
  converged: white noise of sigma = 1 cm + 1 ppm of the baseline (vertical 1.5x).
- RTK float when corrections are older than float_after_s (default 5 s), and while
  converging after they come back: a Gauss-Markov bias of ~0.15 m (tau 20 s) + 3 cm noise.
- single when older than single_after_s (default 30 s) or no base position known: a slowly
  wandering bias of ~1.2 m (tau 120 s) + 0.3 m noise (vertical 2x).
- re-fix: after corrections return the receiver is float first and fixes after a random
  time-to-fix (lognormal, median `ttf_median_s` = 8 s, 3..45 s).
The biases evolve all the time, so a fix lost and regained jumps as real receivers do.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from navtest.fixes import FixArray
from navtest.frame import LocalFrame
from navtest.logio.nmea_write import nmea_epochs
from navtest.pacing import Pacer
from navtest.rtcm import CRC_LEN, HEADER_LEN, PREAMBLE, RtcmFramer, crc24q
from navtest.sources import ByteSource
from rover_agent.robot import NormalStream, Robot

FIXED, FLOAT, SINGLE = 4, 5, 1


@dataclass(frozen=True)
class RxParams:
    """Receiver error model settings (see module doc)."""

    float_after_s: float = 5.0
    single_after_s: float = 30.0
    ttf_median_s: float = 8.0
    fixed_sigma_m: float = 0.01
    fixed_ppm: float = 1.0
    float_bias_m: float = 0.15
    float_tau_s: float = 20.0
    float_noise_m: float = 0.03
    single_bias_m: float = 1.2
    single_tau_s: float = 120.0
    single_noise_m: float = 0.3
    speed_noise_mps: float = 0.02


Vec3 = tuple[float, float, float]


class RxModel:
    """Solution state and position error of the simulated receiver (pure: time is passed in)."""

    def __init__(self, params: RxParams, rng: np.random.Generator) -> None:
        self.p = params
        self.rng = rng
        self.normal = NormalStream(rng)
        self.quality = SINGLE
        self._float_since: float | None = None
        self._ttf_s = self._draw_ttf()
        self._last_t: float | None = None
        z = self.normal
        fb, sb = params.float_bias_m, params.single_bias_m
        self._float_bias: Vec3 = (fb * z(), fb * z(), fb * z())
        self._single_bias: Vec3 = (sb * z(), sb * z(), 2.0 * sb * z())

    def _draw_ttf(self) -> float:
        return float(np.clip(self.p.ttf_median_s * math.exp(0.5 * self.rng.normal()), 3.0, 45.0))

    def _gm(self, bias: Vec3, sigma: float, tau: float, dt: float) -> Vec3:
        """One step of a first-order Gauss-Markov process (per axis, stationary sigma)."""
        a = math.exp(-dt / tau)
        k = sigma * math.sqrt(1.0 - a * a)
        z = self.normal
        return (a * bias[0] + k * z(), a * bias[1] + k * z(), a * bias[2] + k * z())

    def step(
        self, t_s: float, corr_age_s: float | None, base_known: bool, baseline_m: float
    ) -> tuple[int, Vec3, float, float]:
        """Advance to time t_s; returns (GGA quality, ENU error (e, n, u) m, sigma_h m,
        sigma_v m)."""
        p = self.p
        z = self.normal
        dt = 0.0 if self._last_t is None else max(0.0, t_s - self._last_t)
        self._last_t = t_s
        self._float_bias = self._gm(self._float_bias, p.float_bias_m, p.float_tau_s, dt)
        self._single_bias = self._gm(self._single_bias, p.single_bias_m, p.single_tau_s, dt)
        usable = base_known and corr_age_s is not None
        if not usable or corr_age_s is None or corr_age_s > p.single_after_s:
            self.quality = SINGLE
            self._float_since = None
        elif corr_age_s > p.float_after_s:
            self.quality = FLOAT
            # an old fix degrades to float; converging again needs fresh corrections
            self._float_since = None
        elif self.quality != FIXED:
            if self._float_since is None:
                self._float_since = t_s
                self._ttf_s = self._draw_ttf()
            self.quality = FIXED if t_s - self._float_since >= self._ttf_s else FLOAT
        if self.quality == FIXED:
            sig = p.fixed_sigma_m + p.fixed_ppm * 1e-6 * baseline_m
            err = (sig * z(), sig * z(), 1.5 * sig * z())
            return FIXED, err, sig * math.sqrt(2.0), sig * 1.5
        if self.quality == FLOAT:
            b, s = self._float_bias, p.float_noise_m
            err = (b[0] + s * z(), b[1] + s * z(), b[2] + s * z())
            return FLOAT, err, p.float_bias_m * math.sqrt(2.0), p.float_bias_m * 2.0
        b, s = self._single_bias, p.single_noise_m
        err = (b[0] + s * z(), b[1] + s * z(), b[2] + 2.0 * s * z())
        return SINGLE, err, p.single_bias_m * math.sqrt(2.0), p.single_bias_m * 2.0


class EnuToGeodetic:
    """ENU metres about a WGS84 origin -> (lat_deg, lon_deg, h_m), in plain Python.

    The same maths as the pyproj topocentric pipeline of navtest.frame (ENU -> ECEF by the
    transposed topocentric rotation, ECEF -> geodetic by fixed-point iteration on the
    latitude, converged to < 1e-12 rad within a few km of the surface), at a tenth of the
    cost of a pyproj call per epoch. Tested against LocalFrame.to_geodetic.
    """

    A_M = 6378137.0
    F = 1.0 / 298.257223563
    E2 = F * (2.0 - F)

    def __init__(self, lat0_deg: float, lon0_deg: float, h0_m: float) -> None:
        la, lo = math.radians(lat0_deg), math.radians(lon0_deg)
        self.sl, self.cl, self.so, self.co = math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)
        n = self.A_M / math.sqrt(1.0 - self.E2 * self.sl * self.sl)
        self.x0 = (n + h0_m) * self.cl * self.co
        self.y0 = (n + h0_m) * self.cl * self.so
        self.z0 = (n * (1.0 - self.E2) + h0_m) * self.sl

    def __call__(self, e_m: float, n_m: float, u_m: float) -> Vec3:
        """(lat_deg, lon_deg, ellipsoidal h_m) of one ENU point."""
        sl, cl, so, co = self.sl, self.cl, self.so, self.co
        x = self.x0 - so * e_m - sl * co * n_m + cl * co * u_m
        y = self.y0 + co * e_m - sl * so * n_m + cl * so * u_m
        z = self.z0 + cl * n_m + sl * u_m
        a, e2 = self.A_M, self.E2
        p = math.hypot(x, y)
        lat = math.atan2(z, p * (1.0 - e2))
        for _ in range(5):
            s = math.sin(lat)
            nn = a / math.sqrt(1.0 - e2 * s * s)
            new = math.atan2(z + e2 * nn * s, p)
            if abs(new - lat) < 1e-14:
                lat = new
                break
            lat = new
        s, c = math.sin(lat), math.cos(lat)
        h = p * c + z * s - a * math.sqrt(1.0 - e2 * s * s)
        return math.degrees(lat), math.degrees(math.atan2(y, x)), h


def _whole_frames(data: bytes) -> list[tuple[int, bytes]] | None:
    """[(message type, frame)] when `data` is exactly a run of whole RTCM3 frames by their
    headers (as the agent writes them: each correction sample holds whole frames), else
    None. CRCs are not checked here."""
    out: list[tuple[int, bytes]] = []
    pos, n = 0, len(data)
    while pos < n:
        if n - pos < HEADER_LEN + 2 + CRC_LEN or data[pos] != PREAMBLE or data[pos + 1] & 0xFC:
            return None
        end = pos + HEADER_LEN + (((data[pos + 1] & 0x03) << 8) | data[pos + 2]) + CRC_LEN
        if end > n:
            return None
        out.append(((data[pos + 3] << 4) | (data[pos + 4] >> 4), data[pos:end]))
        pos = end
    return out


def _is_obs(mt: int) -> bool:
    return (
        1001 <= mt <= 1004 or 1009 <= mt <= 1012 or (1071 <= mt <= 1137 and mt % 10 in range(1, 8))
    )


class SimReceiver(ByteSource):
    """A simulated RTK receiver on a simulated robot, speaking NMEA at `rate_hz`."""

    kind = "sim"

    def __init__(
        self,
        robot: Robot,
        frame: LocalFrame,
        *,
        rate_hz: float = 5.0,
        params: RxParams | None = None,
        seed: int = 0,
        output_delay_s: float | None = None,
    ) -> None:
        super().__init__(f"sim:rx@{rate_hz:g}Hz")
        if not 0.1 <= rate_hz <= 20:
            raise ValueError(f"rate {rate_hz} Hz: expected 0.1..20")
        self.robot = robot
        self.frame = frame
        self.period_s = 1.0 / rate_hz
        self.model = RxModel(params or RxParams(), np.random.default_rng(seed))
        # A receiver emits an epoch's sentences some tens of ms after the epoch (computing
        # the solution); it differs per receiver. Default: 20-60 ms, fixed per seed.
        if output_delay_s is None:
            output_delay_s = float(np.random.default_rng(seed + 99).uniform(0.02, 0.06))
        if not 0 <= output_delay_s < self.period_s:
            raise ValueError(f"output delay {output_delay_s} s: expected 0 <= delay < 1/rate")
        self.output_delay_s = output_delay_s
        self.framer = RtcmFramer("corrections")
        self._mx = threading.Lock()
        self.base_enu_m: tuple[float, float, float] | None = None
        self.station_id: int | None = None
        self._last_obs_t: float | None = None
        # epochs on the UTC grid, released after the output delay
        self._pace = Pacer(self.period_s, delay_s=output_delay_s, max_behind_s=1.0)
        self._t_truth = 0.0
        self.epochs = 0
        self.sats = 18
        o = frame.origin
        self._geodetic = EnuToGeodetic(o.lat_deg, o.lon_deg, o.h_m)
        self._base_frame = b""

    # ------------------------------------------------------------------ corrections in

    def _write_raw(self, data: bytes) -> int:
        now = time.time()
        with self._mx:
            whole = None if self.framer.pending else _whole_frames(data)
            if whole is None:
                # not a clean run of whole frames (or a frame still open): the full framer
                # (resynchronisation, CRC of every frame, counted rejects)
                self._take_frames([(fr.msg_type, fr.data) for fr in self.framer.feed(data)], now)
            else:
                self.framer.bytes_total += len(data)
                self._take_frames(whole, now, check_crc=True)
        return len(data)

    def _take_frames(
        self, frames: list[tuple[int, bytes]], now: float, check_crc: bool = False
    ) -> None:
        """Learn from frames: the base antenna (1005/1006) and the time of the last
        observations. With check_crc, frames framed by header only are CRC-checked as they
        are used: an antenna frame when it changed, and observation frames until one passes
        (one good observation frame makes the corrections fresh: checking the CRC of every
        frame of every epoch in Python was most of a rover's cost per correction)."""
        obs_seen = False
        for mt, frame in frames:
            if mt in (1005, 1006):
                # the base repeats its antenna every few seconds: decode it (pyrtcm + a
                # pyproj transformer, milliseconds) only when the frame changed
                if frame != self._base_frame:
                    if check_crc and crc24q(frame) != 0:
                        self.framer.errors["bad_crc"] += 1
                        continue
                    self._learn_base(frame)
                    self._base_frame = frame
            elif not obs_seen and _is_obs(mt):
                if check_crc and crc24q(frame) != 0:
                    self.framer.errors["bad_crc"] += 1
                    continue
                self._last_obs_t = now
                obs_seen = True

    def _learn_base(self, frame_bytes: bytes) -> None:
        from pyrtcm import RTCMReader

        try:
            m = RTCMReader.parse(frame_bytes)
            x, y, z = float(m.DF025), float(m.DF026), float(m.DF027)
            sid = int(m.DF003)
        except Exception:  # pyrtcm raises several types on a malformed message
            self.framer.errors["bad_1005"] += 1
            return
        from pyproj import Transformer

        lon, lat, h = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True).transform(
            x, y, z
        )
        e, n, u = self.frame.to_enu([lat], [lon], [h])
        self.base_enu_m = (float(e[0]), float(n[0]), float(u[0]))
        self.station_id = sid

    def corr_age_s(self, now: float | None = None) -> float | None:
        """Age (s) of the last observation message received, None if never."""
        with self._mx:
            last = self._last_obs_t
        if last is None:
            return None
        return max(0.0, (now if now is not None else time.time()) - last)

    # ------------------------------------------------------------------ NMEA out

    def _connect(self) -> None:
        self._pace.restart()
        self._t_truth = time.time()

    def epoch(self, t_utc_s: float) -> bytes:
        """Step the robot to t and return the NMEA of that epoch (GGA, RMC, GST)."""
        if self._t_truth <= 0.0:
            self._t_truth = t_utc_s  # first epoch: the robot starts now
        # a long stall (suspended process) is not driven through in one go
        self.robot.advance(min(5.0, max(0.0, t_utc_s - self._t_truth)))
        self._t_truth = t_utc_s
        st = self.robot.state
        age = self.corr_age_s(t_utc_s)
        with self._mx:
            base = self.base_enu_m
            sid = self.station_id
        baseline = 0.0 if base is None else math.dist((st.x_m, st.y_m, 0.0), base)
        model = self.model
        q, err, sig_h, sig_v = model.step(t_utc_s, age, base is not None, baseline)
        lat, lon, h = self._geodetic(st.x_m + err[0], st.y_m + err[1], err[2])
        # satellites in view drift slowly
        if self.epochs % 50 == 0:
            self.sats = int(np.clip(self.sats + model.rng.integers(-1, 2), 14, 24))
        sats = self.sats
        hdop = 0.55 + 8.0 / sats * 0.1
        rtk = q in (FIXED, FLOAT)
        # speed and course over ground from the velocity with Doppler-level noise
        z = model.normal
        sn = model.p.speed_noise_mps
        ve = st.v_mps * math.cos(st.yaw_rad) + sn * z()
        vn = st.v_mps * math.sin(st.yaw_rad) + sn * z()
        sog = math.hypot(ve, vn)
        cog = (math.degrees(math.atan2(ve, vn)) + 360.0) % 360.0
        fix = FixArray.from_columns(
            t_ns=[round(t_utc_s * 1e9)],
            lat_deg=[lat],
            lon_deg=[lon],
            h_m=[h],
            quality=[q],
            sats=[sats],
            hdop=[hdop],
            h_acc_m=[sig_h],
            speed_mps=[sog],
            course_deg=[cog if sog > 0.05 else math.nan],
            corr_age_s=[min(age, 999.0) if rtk and age is not None else math.nan],
        )
        out = nmea_epochs(
            fix,
            sentences=("GGA", "RMC", "GST"),
            station_id=sid if rtk else None,
            v_acc_m=np.array([sig_v]),
        )
        self.epochs += 1
        return out

    def _read_raw(self, timeout_s: float) -> bytes:
        t = self._pace.wait(timeout_s)
        return b"" if t is None else self.epoch(t)

    def _disconnect(self) -> None:
        pass
