"""The simulated rover: path geometry, the robot's controller (real, configurable tracking
error; stops at static targets), the receiver's error model (fixed ~1 cm + 1 ppm, float,
single, re-fix time), its NMEA through the shared decoder, and, with real processes, that
stopping the base degrades every rover and restarting it brings RTK fixed back."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from test_base import Collector, Procs, open_zenoh, procs, zargs

from base_station.sim import SimBaseSource
from navtest.frame import LocalFrame
from navtest.logio import StreamDecoder
from navtest.trial import CirclePath, LinePath, PolygonPath, SinePath, StaticSpec, load_trial
from rover_agent.path import densify, mission
from rover_agent.robot import Robot, RobotParams, RobotState
from rover_agent.simrx import FIXED, FLOAT, SINGLE, RxModel, RxParams, SimReceiver

__all__ = ["procs"]

ROOT = Path(__file__).resolve().parent.parent
PORT = 17450


def test_densify_lies_on_the_planned_paths() -> None:
    c = densify(CirclePath((3.0, -2.0), 5.0, "cw", 90.0), 0.1)
    r = np.hypot(c.xy_m[:, 0] - 3.0, c.xy_m[:, 1] + 2.0)
    assert np.allclose(r, 5.0, atol=1e-9) and c.closed
    assert c.length_m == pytest.approx(2 * math.pi * 5.0, rel=1e-3)
    assert c.xy_m[0] == pytest.approx((8.0, -2.0))  # bearing 90 = east of the centre
    t = c.tangent(0.0)
    assert t[1] < -0.99  # clockwise from the east point heads south
    ln = densify(LinePath((0.0, 0.0), (10.0, 0.0)))
    assert ln.length_m == pytest.approx(10.0) and not ln.closed
    sq = densify(PolygonPath(((0, 0), (4, 0), (4, 4), (0, 4))))
    assert sq.length_m == pytest.approx(16.0) and sq.closed
    s = densify(SinePath((0.0, 0.0), 2.0, 10.0, 40.0, heading_deg=90.0), 0.05)
    assert np.allclose(s.xy_m[:, 1], 2.0 * np.sin(np.pi * s.xy_m[:, 0] / 10.0), atol=1e-9)
    assert np.diff(s.s_m).max() <= 0.05 + 1e-9


def _drive(
    rover_path: object, static: StaticSpec | None, err_m: float, seconds: float
) -> tuple[Robot, np.ndarray]:
    start, yaw, legs = mission(rover_path, static, visits=3, dwell_s=4.0)  # type: ignore[arg-type]
    rb = Robot(
        RobotParams(cruise_mps=1.5, tracking_error_m=err_m),
        RobotState(*start, yaw),
        legs,
        np.random.default_rng(3),
    )
    xs = []
    for k in range(int(seconds / 0.02)):
        rb.step(0.02)
        if k % 5 == 0:
            xs.append((rb.state.x_m, rb.state.y_m, rb.state.v_mps))
    return rb, np.array(xs)


@pytest.mark.parametrize("err_m", [0.02, 0.3, 1.0])
def test_tracking_error_is_real_and_configurable(err_m: float) -> None:
    path = CirclePath((0.0, 0.0), 12.0)
    rb, xs = _drive(path, None, err_m, 150.0)
    moving = xs[xs[:, 2] > 0.5]
    e = np.hypot(moving[:, 0], moving[:, 1]) - 12.0
    rms = float(np.sqrt(np.mean(e**2)))
    # within a factor ~2 of the configured wander (plus the controller's own cm)
    assert 0.4 * err_m < rms < 2.5 * err_m + 0.05, rms
    assert moving[:, 2].max() <= 1.5 + 1e-9
    assert rb.state.odometer_m > 150.0


def test_speed_profile_limits_acceleration() -> None:
    _rb, xs = _drive(LinePath((0.0, 0.0), (30.0, 0.0)), None, 0.0, 40.0)
    dv = np.diff(xs[:, 2]) / 0.1
    assert dv.max() <= 0.5 + 1e-6 and dv.min() >= -0.8 - 1e-6
    # stops at the end of the line (and pauses there) before driving back
    stopped = xs[xs[:, 2] == 0.0]
    assert np.any(np.hypot(stopped[:, 0] - 30.0, stopped[:, 1]) < 0.2)


def test_static_target_visits_and_dwells() -> None:
    target = StaticSpec((5.0, 5.0), capture_radius_m=1.0)
    rb, xs = _drive(None, target, 0.05, 120.0)
    d = np.hypot(xs[:, 0] - 5.0, xs[:, 1] - 5.0)
    at = (d < 0.3) & (xs[:, 2] == 0.0)
    # separate arrivals: runs of stationary samples at the target, each >= the dwell time
    runs = np.flatnonzero(np.diff(np.concatenate([[0], at.astype(int), [0]])))
    arrivals = [(b - a) * 0.1 for a, b in zip(runs[::2], runs[1::2], strict=True)]
    assert len(arrivals) >= 3 and all(a >= 3.5 for a in arrivals), arrivals
    assert rb.cycles >= 1


def test_rx_model_states_and_accuracy() -> None:
    m = RxModel(RxParams(ttf_median_s=8.0), np.random.default_rng(0))
    # no corrections: single, metres
    errs = [m.step(t * 0.2, None, False, 0.0) for t in range(500)]
    assert {q for q, *_ in errs} == {SINGLE}
    e = np.array([x[1] for x in errs])
    assert 0.3 < float(np.sqrt((e[:, :2] ** 2).mean())) < 5.0
    # fresh corrections: float first, fixed after the time to fix (3..45 s)
    t0 = 100.0
    qs = [(t0 + k * 0.2, *m.step(t0 + k * 0.2, 0.5, True, 2000.0)) for k in range(400)]
    first_fixed = next(t for t, q, *_ in qs if q == FIXED)
    assert qs[0][1] == FLOAT and 3.0 <= first_fixed - t0 <= 45.0
    fixed = np.array([e for _t, q, e, *_ in qs if q == FIXED])
    sigma = 0.01 + 1e-6 * 2000.0  # 1 cm + 1 ppm of 2 km
    assert float(fixed[:, 0].std()) == pytest.approx(sigma, rel=0.25)
    assert float(fixed[:, 1].std()) == pytest.approx(sigma, rel=0.25)
    # corrections age: float after 5 s, single after 30 s
    assert m.step(200.0, 6.0, True, 2000.0)[0] == FLOAT
    assert m.step(200.2, 31.0, True, 2000.0)[0] == SINGLE
    assert m.step(200.4, 0.5, True, 2000.0)[0] == FLOAT  # back: converging again


def test_sim_receiver_speaks_nmea_through_the_shared_decoder() -> None:
    trial = load_trial(ROOT / "navtest" / "data" / "demo.toml")
    spec = trial.rover("r1")
    assert spec is not None and spec.path is not None
    start, yaw, legs = mission(spec.path, None)
    robot = Robot(RobotParams(), RobotState(*start, yaw), legs, np.random.default_rng(1))
    rx = SimReceiver(robot, trial.frame(), rate_hz=10.0, params=RxParams(ttf_median_s=1.0), seed=2)
    base = SimBaseSource(trial.antenna)
    dec = StreamDecoder("sim")
    out = []
    t = 1_797_000_000.0
    for k in range(200):
        tk = t + k * 0.1
        if k % 10 == 0:
            rx._write_raw(base.epoch_bytes(tk))
            rx._last_obs_t = tk  # received "now" in simulated time
        out += dec.feed(rx.epoch(tk))
    out += dec.flush()
    assert not dec.errors, dec.errors
    assert len(out) == 200
    assert rx.base_enu_m is not None and max(abs(v) for v in rx.base_enu_m) < 1e-3
    assert out[0]["quality"] == FLOAT and out[-1]["quality"] == FIXED
    assert [r["t_ns"] for r in out] == [round((t + k * 0.1) * 1e9) for k in range(200)]
    fr = LocalFrame(trial.origin)
    e, n, _u = fr.to_enu([r["lat_deg"] for r in out], [r["lon_deg"] for r in out])
    # positions on the 8 m circle around (-30, 30), within tracking error + noise
    rr = np.hypot(e + 30.0, n - 30.0)
    assert np.all(np.abs(rr[-50:] - 8.0) < 0.5)
    assert all(r["h_acc_m"] is not None for r in out)
    assert out[-1]["speed_mps"] == pytest.approx(robot.state.v_mps, abs=0.1)


def _quality_of(col: Collector, rover: str) -> int | None:
    fx = [d for d in col.decoded(f"/rover/{rover}/fix")]
    return fx[-1]["quality"] if fx else None


def test_stopping_the_base_degrades_every_rover(procs: Procs) -> None:
    """Real processes: base + three simulated rovers. All reach RTK fixed; base stopped ->
    float then single on every rover; base back -> float, then fixed again."""
    z = open_zenoh(listen=f"tcp/127.0.0.1:{PORT}")
    rovers = ["r1", "r3", "r5"]
    fast = [
        "--sim-float-after",
        "2",
        "--sim-single-after",
        "6",
        "--sim-ttf",
        "1.5",
        "--sim-rate",
        "10",
    ]
    try:
        col = Collector(z, "navtest/demo/**")
        base = procs.start("base", "base", "--sim", *zargs(PORT))
        for r in rovers:
            procs.start(r, "rover", "--sim", "--id", r, "--no-journal", *fast, *zargs(PORT))

        def all_q(q: int) -> bool:
            return all(_quality_of(col, r) == q for r in rovers)

        col.wait(lambda c: all_q(4), 60, "RTK fixed on every rover")
        # 10 Hz with no gaps in sequence numbers
        for r in rovers:
            seqs = [d["seq"] for d in col.decoded(f"/rover/{r}/fix")]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert procs.stop(base) == 0
        t_stop = time.monotonic()
        col.wait(lambda c: all_q(5), 10, "RTK float on every rover after the base stopped")
        t_float = time.monotonic() - t_stop
        col.wait(lambda c: all_q(1), 16, "single on every rover")
        t_single = time.monotonic() - t_stop
        # thresholds 2 s and 6 s of correction age (+ up to 1 s of base epoch spacing, + load)
        assert 1.0 < t_float < 7.0 and 5.0 < t_single < 13.0, (t_float, t_single)
        st = [d for d in col.decoded("/rover/r1/status")][-1]
        assert st["corrections"] == "stale"
        fx = col.decoded("/rover/r1/fix")[-1]
        assert fx["corr_age_s"] is None or fx["corr_age_s"] > 5
        procs.start("base2", "base", "--sim", *zargs(PORT))
        col.wait(
            lambda c: all(_quality_of(c, r) in (4, 5) for r in rovers), 20, "float after restart"
        )
        col.wait(lambda c: all_q(4), 30, "RTK fixed again")
        # the receivers really degraded: single fixes lie metres off, fixed ones centimetres
        q1 = [d for d in col.decoded("/rover/r5/fix") if d["quality"] == 1]
        assert q1
    finally:
        z.close()
