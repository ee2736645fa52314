"""Replay of a recording in the viewer: timeline seek forwards and backwards, play at a speed,
a recording cut short by a crash. HTTP port 18630."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from navtest import keys, recording, schema
from navtest.errors import SourceError
from navtest.trial import load_trial
from viewer.app import ViewerApp
from viewer.cli import DEMO_TRIAL
from viewer.replay import Replayer, load_recording

T0 = 1_800_000_000 * 10**9


def _write(path: Path, trial: Any, n: int = 300, chunk: int = 2048) -> None:
    fr = trial.frame()
    w = recording.RecordingWriter(path, chunk_size=chunk)
    try:
        for i in range(1, n + 1):
            t = T0 + i * 100_000_000  # 10 Hz for n/10 s
            lat, lon, h = fr.to_geodetic([-60 + i * 0.15], [-20.0], [0.0])
            f = schema.Fix(
                rover="r2",
                seq=i,
                t_gnss_ns=t,
                t_pub_ns=t,
                lat_deg=float(lat[0]),
                lon_deg=float(lon[0]),
                h_m=float(h[0]),
                quality=4 if i < 200 else 5,
            )
            w.write(keys.rover_fix(trial.name, "r2"), f.encode(), msg_type="fix", log_time_ns=t)
            if i % 5 == 0:
                m = schema.LiveMetrics(
                    rover="r2",
                    run=1,
                    state="running",
                    t_pub_ns=t,
                    last_seq=i,
                    error_m=0.01 * (i % 7),
                )
                w.write(
                    keys.eval_live(trial.name, "r2"), m.encode(), msg_type="live", log_time_ns=t
                )
            # corrections are recorded too but not replayed into the viewer
            if i % 10 == 0:
                c = schema.RtcmCorrection(base="base1", seq=i, t_pub_ns=t, frames=[b"\xd3\x00\x00"])
                w.write(
                    keys.base_rtcm(trial.name, "base1"), c.encode(), msg_type="rtcm", log_time_ns=t
                )
        t = T0 + (n + 1) * 100_000_000
        w.write(
            keys.eval_final(trial.name, "r2"),
            schema.FinalReport(rover="r2", run=1, t_pub_ns=t, report={"duration_s": 29.9}).encode(),
            msg_type="final",
            log_time_ns=t,
        )
    finally:
        w.close()


@pytest.fixture()
def app() -> Any:
    a = ViewerApp(load_trial(DEMO_TRIAL), port=18630, replay_mode=True)
    try:
        yield a
    finally:
        a.stop()


def test_replay_seek_play_and_final(tmp_path: Path, app: ViewerApp) -> None:
    trial = app.trial
    p = tmp_path / "rec.mcap"
    _write(p, trial)
    rec = load_recording(p, trial.name)
    assert len(rec) == 300 + 60 + 1 and not rec.truncated and rec.skipped == 30
    assert rec.duration_s == pytest.approx(30.0)
    r = Replayer(app, rec, start_playing=False)
    r.seek(T0 + 10 * 10**9 + 50_000_000)  # 10 s in: 100 fixes (t = 0.1 .. 10.0 s)
    tr = app.model.rovers["r2"].track
    assert len(tr) == 100
    assert app.layers.drawn_upto["r2"] == 100 and app.layers.node_count() == 1
    r.seek(T0 + 5 * 10**9 + 50_000_000)  # backwards: the view restarts from the beginning
    tr = app.model.rovers["r2"].track
    assert len(tr) == 50 and app.model.rovers["r2"].live is not None
    # play at 50x for ~0.3 s of wall time: about 15 s of recording more
    r.speed = 50.0
    r.playing = True
    r._last_wall = time.monotonic()
    time.sleep(0.3)
    r.step()
    app.tick()
    n = len(app.model.rovers["r2"].track)
    assert 100 <= n <= 300
    assert float(r.slider.value) == pytest.approx((r.cursor_ns - rec.t0_ns) / 1e9, abs=0.1)
    r.seek(T0 + 40 * 10**9)  # past the end: clamped, final report listed
    assert len(app.model.rovers["r2"].track) == 300
    app._last_gui = app._last_scene = 0.0
    app.tick()
    assert app.model.finals == [("r2", 1)]
    assert "r2 · run 1" in app._runs_dd.options


def test_replay_of_a_cut_recording(tmp_path: Path) -> None:
    trial = load_trial(DEMO_TRIAL)
    p = tmp_path / "rec.mcap"
    _write(p, trial, n=3000)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])  # as a kill -9 leaves it
    rec = load_recording(cut, trial.name)
    assert rec.truncated
    assert 0 < len(rec) < 3000 + 600
    # what was read is a prefix of the recording, in time order
    assert (rec.log_t_ns[1:] >= rec.log_t_ns[:-1]).all()
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(SourceError):
        load_recording(junk, trial.name)
    with pytest.raises(SourceError):
        load_recording(tmp_path / "absent.mcap", trial.name)
