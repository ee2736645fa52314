"""Known-truth synthetic trajectories for tests, benchmarks and the offline example.

A simulated rover drives a planned path at a given speed, with a known lateral offset from the
path (constant bias + smooth wander), and reports fixes with receiver noise at a given rate.
Because the true offset of every fix is known, the expected signed error is known too
(`truth_error_m`), and metrics computed by the engine can be checked against it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from evaluator.paths import PathModel, bearing_deg, path_model
from navtest.fixes import FixArray
from navtest.logio.nmea_write import nmea_epochs
from navtest.trial import PathSpec, RoverSpec, Trial

F64 = npt.NDArray[np.float64]

#: 2026-06-01T00:00:00Z: a fixed default start so synthetic logs are reproducible
T0_NS = 1_780_272_000_000_000_000


@dataclass(frozen=True)
class SyntheticRun:
    """Simulated fixes plus the truth behind them."""

    fixes: FixArray
    #: true (noise-free) ENU positions (m)
    east_m: F64
    north_m: F64
    #: arc position (m) along the path and true offset to the LEFT of the path (m)
    s_m: F64
    left_m: F64
    #: the signed error the engine should report for a noise-free fix (m)
    truth_error_m: F64
    #: receiver noise actually added (m), per axis
    noise_e_m: F64
    noise_n_m: F64


def _wander(s: F64, std_m: float, rng: np.random.Generator, scale_m: float = 15.0) -> F64:
    """Smooth lateral wander (m) with standard deviation ~std_m: a few random sinusoids in s."""
    if std_m <= 0:
        return np.zeros_like(s)
    out = np.zeros_like(s)
    for _ in range(4):
        wl = scale_m * rng.uniform(0.5, 2.0)
        out += np.sin(2 * math.pi * s / wl + rng.uniform(0, 2 * math.pi))
    return np.asarray(out * std_m / math.sqrt(2.0), dtype=np.float64)


def _to_fixes(
    trial: Trial,
    t_ns: npt.NDArray[np.int64],
    e: F64,
    n: F64,
    speed: F64 | None,
    course: F64 | None,
    quality: int | npt.NDArray[np.int8],
    noise_m: float,
    rng: np.random.Generator,
    noise_corr: float = 0.0,
) -> tuple[FixArray, F64, F64]:
    ne = rng.normal(0.0, noise_m, e.shape) if noise_m > 0 else np.zeros_like(e)
    nn = rng.normal(0.0, noise_m, e.shape) if noise_m > 0 else np.zeros_like(e)
    if noise_corr > 0.0 and e.size:
        # AR(1) noise of the same standard deviation, correlation noise_corr between fixes
        ne, nn = _ar1(ne, noise_corr), _ar1(nn, noise_corr)
    lat, lon, h = trial.frame().to_geodetic(e + ne, n + nn, np.zeros_like(e))
    q = np.broadcast_to(np.asarray(quality, dtype=np.int8), e.shape).copy()
    fx = FixArray.from_columns(
        t_ns=t_ns,
        lat_deg=lat,
        lon_deg=lon,
        h_m=h,
        quality=q,
        sats=np.full(e.shape, 18, dtype=np.int16),
        hdop=np.full(e.shape, 0.7),
        h_acc_m=np.full(e.shape, max(noise_m, 0.01)),
        speed_mps=speed,
        course_deg=course,
        corr_age_s=np.full(e.shape, 1.0),
        seq=np.arange(e.shape[0], dtype=np.int64),
    )
    return fx, ne, nn


def _ar1(white: F64, rho: float) -> F64:
    """White noise made AR(1) with correlation rho, keeping its standard deviation."""
    out = np.empty_like(white)
    k = math.sqrt(1.0 - rho * rho)
    acc = float(white[0])
    out[0] = acc
    for i, w in enumerate(white[1:].tolist(), start=1):
        acc = rho * acc + k * w
        out[i] = acc
    return out


def simulate_path_run(
    trial: Trial,
    rover: RoverSpec | PathModel,
    *,
    speed_mps: float = 1.5,
    rate_hz: float = 5.0,
    loops: float = 1.0,
    bias_m: float = 0.0,
    tracking_error_m: float = 0.0,
    noise_m: float = 0.0,
    receiver_speed: bool = True,
    receiver_course: bool = True,
    quality: int = 4,
    t0_ns: int = T0_NS,
    seed: int = 0,
    n_fixes: int | None = None,
    speed_wave_mps: float = 0.0,
    speed_wave_s: float = 20.0,
    stand_before_s: float = 0.0,
    stand_after_s: float = 0.0,
    wander_scale_m: float = 15.0,
    sog_noise_mps: float = 0.0,
    noise_corr_s: float = 0.0,
    turn_s: float = 0.0,
) -> SyntheticRun:
    """Drive `loops` times along a path (closed) or once start-to-end (open).

    The rover holds `bias_m` + smooth wander (std `tracking_error_m`, wavelengths of about
    `wander_scale_m`) to the LEFT of the path; fixes at `rate_hz` carry Gaussian noise of
    `noise_m` per axis, receiver SOG (plus |N(0, `sog_noise_mps`)|) and COG of the true motion
    when asked, and GGA quality `quality`. `n_fixes` overrides the count (then the speed is
    kept and the path is repeated as needed: for benchmarks). With `speed_wave_mps` the speed
    along the path varies as speed_mps + speed_wave_mps x (a smooth random wave of period
    about `speed_wave_s`, in [-1, 1]), as a hand-turned bar or a robot's controller does;
    `stand_before_s` and `stand_after_s` add fixes of the rover standing at the start and at
    the end. `noise_corr_s` > 0 makes the receiver noise an AR(1) process with that
    correlation time (RTK errors drift over seconds rather than jump from fix to fix).
    `turn_s` > 0 turns the offset's direction over about that many seconds, so a rover
    holding an offset rounds a polygon's corners rather than jumping across them.
    """
    model = rover if isinstance(rover, PathModel) else path_model(_need_path(rover))
    rng = np.random.default_rng(seed)
    total = model.length_m * (loops if model.closed else 1.0)
    dt = 1.0 / rate_hz
    if speed_wave_mps > 0.0 or stand_before_s > 0.0 or stand_after_s > 0.0:
        dist = _profile(total, speed_mps, speed_wave_mps, speed_wave_s, dt, rng)
        before = np.zeros(round(stand_before_s * rate_hz))
        after = np.full(round(stand_after_s * rate_hz), dist[-1])
        dist = np.concatenate([before, dist, after])
        count = int(dist.size)
    else:
        count = n_fixes if n_fixes is not None else math.floor(total / (speed_mps * dt)) + 1
        dist = np.arange(count, dtype=np.float64) * speed_mps * dt
    s = _path_position(model, dist, n_fixes)
    left = bias_m + _wander(dist, tracking_error_m, rng, wander_scale_m)
    dist_planned, left_planned = dist, left
    if turn_s > 0.0 and count > 2:
        # the offset's direction (the path's left normal) turned over about turn_s seconds:
        # a robot holding an offset rounds a polygon's corner instead of jumping across it
        w = max(1, round(turn_s * rate_hz / 2))
        e, n = _rounded_track(model, s, left, w)
        # ... at its own pace: re-timed so that the speed profile holds along the rover's own
        # track (not along the planned path, which would race the outside of a corner and
        # crawl round the inside); T stays, the track's length is the rover's
        for _ in range(2):
            arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(e), np.diff(n)))])
            if arc[-1] <= 0.0 or dist_planned[-1] <= 0.0:
                break
            dist = np.interp(dist_planned * (arc[-1] / dist_planned[-1]), arc, dist)
            s = _path_position(model, dist, n_fixes)
            left = np.interp(dist, dist_planned, left_planned)
            e, n = _rounded_track(model, s, left, w)
    else:
        e, n = model.offset_points(s, left)
    t_ns = t0_ns + np.round(np.arange(count) * dt * 1e9).astype(np.int64)
    de = np.gradient(e) if count > 1 else np.zeros(count)
    dn = np.gradient(n) if count > 1 else np.zeros(count)
    speed = np.hypot(de, dn) / dt if receiver_speed else None
    if speed is not None and sog_noise_mps > 0.0:
        speed = speed + np.abs(rng.normal(0.0, sog_noise_mps, count))
    course = bearing_deg(de, dn) if receiver_course else None
    rho = math.exp(-dt / noise_corr_s) if noise_corr_s > 0.0 else 0.0
    fx, ne, nn = _to_fixes(trial, t_ns, e, n, speed, course, quality, noise_m, rng, rho)
    truth = model.left_sign * left
    if turn_s > 0.0 and count > 2:
        # rounded corners: the truth is the engine's error of the noise-free positions
        truth = model.match(e, n).error_m
    return SyntheticRun(fx, e, n, s, left, np.asarray(truth, dtype=np.float64), ne, nn)


def _path_position(model: PathModel, dist: F64, n_fixes: int | None) -> F64:
    """Arc position (m) on the path of each driven distance: round a closed path, bouncing
    back and forth along an open one for benchmarks (`n_fixes`), else stopping at its end."""
    if model.closed:
        return np.mod(dist, model.length_m)
    if n_fixes is not None:
        ph = np.mod(dist, 2 * model.length_m)
        return np.where(ph <= model.length_m, ph, 2 * model.length_m - ph)
    return np.minimum(dist, model.length_m)


def _rounded_track(model: PathModel, s: F64, left: F64, w: int) -> tuple[F64, F64]:
    """Points `left` m to the left of the path at arc positions `s`, the left normal's
    direction averaged over 2w + 1 fixes (corners rounded)."""
    pe, pn = model.point_at(s)
    b = np.radians(model.tangent_at(s))
    kernel = np.ones(2 * w + 1) / (2 * w + 1)
    cx = np.convolve(np.pad(-np.cos(b), w, mode="edge"), kernel, mode="valid")
    cy = np.convolve(np.pad(np.sin(b), w, mode="edge"), kernel, mode="valid")
    norm = np.hypot(cx, cy)
    norm = np.where(norm > 1e-9, norm, 1.0)
    return pe + left * cx / norm, pn + left * cy / norm


def _profile(
    total_m: float, speed_mps: float, wave_mps: float, wave_s: float, dt: float,
    rng: np.random.Generator,
) -> F64:  # fmt: skip
    """Distances (m) along the path at steps of dt from 0 to total_m, at the speed
    speed_mps + wave_mps x w(t), w a smooth random wave in [-1, 1] (two sinusoids of periods
    about wave_s), scaled so that total_m takes total_m / speed_mps seconds."""
    p1, p2 = wave_s * rng.uniform(0.8, 1.2), wave_s * rng.uniform(0.35, 0.6)
    f1, f2 = rng.uniform(0.0, 2.0 * math.pi, 2)
    steps = max(1, round(total_m / (speed_mps * dt)))
    t = np.arange(steps, dtype=np.float64) * dt
    w = 0.6 * np.sin(2 * math.pi * t / p1 + f1) + 0.4 * np.sin(2 * math.pi * t / p2 + f2)
    v = np.maximum(0.0, speed_mps + wave_mps * w)
    # scaled so that the run takes exactly `steps` steps (T = total_m / speed_mps)
    d = np.cumsum(v * dt)
    return np.concatenate([[0.0], d * (total_m / d[-1])])


def _need_path(rover: RoverSpec) -> PathSpec:
    if rover.path is None:
        raise ValueError(f"rover {rover.id!r} has no planned path")
    return rover.path


def simulate_static(
    trial: Trial,
    rover: RoverSpec,
    *,
    visits: int = 5,
    dwell_s: float = 6.0,
    approach_m: float = 6.0,
    speed_mps: float = 1.0,
    rate_hz: float = 5.0,
    arrival_error_m: float = 0.05,
    noise_m: float = 0.01,
    receiver_speed: bool = True,
    quality: int = 4,
    t0_ns: int = T0_NS,
    seed: int = 0,
) -> tuple[SyntheticRun, F64]:
    """A static test: `visits` approaches from `approach_m` away, each dwelling `dwell_s` at
    the target with a random arrival error (std `arrival_error_m` per axis). Returns the run
    and the true arrival positions (visits x 2, ENU m)."""
    if rover.static is None:
        raise ValueError(f"rover {rover.id!r} has no static target")
    rng = np.random.default_rng(seed)
    tx, ty = rover.static.target_m
    dt = 1.0 / rate_hz
    es: list[F64] = []
    ns: list[F64] = []
    vs: list[F64] = []
    arrivals = np.empty((visits, 2))
    for k in range(visits):
        b = math.radians(360.0 * k / visits + 20.0)
        ax, ay = tx + approach_m * math.sin(b), ty + approach_m * math.cos(b)
        px = tx + rng.normal(0.0, arrival_error_m)
        py = ty + rng.normal(0.0, arrival_error_m)
        arrivals[k] = (px, py)
        m = max(2, math.ceil(math.hypot(px - ax, py - ay) / (speed_mps * dt)))
        f = np.linspace(0.0, 1.0, m, endpoint=False)
        es += [ax + f * (px - ax), np.full(int(dwell_s / dt) + 1, px), px + f * (ax - px)]
        ns += [ay + f * (py - ay), np.full(int(dwell_s / dt) + 1, py), py + f * (ay - py)]
        vs += [np.full(m, speed_mps), np.zeros(int(dwell_s / dt) + 1), np.full(m, speed_mps)]
    e = np.concatenate(es)
    n = np.concatenate(ns)
    v = np.concatenate(vs)
    t_ns = t0_ns + np.round(np.arange(e.size) * dt * 1e9).astype(np.int64)
    course = bearing_deg(np.gradient(e), np.gradient(n))
    fx, ne, nn = _to_fixes(
        trial, t_ns, e, n, v if receiver_speed else None, course, quality, noise_m, rng
    )
    zero = np.zeros_like(e)
    return SyntheticRun(fx, e, n, zero, zero, zero, ne, nn), arrivals


def nmea_log(fixes: FixArray, talker: str = "GN") -> bytes:
    """An NMEA 0183 log of the fixes: one GGA and one RMC per fix (navtest.logio.nmea_write's
    writer: UTC time, date, SOG in knots and COG when present, checksummed, CRLF line ends).
    Ellipsoidal height goes in the GGA altitude with a zero geoid separation, so it reads
    back as the same height."""
    return nmea_epochs(fixes, sentences=("GGA", "RMC"), talker=talker)
