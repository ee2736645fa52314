"""The viewer as a Zenoh subscriber (in-process app, real Zenoh peers on loopback): it shows
what the wire carries, rejects bad messages per reason and goes on, and its Start/Stop sends
Control messages. Also: the CLI's errors, and replay of an MCAP recording (incl. a cut one).
Ports: Zenoh 17620-17629, HTTP 18620-18639."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import msgpack
import pytest

from navtest import keys, schema
from navtest.trial import load_trial
from navtest.zconf import ZenohOptions, open_session
from viewer.app import ViewerApp, ViewerOptions
from viewer.cli import DEMO_TRIAL
from viewer.link import control_sender, subscribe

EP = "tcp/127.0.0.1:17620"
ROOT = Path(__file__).resolve().parent.parent


def _fix(trial: Any, rover: str, seq: int, e: float, n: float, q: int = 4) -> schema.Fix:
    lat, lon, h = trial.frame().to_geodetic([e], [n], [0.0])
    t = 1_760_000_000 * 10**9 + seq * 200_000_000  # (in the past: the marker follows it)
    return schema.Fix(
        rover=rover,
        seq=seq,
        t_gnss_ns=t,
        t_pub_ns=t,
        lat_deg=float(lat[0]),
        lon_deg=float(lon[0]),
        h_m=float(h[0]),
        quality=q,
        speed_mps=1.5,
        course_deg=90.0,
        corr_age_s=1.0,
    )


def _wait(pred: Any, app: ViewerApp, timeout: float = 10.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        app.tick()
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError("condition not reached in time")


@pytest.fixture()
def live_app() -> Any:
    trial = load_trial(DEMO_TRIAL)
    s_view = open_session(ZenohOptions(listen=(EP,), default_endpoint=False))
    s_pub = open_session(ZenohOptions(connect=(EP,), default_endpoint=False))
    app = None
    try:
        app = ViewerApp(
            trial,
            port=18620,
            send_control=control_sender(s_view, trial.name, "viewer-test"),
        )
        subs = subscribe(app, s_view, trial.name)
        yield trial, app, s_pub
        del subs
    finally:
        if app is not None:
            app.stop()
        s_pub.close()
        s_view.close()


def test_live_wire_to_view_bad_input_counted(live_app: Any) -> None:
    trial, app, pub = live_app
    time.sleep(0.5)  # let the peers link
    for i in range(1, 31):
        pub.put(
            keys.rover_fix(trial.name, "r2"), _fix(trial, "r2", i, -60 + i * 0.5, -20.0).encode()
        )
    # malformed traffic on the same keys: not msgpack, wrong schema, NaN latitude, a rover's
    # fix published on another rover's key, an unknown message type
    pub.put(keys.rover_fix(trial.name, "r2"), b"\xc1\xff garbage")
    pub.put(keys.rover_fix(trial.name, "r2"), msgpack.packb({"type": "fix", "v": 1, "rover": "r2"}))
    d = _fix(trial, "r2", 99, 0, 0).to_dict()
    d["lat_deg"] = math.nan
    pub.put(keys.rover_fix(trial.name, "r2"), msgpack.packb(d))
    pub.put(keys.rover_fix(trial.name, "r1"), _fix(trial, "r2", 100, 0, 0).encode())
    pub.put(keys.rover_status(trial.name, "r2"), msgpack.packb({"type": "nope", "v": 1}))
    for i in range(31, 41):  # good data after the bad goes on
        pub.put(
            keys.rover_fix(trial.name, "r2"), _fix(trial, "r2", i, -60 + i * 0.5, -20.0).encode()
        )
    live = schema.LiveMetrics(
        rover="r2",
        run=1,
        state="running",
        t_pub_ns=time.time_ns(),
        metrics={"speed_kmh": {"max": 5.4, "min": 5.0, "avg": 5.2}, "duration_s": 8.0},
        last_seq=40,
        error_m=0.04,
        recent_seq=list(range(1, 41)),
        recent_error_m=[0.01 * (i % 5) for i in range(1, 41)],
    )
    pub.put(keys.eval_live(trial.name, "r2"), live.encode())
    pub.put(
        keys.base_status(trial.name, "base1"),
        schema.BaseStatus(
            base="base1",
            t_pub_ns=time.time_ns(),
            state="sim",
            antenna_lat_deg=trial.origin.lat_deg,
            antenna_lon_deg=trial.origin.lon_deg,
        ).encode(),
    )
    rv = app.model.rovers["r2"]
    _wait(lambda: len(rv.track) == 40 and rv.live is not None and "base1" in app.model.bases, app)
    assert app.rejects == {
        "rover:not_msgpack": 1,
        "rover:missing_field": 1,
        "rover:bad_field": 1,
        "rover:rover_mismatch": 1,
        "rover:unknown_type": 1,
    }
    assert 99 not in rv.track.seq.view and 100 not in rv.track.seq.view
    assert rv.track.error_m.view[4] == pytest.approx(0.0)  # seq 5: 0.01 * 0
    assert rv.track.error_m.view[5] == pytest.approx(0.01)

    # the track is in scene nodes, the GUI shows the live numbers
    # (a loaded machine may need more than one refresh before every fix is drawn)
    def drawn() -> bool:
        app._last_gui = app._last_scene = 0.0  # refresh now, not at the GUI/scene period
        return app.layers.drawn_upto.get("r2") == 40

    _wait(drawn, app)
    assert app.layers.node_count() >= 1
    g = app._gui["r2"]
    assert "5.400" in g.table.content and "km/h" in g.table.content
    assert "RTK fixed" in g.status.content
    # the page is served on loopback
    with urllib.request.urlopen(app.url, timeout=5) as r:
        assert r.status == 200


def test_start_stop_buttons_send_control(live_app: Any) -> None:
    trial, app, pub = live_app
    got: list[schema.Control] = []
    ev = threading.Event()

    def on_ctl(s: Any) -> None:
        got.append(schema.decode(s.payload.to_bytes(), schema.Control))
        ev.set()

    sub = pub.declare_subscriber(keys.control_all(trial.name), on_ctl)
    time.sleep(0.5)
    app._control("r3", "stop")
    assert ev.wait(5.0)
    assert (got[0].rover, got[0].action, got[0].sender) == ("r3", "stop", "viewer-test")
    assert app.model.rovers["r3"].pending is not None
    assert "stop requested" in app._gui["r3"].status.content
    # the evaluator's answer clears the pending request
    app.apply(
        schema.LiveMetrics(rover="r3", run=1, state="finished", t_pub_ns=time.time_ns()),
        time.time_ns(),
    )
    assert app.model.rovers["r3"].pending is None
    ev.clear()
    app._control("r3", "start")
    assert ev.wait(5.0) and got[-1].action == "start"
    sub.undeclare()


def test_read_only_viewer_has_no_controls_and_publishes_nothing() -> None:
    """`navtest viewer --read-only` (a public screen): no Start/Stop buttons, and a forged GUI
    event publishes no control, even with a control sender handed in by mistake."""
    trial = load_trial(DEMO_TRIAL)
    ep = "tcp/127.0.0.1:17621"
    s_view = open_session(ZenohOptions(listen=(ep,), default_endpoint=False))
    s_sub = open_session(ZenohOptions(connect=(ep,), default_endpoint=False))
    app = None
    got: list[schema.Control] = []
    try:
        sender = control_sender(s_view, trial.name, "viewer-test")
        app = ViewerApp(trial, port=18621, send_control=sender, read_only=True)
        sub = s_sub.declare_subscriber(
            keys.control_all(trial.name),
            lambda s: got.append(schema.decode(s.payload.to_bytes(), schema.Control)),
        )
        time.sleep(0.5)
        sender("r1", "stop")  # the path works: a control sent directly arrives
        t_end = time.monotonic() + 5.0
        while not got and time.monotonic() < t_end:
            time.sleep(0.05)
        assert [(c.rover, c.action) for c in got] == [("r1", "stop")]
        assert all(g.start is None and g.stop is None for g in app._gui.values())
        for r in trial.rovers:  # what a click (or a forged GUI event) would call
            app._control(r.id, "start")
            app._control(r.id, "stop")
        time.sleep(1.0)
        assert len(got) == 1, got
        assert all(rv.pending is None for rv in app.model.rovers.values())
        assert "read-only" in app._header.content
        sub.undeclare()
    finally:
        if app is not None:
            app.stop()
        s_sub.close()
        s_view.close()


def test_the_app_keeps_only_the_trail_of_each_track() -> None:
    """ViewerApp with a 5 s trail, trimmed at every scene refresh: a rover's 60 s of fixes
    at 10 Hz leave its track at the trail (plus one trim block), and the drawn nodes cover
    only fixes the track still holds."""
    trial = load_trial(DEMO_TRIAL)
    opts = ViewerOptions(trail_s=5.0, trim_period_s=0.0, tick_s=0.0)
    app = ViewerApp(trial, port=18622, options=opts, read_only=True)
    try:
        lat, lon = trial.frame().to_geodetic([0.0], [0.0])[:2]
        t0 = time.time_ns()
        for s in range(600):
            f = schema.Fix(rover="r1", seq=s, t_gnss_ns=t0 + s * 100_000_000, t_pub_ns=t0,
                           lat_deg=float(lat[0]) + s * 1e-7, lon_deg=float(lon[0]),
                           quality=4)  # fmt: skip
            app.apply(f, t0 + s * 100_000_000)  # (arriving as made)
            if s % 50 == 49:
                app.tick()
        tr = app.model.rovers["r1"].track
        assert 50 <= len(tr) <= 50 + 256 + 50
        assert int(tr.seq.view[-1]) == 599
        for lv in app.layers.levels:
            for c in lv:
                for a, b in c.ranges.values():
                    assert 0 <= a < b <= len(tr)
    finally:
        app.stop()


def _run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "navtest_cli.main", "viewer", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


def test_cli_errors_are_one_line(tmp_path: Path) -> None:
    r = _run_cli("--trial", str(tmp_path / "missing.toml"), "--no-default-endpoint")
    assert r.returncode == 2 and "missing.toml" in r.stderr and "Traceback" not in r.stderr
    r = _run_cli("--trial", "demo", "--trail-min", "-1", "--no-default-endpoint")
    assert r.returncode == 2 and "--trail-min -1" in r.stderr and "Traceback" not in r.stderr
    r = _run_cli("--trial", "somename", "--no-default-endpoint")
    assert r.returncode == 2 and "needs the trial file" in r.stderr, r.stderr
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    r = _run_cli("--recording", str(bad), "--port", "18625")
    assert r.returncode == 2 and "bad.mcap" in r.stderr and "Traceback" not in r.stderr
