"""The simulated robot: a unicycle with a pure-pursuit path follower, a speed profile with
acceleration, deceleration and lateral-acceleration limits, and a real, configurable tracking
error: the follower tracks the planned path shifted sideways by a Gauss-Markov offset
(standard deviation `tracking_error_m`, correlation length `wander_length_m` of distance
driven), so the robot truly leaves the path by centimetres to metres, as a real controller
does, rather than having noise painted on afterwards. Pure Python + numpy; no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from rover_agent.path import Leg, Polyline

F64 = npt.NDArray[np.float64]


class NormalStream:
    """Standard normal draws from `rng`, taken in blocks: one numpy call per `block` draws
    instead of one per draw (a live rover draws a dozen per epoch; numpy's per-call cost,
    on cold caches between epochs, was a large part of the simulator's CPU)."""

    def __init__(self, rng: np.random.Generator, block: int = 512) -> None:
        self.rng = rng
        self.block = block
        self._buf: list[float] = []
        self._i = 0

    def __call__(self) -> float:
        """The next N(0, 1) draw."""
        i = self._i
        if i >= len(self._buf):
            self._buf = self.rng.standard_normal(self.block).tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]


@dataclass(frozen=True)
class RobotParams:
    """Vehicle and controller settings (SI units)."""

    cruise_mps: float = 1.5
    accel_mps2: float = 0.5
    decel_mps2: float = 0.8
    lat_accel_mps2: float = 0.8
    #: pure-pursuit look-ahead: max(lookahead_min_m, lookahead_gain_s * speed)
    lookahead_min_m: float = 0.6
    lookahead_gain_s: float = 0.5
    max_yaw_rate_rps: float = 1.5
    #: first-order lag of the yaw-rate response (s)
    steer_lag_s: float = 0.15
    tracking_error_m: float = 0.05
    wander_length_m: float = 8.0


@dataclass
class RobotState:
    """Truth: position (ENU m), heading (math radians, 0 = east, ccw), speed, yaw rate."""

    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float = 0.0
    yaw_rate_rps: float = 0.0
    t_s: float = 0.0
    odometer_m: float = 0.0


def speed_profile(pl: Polyline, p: RobotParams, end_speed_mps: float = 0.0) -> F64:
    """Allowed speed (m/s) at each polyline point: cruise, the lateral-acceleration limit on
    curves, and braking (decel limit) for every slower point ahead, ending at end_speed."""
    xy = pl.xy_m
    n = len(xy)
    k = 5 if n > 11 else 1
    kappa = np.zeros(n)
    if n >= 3:
        i = np.arange(n)
        a, b, c = xy[np.clip(i - k, 0, n - 1)], xy, xy[np.clip(i + k, 0, n - 1)]
        ab = np.hypot(*(b - a).T)
        bc = np.hypot(*(c - b).T)
        ac = np.hypot(*(c - a).T)
        cross = np.abs(
            (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        )
        den = ab * bc * ac
        kappa = np.where(den > 1e-12, 2.0 * cross / np.where(den > 1e-12, den, 1.0), 0.0)
    vmax = np.minimum(p.cruise_mps, np.sqrt(p.lat_accel_mps2 / np.maximum(kappa, 1e-9)))
    vmax[-1] = min(vmax[-1], end_speed_mps)
    ds = np.diff(pl.s_m)
    for j in range(n - 2, -1, -1):  # backward pass: brake in time for what comes
        vmax[j] = min(vmax[j], math.sqrt(vmax[j + 1] ** 2 + 2.0 * p.decel_mps2 * ds[j]))
    return vmax


@dataclass
class Robot:
    """Drives a mission (list of legs, repeated) with pure pursuit."""

    params: RobotParams
    state: RobotState
    legs: list[Leg]
    rng: np.random.Generator
    leg_index: int = 0
    cycles: int = 0
    _i_near: int = 0
    _offset_m: float = 0.0
    _dwell_left_s: float = 0.0
    _vmax: F64 = field(default_factory=lambda: np.zeros(0))
    _stopping: bool = False
    _normal: NormalStream = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._offset_m = float(self.rng.normal(0.0, self.params.tracking_error_m))
        self._normal = NormalStream(self.rng)
        self._start_leg()

    @property
    def leg(self) -> Leg:
        """The leg in progress."""
        return self.legs[self.leg_index]

    @property
    def moving(self) -> bool:
        """True while the robot moves (above 1 cm/s)."""
        return self.state.v_mps > 0.01

    def _start_leg(self) -> None:
        leg = self.leg
        self._stopping = False
        if leg.path is None:
            self._dwell_left_s = leg.dwell_s
            return
        p = self.params
        if leg.speed_mps is not None:
            p = RobotParams(**{**p.__dict__, "cruise_mps": leg.speed_mps})
        self._vmax = speed_profile(leg.path, p)
        # start from the path point nearest to where the robot stands
        d = np.hypot(leg.path.xy_m[:, 0] - self.state.x_m, leg.path.xy_m[:, 1] - self.state.y_m)
        self._i_near = int(np.argmin(d[: max(1, min(len(d), 50))]))

    def _next_leg(self) -> None:
        self.leg_index += 1
        if self.leg_index >= len(self.legs):
            self.leg_index = 0
            self.cycles += 1
        self._start_leg()

    def _update_nearest(self, pl: Polyline) -> None:
        # Plain Python over the path's float lists: the same squared distances and the first
        # minimum (as np.argmin), without numpy's per-call cost (5 array temporaries) twice
        # per epoch.
        _s, xl, yl = pl._lists
        lo = max(0, self._i_near - 5)
        hi = min(len(xl), self._i_near + 60)
        x, y = self.state.x_m, self.state.y_m
        best_i, best = lo, math.inf
        for i in range(lo, hi):
            dx = xl[i] - x
            dy = yl[i] - y
            d = dx * dx + dy * dy
            if d < best:
                best_i, best = i, d
        self._i_near = best_i

    def step(self, dt_s: float) -> None:
        """Advance the truth by dt_s seconds (use steps of <= 0.05 s)."""
        st, p = self.state, self.params
        st.t_s += dt_s
        leg = self.leg
        if leg.path is None:
            st.v_mps = max(0.0, st.v_mps - p.decel_mps2 * dt_s)
            st.yaw_rate_rps = 0.0
            self._move(dt_s)
            if st.v_mps == 0.0:
                self._dwell_left_s -= dt_s
                if self._dwell_left_s <= 0:
                    self._next_leg()
            return
        pl = leg.path
        self._update_nearest(pl)
        s_near = float(pl.s_m[self._i_near])
        remaining = pl.length_m - s_near
        # lateral wander evolves with distance driven (stationary: it stays put)
        ds = st.v_mps * dt_s
        if p.tracking_error_m > 0 and ds > 0:
            a = math.exp(-ds / p.wander_length_m)
            self._offset_m = (
                a * self._offset_m + p.tracking_error_m * math.sqrt(1.0 - a * a) * self._normal()
            )
        L = max(p.lookahead_min_m, p.lookahead_gain_s * st.v_mps)
        s_la = min(s_near + L, pl.length_m)
        tx, ty = pl.at(s_la)
        tex, tey = pl.tangent(s_la)
        # the offset fades out over the last metre so stops happen where planned, +- wander
        fade = min(1.0, remaining / 1.0) if remaining < 1.0 else 1.0
        off = self._offset_m * (0.3 + 0.7 * fade)
        tx, ty = tx - tey * off, ty + tex * off
        dx, dy = tx - st.x_m, ty - st.y_m
        c, s = math.cos(st.yaw_rad), math.sin(st.yaw_rad)
        xr, yr = c * dx + s * dy, -s * dx + c * dy
        ld2 = xr * xr + yr * yr
        v_target = float(self._vmax[self._i_near])
        if remaining < 0.15 or (xr < 0 and remaining < L):
            self._stopping = True
        if self._stopping:
            v_target = 0.0
            yaw_cmd = 0.0
        else:
            kappa = 2.0 * yr / ld2 if ld2 > 1e-9 else 0.0
            yaw_cmd = max(-p.max_yaw_rate_rps, min(p.max_yaw_rate_rps, max(st.v_mps, 0.2) * kappa))
            if st.v_mps < 0.05 and abs(math.atan2(yr, xr)) > 0.5:
                v_target = 0.0  # turn on the spot toward the path before moving off
                yaw_cmd = max(
                    -p.max_yaw_rate_rps, min(p.max_yaw_rate_rps, 2.0 * math.atan2(yr, xr))
                )
        dv = v_target - st.v_mps
        st.v_mps += max(-p.decel_mps2 * dt_s, min(p.accel_mps2 * dt_s, dv))
        st.v_mps = max(0.0, st.v_mps)
        st.yaw_rate_rps += (yaw_cmd - st.yaw_rate_rps) * min(1.0, dt_s / p.steer_lag_s)
        self._move(dt_s)
        if self._stopping and st.v_mps == 0.0:
            self._next_leg()

    def _move(self, dt_s: float) -> None:
        st = self.state
        st.yaw_rad = (st.yaw_rad + st.yaw_rate_rps * dt_s + math.pi) % (2 * math.pi) - math.pi
        st.x_m += st.v_mps * math.cos(st.yaw_rad) * dt_s
        st.y_m += st.v_mps * math.sin(st.yaw_rad) * dt_s
        st.odometer_m += st.v_mps * dt_s

    def advance(self, dt_s: float, max_step_s: float = 0.05) -> None:
        """Advance by dt_s in steps of at most max_step_s."""
        n = max(1, math.ceil(dt_s / max_step_s - 1e-9))
        for _ in range(n):
            self.step(dt_s / n)
