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

from navtest.frame import LocalFrame
from navtest.rtcm import RtcmFramer
from navtest.sources import ByteSource, gga_sentence, nmea_lat_lon, nmea_sentence
from rover_agent.robot import Robot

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


class RxModel:
    """Solution state and position error of the simulated receiver (pure: time is passed in)."""

    def __init__(self, params: RxParams, rng: np.random.Generator) -> None:
        self.p = params
        self.rng = rng
        self.quality = SINGLE
        self._float_since: float | None = None
        self._ttf_s = self._draw_ttf()
        self._last_t: float | None = None
        self._float_bias = rng.normal(0.0, params.float_bias_m, 3)
        self._single_bias = rng.normal(0.0, params.single_bias_m, 3) * np.array([1.0, 1.0, 2.0])

    def _draw_ttf(self) -> float:
        return float(np.clip(self.p.ttf_median_s * math.exp(0.5 * self.rng.normal()), 3.0, 45.0))

    def _gm(self, bias: np.ndarray, sigma: float, tau: float, dt: float) -> np.ndarray:
        a = math.exp(-dt / tau)
        return a * bias + sigma * math.sqrt(1.0 - a * a) * self.rng.normal(0.0, 1.0, 3)

    def step(
        self, t_s: float, corr_age_s: float | None, base_known: bool, baseline_m: float
    ) -> tuple[int, np.ndarray, float, float]:
        """Advance to time t_s; returns (GGA quality, ENU error (3,) m, sigma_h m, sigma_v m)."""
        p = self.p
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
            err = self.rng.normal(0.0, sig, 3) * np.array([1.0, 1.0, 1.5])
            return FIXED, err, sig * math.sqrt(2.0), sig * 1.5
        if self.quality == FLOAT:
            err = self._float_bias + self.rng.normal(0.0, p.float_noise_m, 3)
            return FLOAT, err, p.float_bias_m * math.sqrt(2.0), p.float_bias_m * 2.0
        err = self._single_bias + self.rng.normal(0.0, p.single_noise_m, 3) * np.array([1, 1, 2.0])
        return SINGLE, err, p.single_bias_m * math.sqrt(2.0), p.single_bias_m * 2.0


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
        self._next_epoch = 0.0
        self._t_truth = 0.0
        self.epochs = 0
        self.sats = 18

    # ------------------------------------------------------------------ corrections in

    def _write_raw(self, data: bytes) -> int:
        now = time.time()
        with self._mx:
            frames = self.framer.feed(data)
            for fr in frames:
                if fr.msg_type in (1005, 1006):
                    self._learn_base(fr.data)
                elif _is_obs(fr.msg_type):
                    self._last_obs_t = now
        return len(data)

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
        now = time.time()
        self._next_epoch = math.ceil(now / self.period_s) * self.period_s
        self._t_truth = now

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
        q, err, sig_h, sig_v = self.model.step(t_utc_s, age, base is not None, baseline)
        lat, lon, h = self.frame.to_geodetic([st.x_m + err[0]], [st.y_m + err[1]], [err[2]])
        # satellites in view drift slowly
        if self.epochs % 50 == 0:
            self.sats = int(np.clip(self.sats + self.model.rng.integers(-1, 2), 14, 24))
        hdop = 0.55 + 8.0 / self.sats * 0.1
        rtk = q in (FIXED, FLOAT)
        out = gga_sentence(
            t_utc_s,
            float(lat[0]),
            float(lon[0]),
            float(h[0]),
            quality=q,
            sats=self.sats,
            hdop=hdop,
            corr_age_s=age if rtk else None,
            station_id=sid if rtk else None,
        )
        # speed and course over ground from the velocity with Doppler-level noise
        rng = self.model.rng
        ve = st.v_mps * math.cos(st.yaw_rad) + rng.normal(0.0, self.model.p.speed_noise_mps)
        vn = st.v_mps * math.sin(st.yaw_rad) + rng.normal(0.0, self.model.p.speed_noise_mps)
        sog = math.hypot(ve, vn)
        cog = (math.degrees(math.atan2(ve, vn)) + 360.0) % 360.0
        tod = t_utc_s % 86400.0
        hh, rem = divmod(tod, 3600.0)
        mm, ss = divmod(rem, 60.0)
        hms = f"{int(hh):02d}{int(mm):02d}{ss:05.2f}"
        date = time.strftime("%d%m%y", time.gmtime(t_utc_s))
        la, ns, lo, ew = nmea_lat_lon(float(lat[0]), float(lon[0]))
        mode = {FIXED: "R", FLOAT: "F"}.get(q, "A")
        course = f"{cog:.2f}" if sog > 0.05 else ""
        out += nmea_sentence(
            f"GNRMC,{hms},A,{la},{ns},{lo},{ew},{sog / 0.514444:.3f},{course},{date},,,{mode},V"
        )
        s1 = sig_h / math.sqrt(2.0)
        out += nmea_sentence(
            f"GNGST,{hms},{s1:.3f},{s1:.3f},{s1:.3f},0.0,{s1:.3f},{s1:.3f},{sig_v:.3f}"
        )
        self.epochs += 1
        return out

    def _read_raw(self, timeout_s: float) -> bytes:
        wait = self._next_epoch + self.output_delay_s - time.time()
        if wait > 0:
            if wait > timeout_s:
                time.sleep(timeout_s)
                return b""
            time.sleep(wait)
        t = self._next_epoch
        self._next_epoch = t + self.period_s
        if time.time() - self._next_epoch - self.output_delay_s > 1.0:
            # stalled (suspended process): resume on the grid instead of bursting epochs
            self._next_epoch = math.ceil(time.time() / self.period_s) * self.period_s
        return self.epoch(t)

    def _disconnect(self) -> None:
        pass
