"""Live evaluation: run tracking, ordering/dedupe, and the service over real Zenoh peers.

Zenoh ports 17500-17519 (this module)."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from evaluator.live import EvaluatorConfig, LiveEvaluator, RoverLive
from evaluator.live_runs import (
    RunTracker,
    control_boundary_ns,
    dedupe_sorted,
    evaluate_recording,
    run_item,
    runs_of_rover,
    sequence_report,
)
from evaluator.recorder import Recorder, RecorderConfig
from evaluator.synthetic import simulate_path_run
from navtest import keys, schema
from navtest.fixes import FixArray
from navtest.recording import ControlRecord, read_recording
from navtest.trial import Trial, load_trial
from navtest.zconf import ZenohOptions, open_session, publisher_fix

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "navtest" / "data" / "demo.toml"


def demo(mode: str) -> Trial:
    t = load_trial(DEMO)
    return dataclasses.replace(t, runs=dataclasses.replace(t.runs, mode=mode))


def sim_fixes(
    trial: Trial, rover: str, *, t0_ns: int, rate_hz: float = 10.0, **kw: Any
) -> FixArray:
    spec = trial.rover(rover)
    assert spec is not None
    run = simulate_path_run(trial, spec, rate_hz=rate_hz, t0_ns=t0_ns, **kw)
    fx = run.fixes
    return dataclasses.replace(fx, seq=np.arange(len(fx), dtype=np.int64))


def strip(item: dict[str, Any]) -> dict[str, Any]:
    """A run item without what only the live service adds (arrival counters)."""
    return {k: v for k, v in item.items() if k not in ("live", "figure", "_series")}


# ---------------------------------------------------------------------------- pure parts


class _NullPublisher:
    def put(self, _b: bytes) -> None:
        pass


def unplugged_evaluator(cfg: EvaluatorConfig) -> tuple[LiveEvaluator, list[dict[str, Any]]]:
    """A LiveEvaluator without Zenoh (publications go nowhere) and the list its final reports
    are appended to, for driving on_fix_sample/step by hand."""
    ev = LiveEvaluator(cfg)
    ev._pub = lambda key, reliable=False: _NullPublisher()  # type: ignore[method-assign]
    finals: list[dict[str, Any]] = []
    ev.on_final = finals.append
    return ev, finals


def test_sequence_report_gaps_and_resets() -> None:
    rep = sequence_report(np.array([3, 4, 5, 8, 9, 12, 0, 1], dtype=np.int64))
    assert rep["first"] == 3 and rep["last"] == 1
    assert rep["gaps"] == [[6, 7], [10, 11]]
    assert rep["missing"] == 4 and rep["gap_count"] == 2 and rep["resets"] == 1
    assert sequence_report(np.array([], dtype=np.int64))["first"] is None


def test_dedupe_sorted_keeps_first_of_each_epoch() -> None:
    fx = FixArray.from_columns(
        t_ns=[30, 10, 20, 10, 30], lat_deg=[3.0, 1.0, 2.0, 9.0, 9.0], lon_deg=[0.0] * 5
    )
    out, tp, dropped = dedupe_sorted(fx, np.array([5, 1, 2, 3, 4], dtype=np.int64))
    assert dropped == 2
    assert out.t_ns.tolist() == [10, 20, 30]
    assert out.lat_deg.tolist() == [1.0, 2.0, 3.0]
    assert tp.tolist() == [1, 2, 5]


def test_control_boundary_from_rover_clock() -> None:
    # rover clock: GNSS times lag publish times by 1 s (e.g. a receiver log replayed)
    t_gnss = np.array([100, 200, 300], dtype=np.int64)
    t_pub = t_gnss + 1000
    assert control_boundary_ns(t_gnss, t_pub, 1250) == 250
    assert control_boundary_ns(t_gnss, t_pub, 1100) == 100
    assert control_boundary_ns(t_gnss, t_pub, 500) == 100 - 600  # before every fix
    assert control_boundary_ns(t_gnss[:0], t_pub[:0], 777) == 777


def test_control_runs_split_exactly_at_boundaries() -> None:
    trial = demo("control")
    t0 = 1_780_272_000_000_000_000
    fx = sim_fixes(trial, "r2", t0_ns=t0, speed_mps=2.0)
    tp = fx.t_ns + 30_000_000  # published 30 ms after the epoch
    n = len(fx)
    ctl = [
        ControlRecord("r2", "start", int(tp[10]) + 1, 0, "t"),
        ControlRecord("r2", "stop", int(tp[100]) + 1, 0, "t"),
        ControlRecord("r2", "start", int(tp[150]) + 1, 0, "t"),
        ControlRecord("r2", "stop", int(tp[n - 5]) + 1, 0, "t"),
    ]
    runs = runs_of_rover("r2", fx, tp, ctl, trial.rover("r2"), trial)
    assert [r.run for r in runs] == [1, 2]
    assert runs[0].fixes.seq[0] == 11 and runs[0].fixes.seq[-1] == 100
    assert runs[1].fixes.seq[0] == 151 and runs[1].fixes.seq[-1] == n - 5
    assert all(r.ended_by == "control" for r in runs)


def _feed_chunked(tr: RunTracker, fx: FixArray, tp: Any, sizes: list[int]) -> list[Any]:
    out = []
    pos = 0
    k = 0
    while pos < len(fx):
        m = sizes[k % len(sizes)]
        out += tr.feed(fx.take(slice(pos, pos + m)), tp[pos : pos + m])
        pos += m
        k += 1
    return out + tr.finish()


def test_auto_runs_live_chunks_equal_offline() -> None:
    """Two loops of the circle, fed in irregular small chunks (as live) and at once (as a
    recording): same runs, and the live streaming snapshot equals the batch report."""
    trial = demo("auto")
    t0 = 1_780_272_000_000_000_000
    fx = sim_fixes(trial, "r1", t0_ns=t0, loops=2.0, speed_mps=1.2, noise_m=0.01)
    tp = fx.t_ns + 20_000_000
    spec = trial.rover("r1")
    offline = runs_of_rover("r1", fx, tp, [], spec, trial)
    assert len(offline) >= 1
    tr = RunTracker("r1", spec, trial, live=True)
    live = _feed_chunked(tr, fx, tp, [1, 3, 7, 2, 50, 1])
    assert [(r.run, len(r.fixes)) for r in live] == [(r.run, len(r.fixes)) for r in offline]
    for a, b in zip(live, offline, strict=True):
        assert np.array_equal(a.fixes.t_ns, b.fixes.t_ns)
        assert run_item(a, spec, trial) == run_item(b, spec, trial)
    # streaming snapshot of an open run == batch evaluation of the same fixes
    tr2 = RunTracker("r1", spec, trial, live=True)
    half = len(fx) // 3
    for i in range(0, half, 5):
        tr2.feed(fx.take(slice(i, min(i + 5, half))), tp[i : min(i + 5, half)])
    if tr2.state == "running":
        snap = tr2.snapshot()
        assert snap is not None and snap["fixes"]["total"] > 0


def _fix(i: int, t0: int, lat: float = 41.76, seq: int | None = None) -> schema.Fix:
    t = t0 + i * 100_000_000
    return schema.Fix(
        rover="r2", seq=i if seq is None else seq, t_gnss_ns=t, t_pub_ns=t + 5, lat_deg=lat,
        lon_deg=123.42, h_m=40.0, quality=4, sats=12, hdop=0.8, speed_mps=1.0, course_deg=90.0,
    )  # fmt: skip


def test_rover_reorder_dedupe_late() -> None:
    trial = demo("whole")
    r = RoverLive("r2", trial.rover("r2"), trial, True, reorder_s=0.5)
    o = r.order
    t0 = 1_780_272_000_000_000_000
    wall = time.time_ns()
    now = 100.0
    for i in (0, 1, 2):
        assert o.arrive(_fix(i, t0), now, wall) == "released"
    assert o.arrive(_fix(4, t0), now, wall) == "held"  # 3 is missing: 4 waits
    o.arrive(_fix(5, t0), now, wall)
    assert [x.seq for x in o.released] == [0, 1, 2]
    o.arrive(_fix(3, t0), now + 0.1, wall)  # the gap fills: 3, 4, 5 released in order
    assert [x.seq for x in o.released] == [0, 1, 2, 3, 4, 5]
    assert o.arrive(_fix(5, t0), now + 0.1, wall) == "duplicate"
    o.arrive(_fix(8, t0), now + 0.2, wall)  # 6, 7 lost for good
    o.release(now + 0.3, 0.5)
    assert o.released[-1].seq == 5
    o.release(now + 0.8, 0.5)  # waited long enough
    assert o.released[-1].seq == 8
    r.flush()
    # arrives after 8 was released: late, joins its run
    assert o.arrive(_fix(6, t0), now + 1.0, wall) == "late"
    assert r.counts["duplicates"] == 1 and r.counts["late"] == 1
    assert r.tracker is not None
    (sl,) = r.tracker.finish()
    assert sl.fixes.seq.tolist() == [0, 1, 2, 3, 4, 5, 6, 8]
    assert sequence_report(sl.fixes.seq)["gaps"] == [[7, 7]]


def test_rover_restart_is_released_at_once_and_not_counted_as_reordering() -> None:
    trial = demo("whole")
    r = RoverLive("r2", trial.rover("r2"), trial, True, reorder_s=1.0)
    o = r.order
    t0 = 1_780_272_000_000_000_000
    wall = time.time_ns()
    now = 100.0
    for i in range(30):
        o.arrive(_fix(i, t0), now + 0.1 * i, wall)
    assert o.released[-1].seq == 29 and not o.heap
    # the agent restarts: its seq begins again at 0 while GNSS time goes on
    for k in range(5):
        o.arrive(_fix(30 + k, t0, seq=k), now + 3.0 + 0.1 * k, wall)
        assert not o.heap and o.released[-1].seq == k  # released as it came, not held 1 s
    assert r.counts["seq_restarts"] == 1 and r.counts["reordered"] == 0
    # the new sequence is a sequence like any: a gap in it is held for the reorder window
    o.arrive(_fix(36, t0, seq=6), now + 3.6, wall)
    assert o.heap and o.released[-1].seq == 4
    o.arrive(_fix(35, t0, seq=5), now + 3.7, wall)  # the missing one, out of order
    assert not o.heap and [x.seq for x in o.released[-3:]] == [4, 5, 6]
    assert r.counts["reordered"] == 1 and r.counts["seq_restarts"] == 1
    # a fix older than the restart is late, whatever its seq
    before = _fix(29, t0, seq=99)
    o.arrive(dataclasses.replace(before, t_gnss_ns=before.t_gnss_ns + 1), now + 3.8, wall)
    assert r.counts["late"] == 1 and r.counts["seq_restarts"] == 1


class _Payload:
    def __init__(self, b: bytes) -> None:
        self.b = b

    def to_bytes(self) -> bytes:
        return self.b


class _Sample:
    def __init__(self, key: str, b: bytes) -> None:
        self.key_expr = key
        self.payload = _Payload(b)


class _FakeSub:
    """try_recv like a Zenoh FIFO handler: the given samples, then nothing."""

    def __init__(self, samples: list[_Sample]) -> None:
        self.samples = samples

    def try_recv(self) -> _Sample | None:
        return self.samples.pop(0) if self.samples else None


def test_status_reports_the_main_loop_and_the_input_lag() -> None:
    trial = demo("whole")
    ev = LiveEvaluator(EvaluatorConfig(trial=trial, evaluator_id="e1"))
    sent: dict[str, list[bytes]] = {}

    class Pub:
        def __init__(self, key: str) -> None:
            self.key = key

        def put(self, payload: bytes) -> None:
            sent.setdefault(self.key, []).append(payload)

    ev._pub = lambda key, reliable=False: Pub(key)  # type: ignore[method-assign]
    lag_ns = 300_000_000  # fixes published 300 ms before they are read
    t0 = time.time_ns() - lag_ns
    fixes = [
        schema.Fix(rover=rid, seq=i, t_gnss_ns=t0 + i * 100_000_000, t_pub_ns=t0 + i,
                   lat_deg=41.76, lon_deg=123.42, h_m=40.0, quality=4)
        for i in range(3)
        for rid in ("r1", "r2")
    ]  # fmt: skip
    samples = [_Sample(keys.rover_fix("lb", f.rover), f.encode()) for f in fixes]
    ev.cfg.status_period_s = 0.05
    th = threading.Thread(target=ev._loop, args=(_FakeSub(samples), _FakeSub([])))
    th.start()
    time.sleep(0.3)
    ev.stop()
    th.join(10)
    statuses = [
        schema.decode(b, schema.EvaluatorStatus) for b in sent[keys.evaluator_status(ev.name, "e1")]
    ]
    assert ev.fixes_total == 6
    loops = [st.loop for st in statuses]
    assert all(set(lp) == {"passes", "pass_max_ms", "input_lag_max_ms", "due_max"} for lp in loops)
    # the period that read the fixes saw them 300 ms old; later periods read nothing
    lags = [lp["input_lag_max_ms"] for lp in loops]
    assert 300.0 <= max(lags) < 300.0 + 5_000.0
    assert sorted(lags)[0] == 0.0
    assert sum(lp["passes"] for lp in loops) >= 10 and all(lp["pass_max_ms"] >= 0 for lp in loops)
    assert max(lp["pass_max_ms"] for lp in loops) > 0.0


# ---------------------------------------------------------------------------- over Zenoh


def zopts(listen: int | None = None, connect: int | None = None) -> ZenohOptions:
    return ZenohOptions(
        mode="peer",
        listen=(f"tcp/127.0.0.1:{listen}",) if listen else (),
        connect=(f"tcp/127.0.0.1:{connect}",) if connect else (),
        default_endpoint=False,
    )


@pytest.fixture
def service(tmp_path: Path) -> Iterator[tuple[LiveEvaluator, Recorder, Path, Any]]:
    trial = demo("control")
    ev = LiveEvaluator(
        EvaluatorConfig(
            trial=trial, zenoh=zopts(listen=17501), out_dir=tmp_path / "out", reorder_s=0.3
        )
    )
    rec = Recorder(
        RecorderConfig(trial="demo", output=tmp_path / "rec.mcap", zenoh=zopts(connect=17501))
    )
    threads = [threading.Thread(target=ev.run), threading.Thread(target=rec.run)]
    for th in threads:
        th.start()

    def stop_all() -> None:
        ev.stop()
        rec.stop()
        for th in threads:
            th.join(30)

    try:
        assert ev.ready.wait(15) and rec.ready.wait(15)
        yield ev, rec, tmp_path, stop_all
    finally:
        stop_all()


def plain_client(port: int) -> Any:
    """A Zenoh session built with plain zenoh (no navtest helpers), as an outsider would."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


def test_service_runs_duplicates_reorder_and_reevaluation(
    service: tuple[LiveEvaluator, Recorder, Path, Any],
) -> None:
    ev, rec, tmp, stop_all = service
    trial = ev.trial
    outsider = plain_client(17501)
    live_msgs: list[dict[str, Any]] = []
    finals: list[dict[str, Any]] = []
    s1 = outsider.declare_subscriber(
        "navtest/demo/eval/*/live",
        lambda s: live_msgs.append(msgpack.unpackb(s.payload.to_bytes())),
    )
    s2 = outsider.declare_subscriber(
        "navtest/demo/eval/*/final", lambda s: finals.append(msgpack.unpackb(s.payload.to_bytes()))
    )
    pub_s = open_session(zopts(connect=17501))
    try:
        time.sleep(0.5)
        now = time.time_ns()
        fx = {
            "r1": sim_fixes(trial, "r1", t0_ns=now, rate_hz=20.0, speed_mps=6.5, noise_m=0.02),
            "r2": sim_fixes(trial, "r2", t0_ns=now, rate_hz=20.0, speed_mps=8.0, noise_m=0.02),
            "r3": sim_fixes(trial, "r3", t0_ns=now, rate_hz=20.0, speed_mps=21.0, noise_m=0.05),
        }
        n = min(len(f) for f in fx.values())
        pubs = {r: publisher_fix(pub_s, keys.rover_fix("demo", r)) for r in fx}
        cpubs = {r: publisher_fix(pub_s, keys.control("demo", r)) for r in fx}

        def fix_msg(r: str, i: int) -> bytes:
            d = fx[r].record(i)
            return schema.Fix(
                rover=r, seq=i, t_gnss_ns=d["t_ns"], t_pub_ns=time.time_ns(), lat_deg=d["lat_deg"],
                lon_deg=d["lon_deg"], h_m=d["h_m"], quality=4, speed_mps=d["speed_mps"],
                course_deg=d["course_deg"],
            ).encode()  # fmt: skip

        # the routes settle first: each rover's first fix again and again until both the
        # evaluator and the recorder have some (a start control sent before the recorder's
        # subscription reached the publisher would be missing from the recording)
        deadline = time.monotonic() + 15
        while (ev.fixes_total < 3 or rec.messages < 3) and time.monotonic() < deadline:
            for r in fx:
                pubs[r].put(fix_msg(r, 0))
            time.sleep(0.05)
        held: list[bytes] = []
        for i in range(n):
            for r in fx:
                if i == 5:
                    c = schema.Control(rover=r, action="start", t_pub_ns=time.time_ns(), sender="t")
                    cpubs[r].put(c.encode())
                if i == n - 5:
                    c = schema.Control(rover=r, action="stop", t_pub_ns=time.time_ns(), sender="t")
                    cpubs[r].put(c.encode())
                msg = fix_msg(r, i)
                if r == "r3" and 40 <= i < 44:
                    held.append(msg)  # r3: 40..43 arrive after 44 (reordered)
                    continue
                pubs[r].put(msg)
                if r == "r3" and i == 44:
                    for m in reversed(held):
                        pubs[r].put(m)
                if r == "r2" and i % 10 == 0:
                    pubs[r].put(msg)  # duplicates (as after a reconnection)
            if i == 20:
                pubs["r1"].put(b"\x93garbage")  # rejected, counted, nothing else changes
            time.sleep(0.015)
        deadline = time.monotonic() + 15
        while len(finals) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert sorted(f["rover"] for f in finals) == ["r1", "r2", "r3"]
        # the outsider queries a finished run's report by number
        replies = list(outsider.get("navtest/demo/eval/r2/final/1", timeout=3.0))
        got = [msgpack.unpackb(rp.ok.payload.to_bytes()) for rp in replies if rp.ok is not None]
        assert got and got[0]["type"] == "final" and got[0]["run"] == 1
        assert got[0]["report"]["fixes"]["total"] == n - 10
        # and the current live metrics
        replies = list(outsider.get("navtest/demo/eval/r1/live", timeout=3.0))
        lm = [msgpack.unpackb(rp.ok.payload.to_bytes()) for rp in replies if rp.ok is not None]
        assert lm and lm[0]["type"] == "live" and lm[0]["rover"] == "r1"
    finally:
        s1.undeclare()
        s2.undeclare()
        outsider.close()
        pub_s.close()
    # live metrics: every rover, running with metrics, at >= 2 Hz while running
    running = [m for m in live_msgs if m["state"] == "running" and m["metrics"]]
    assert {m["rover"] for m in running} == {"r1", "r2", "r3"}
    for r in ("r1", "r2", "r3"):
        ts = [m["t_pub_ns"] for m in live_msgs if m["rover"] == r and m["state"] == "running"]
        assert len(ts) >= 2
        gaps_s = np.diff(ts) / 1e9
        # >= 2 Hz; a loaded test machine may delay a single one, never the typical one
        assert float(np.median(gaps_s)) <= 0.5 and float(gaps_s.max()) < 1.0
    by = {f["rover"]: f["report"] for f in finals}
    assert by["r2"]["live"]["duplicates"] >= n // 10 - 1
    assert by["r3"]["sequence"]["gaps"] == [] and by["r3"]["fixes"]["total"] == n - 10
    assert by["r3"]["live"]["reordered"] + by["r3"]["live"]["late"] >= 3
    assert ev.rejects["not_msgpack"] == 1
    stop_all()
    # re-evaluation of the recording: the same runs, number for number
    recording = read_recording(tmp / "rec.mcap")
    assert len(recording.controls) == 6
    again = evaluate_recording(recording, trial)
    offline = {it["rover"]: it for it in again["runs"]}
    for r in ("r1", "r2", "r3"):
        assert strip(offline[r]) == strip(by[r]), r
    # reports on disk, JSON as `navtest evaluate` writes it
    disk = json.loads((tmp / "out" / "report.json").read_text())
    assert disk["schema"] == "navtest.report/1" and len(disk["runs"]) == 3


def test_auto_mode_service_equals_offline_without_network() -> None:
    """The service's own logic in auto mode (no Zenoh): two loops of the circle and a static
    test, fixes arriving with duplicates and local reordering; the finals at shutdown equal
    the re-evaluation of the same fixes."""
    from evaluator.synthetic import simulate_static
    from navtest.recording import Recording

    trial = demo("auto")
    ev, finals = unplugged_evaluator(EvaluatorConfig(trial=trial, reorder_s=0.5))
    t0 = 1_780_272_000_000_000_000
    r1 = sim_fixes(trial, "r1", t0_ns=t0, loops=2.3, speed_mps=1.5, noise_m=0.01)
    spec5 = trial.rover("r5")
    assert spec5 is not None
    st, _arr = simulate_static(trial, spec5, visits=3, t0_ns=t0)
    r5 = dataclasses.replace(st.fixes, seq=np.arange(len(st.fixes), dtype=np.int64))
    msgs: list[tuple[float, str, bytes]] = []
    rng = np.random.default_rng(3)
    for rid, fx in (("r1", r1), ("r5", r5)):
        for i in range(len(fx)):
            d = fx.record(i)
            t_pub = int(d["t_ns"]) + 25_000_000
            m = schema.Fix(rover=rid, seq=i, t_gnss_ns=d["t_ns"], t_pub_ns=t_pub, lat_deg=d["lat_deg"],
                           lon_deg=d["lon_deg"], h_m=d["h_m"], quality=4, speed_mps=d["speed_mps"],
                           course_deg=d["course_deg"]).encode()  # fmt: skip
            arrival = (t_pub - t0) / 1e9 + float(rng.uniform(0, 0.15))  # jitter: reordering
            msgs.append((arrival, rid, m))
            if i % 17 == 0:
                msgs.append((arrival + 0.3, rid, m))  # duplicate
    msgs.sort(key=lambda x: x[0])
    base = 1000.0
    step_t = 0.0
    for arr, rid, m in msgs:
        while step_t < arr:
            ev.step(base + step_t)
            step_t += 0.05
        ev.on_fix_sample(keys.rover_fix("demo", rid), m, base + arr)
    # bad input on the wire: counted by reason, nothing else changes
    good = schema.Fix(rover="r1", seq=1, t_gnss_ns=1, t_pub_ns=1, lat_deg=1.0, lon_deg=2.0)
    ev.on_fix_sample("navtest/demo/rover/bad id/fix", good.encode(), base)
    ev.on_fix_sample("navtest/demo/rover/r2/fix", good.encode(), base)  # r1's fix on r2's key
    ev.on_fix_sample("navtest/demo/rover/r1/fix", b"\x81\xa4type\xa3fix", base)
    wrong = schema.Control(rover="r1", action="start", t_pub_ns=1).encode()
    ev.on_fix_sample("navtest/demo/rover/r1/fix", wrong, base)
    assert ev.rejects == {"bad_rover_id": 1, "rover_mismatch": 1, "bad_version": 1, "wrong_type": 1}
    ev._shutdown()  # end of data, as the service's shutdown does it (without a session)
    rec = Recording()
    for rid, fx in (("r1", r1), ("r5", r5)):
        rec.fixes[rid] = fx
        rec.fix_t_pub_ns[rid] = fx.t_ns + 25_000_000
    again = evaluate_recording(rec, trial)
    live_runs = sorted((f["rover"], f["run"]) for f in finals)
    off = {(it["rover"], it["run"]): it for it in again["runs"] + again["static"]}
    assert live_runs == sorted(off)
    assert ("r1", 1) in off and ("r5", 1) in off
    for f in finals:
        assert strip(f) == off[(f["rover"], f["run"])]
    r1_live = next(f for f in finals if f["rover"] == "r1" and f["run"] == 1)
    assert r1_live["live"]["duplicates"] > 5 and r1_live["ended_by"] == "auto"
    # two full loops, then the third open at the end of the data
    assert [f["ended_by"] for f in finals if f["rover"] == "r1"] == ["auto", "auto", "end"]


def test_rovers_key_expression_splits_the_trial() -> None:
    trial = demo("auto")  # rovers r1..r5
    ev = LiveEvaluator(EvaluatorConfig(trial=trial, rovers="r1"))
    assert sorted(ev.rovers) == ["r1"] and ev.fix_key == "navtest/demo/rover/r1/fix"
    ev2 = LiveEvaluator(EvaluatorConfig(trial=trial, rovers="r$*"))
    assert sorted(ev2.rovers) == ["r1", "r2", "r3", "r4", "r5"]
    ev3 = LiveEvaluator(EvaluatorConfig(trial=trial, rovers="navtest/demo/rover/x$*/fix"))
    assert ev3.rovers == {} and ev3._mine("x7") and not ev3._mine("r1")
    c = schema.Control(rover="r1", action="start", t_pub_ns=1).encode()
    ev3.on_control_sample("navtest/demo/control/r1", c, 0.0)
    assert ev3.rovers == {}  # not its rover: ignored


def test_live_metrics_leave_right_after_the_fix_that_makes_them_due() -> None:
    """A rover's live metrics fall due at the first fix released in a later live period of
    the rover's own phase than the newest fix they last carried (and half a period or more
    after it), and go out by `publish_due` right after that batch of samples (no wait for
    the 10 ms step); fixes before that only queue; a rover that falls quiet is still
    published by the step once 1.2 periods (at most 0.48 s) have passed, and that leaves
    its due rule alone."""
    import msgpack

    trial = demo("whole")
    ev, _finals = unplugged_evaluator(EvaluatorConfig(trial=trial, live_hz=2.5))
    fx = sim_fixes(trial, "r1", t0_ns=1_780_272_000_000_000_000, loops=0.2, speed_mps=1.5)
    key = keys.rover_fix("demo", "r1")
    live_key = keys.eval_live("demo", "r1")
    base = 500.0
    # r1's fixes come every 0.1 s (GNSS time), and its live periods (0.4 s) begin 0.35 s
    # after the first + 0.4 k (GNSS time)
    t0 = int(fx.t_ns[0])
    assert np.diff(fx.t_ns[:8]).tolist() == [100_000_000] * 7
    assert 0 <= ev.rovers["r1"].pacing.phase_ns < 400_000_000  # from its id
    ev.rovers["r1"].pacing.phase_ns = (t0 + 350_000_000) % 400_000_000

    def send(i: int, now: float) -> None:
        d = fx.record(i)
        m = schema.Fix(rover="r1", seq=i, t_gnss_ns=d["t_ns"], t_pub_ns=d["t_ns"],
                       lat_deg=d["lat_deg"], lon_deg=d["lon_deg"], h_m=d["h_m"], quality=4)  # fmt: skip
        ev.on_fix_sample(key, m.encode(), now)

    def last_seq() -> int:
        return int(msgpack.unpackb(ev._cache[live_key])["last_seq"])

    send(0, base)  # the first fix: due at once
    assert [r.id for r in ev.schedule.due] == ["r1"]
    assert ev.publish_due(base) == 1 and last_seq() == 0 and not ev.schedule.due
    for i in range(1, 4):  # 0.1 .. 0.3 s: the same live period, only queued
        send(i, base + 0.1 * i)
        assert not ev.schedule.due
    assert ev.publish_due(base + 0.3) == 0 and last_seq() == 0
    send(4, base + 0.4)  # the next period: due, and carries every fix so far
    assert ev.publish_due(base + 0.4) == 1 and last_seq() == 4
    # the payload is LiveMetrics' own map, key for key and in order, and validates
    payload = ev._cache[live_key]
    lm = schema.decode(payload, schema.LiveMetrics)
    assert list(msgpack.unpackb(payload)) == list(lm.to_dict())
    assert lm.recent_seq == [1, 2, 3, 4] and lm.recent_error_m is not None
    assert len(lm.recent_error_m) == 4 and lm.state == "running" and lm.last_seq == 4
    # quiet rover: nothing due until the step sees 0.48 s without live metrics
    ev.step(base + 0.85)
    assert ev._cache[live_key] and last_seq() == 4 and ev.rovers["r1"].pacing.last_pub == base + 0.4
    ev.step(base + 0.89)
    assert ev.rovers["r1"].pacing.last_pub == base + 0.89 and last_seq() == 4
    assert ev.rovers["r1"].pacing.pub_fix_mono == base + 0.4  # that carried no new fix
    assert ev.rovers["r1"].pacing.pub_fix_t_ns == t0 + 400_000_000
    # a fix after a seq gap waits in the reorder buffer (1 s): the step releases it; in GNSS
    # time it lies in the same live period as fix 4, 0.2 s after it, so it goes out with
    # the floor's next live metrics
    send(6, base + 0.95)
    assert ev._held == {"r1": ev.rovers["r1"]} and not ev.schedule.due and last_seq() == 4
    ev.step(base + 1.5)
    assert last_seq() == 4 and ev._held  # still waiting (and published by the floor)
    ev.step(base + 1.96)
    assert last_seq() == 4 and not ev._held and not ev.schedule.due
    ev.step(base + 1.99)
    assert last_seq() == 6
    # a slice limit leaves the rest queued, in the order they fell due (the other rovers
    # were published by those steps too, quiet since the start: 0.9 periods later)
    for j, rid in enumerate(("r2", "r3", "r4")):
        d = sim_fixes(trial, rid, t0_ns=1_780_272_000_000_000_000, loops=0.05).record(0)
        m = schema.Fix(rover=rid, seq=0, t_gnss_ns=d["t_ns"], t_pub_ns=d["t_ns"],
                       lat_deg=d["lat_deg"], lon_deg=d["lon_deg"], h_m=d["h_m"], quality=4)  # fmt: skip
        ev.on_fix_sample(keys.rover_fix("demo", rid), m.encode(), base + 2.5 + j * 0.01)
    assert [r.id for r in ev.schedule.due] == ["r2", "r3", "r4"]
    assert ev.publish_due(base + 2.55, limit=2) == 2 and [r.id for r in ev.schedule.due] == ["r4"]


def test_rovers_published_together_after_a_stall_fall_back_to_their_own_phases() -> None:
    """After a stall, every rover's live metrics go out together; within a live period each
    rover is back at its own phase, so publications spread evenly over the period again
    (under a rule counting from the last publication they would fall due together at every
    period from then on), and each 10 Hz rover keeps its 2.5 Hz."""
    trial = demo("whole")
    ev, _finals = unplugged_evaluator(EvaluatorConfig(trial=trial, live_hz=2.5))
    ids = [f"u{i:03d}" for i in range(200)]  # not in the trial: evaluated against no path
    sent: list[tuple[float, str]] = []

    class _Log:
        def __init__(self, key: str) -> None:
            self.rover = key.split("/")[3]

        def put(self, _payload: bytes) -> None:
            sent.append((now, self.rover))

    ev._pub = lambda key, reliable=False: _Log(key)  # type: ignore[method-assign]
    payloads = {}
    t0_ns = 1_780_272_000_000_000_000
    for i, rid in enumerate(ids):
        for k in range(45):
            t = t0_ns + k * 100_000_000 + i * 500_000
            payloads[(i, k)] = schema.Fix(
                rover=rid, seq=k, t_gnss_ns=t, t_pub_ns=t, lat_deg=41.76 + k * 1e-6,
                lon_deg=123.42, h_m=40.0, quality=4,
            ).encode()  # fmt: skip
    # arrivals: rover i's fix k at k * 0.1 + i * 0.0005 s; passes every millisecond, but none
    # between 2.0 and 2.3 s (a stall: what arrived meanwhile is read at 2.3 s)
    arrivals = sorted((k * 0.1 + i * 0.0005, i, k) for i in range(200) for k in range(45))
    base = 1000.0
    j = 0
    for ms in range(0, 4500):
        now = base + ms / 1000.0
        if 2.0 < ms / 1000.0 < 2.3:
            continue
        while j < len(arrivals) and base + arrivals[j][0] <= now:
            _t, i, k = arrivals[j]
            ev.on_fix_sample(keys.rover_fix("demo", ids[i]), payloads[(i, k)], now)
            j += 1
        ev.publish_due(now)
        if ms % 10 == 0:
            ev.step(now)
    at_stall_end = sum(1 for t, _r in sent if t == base + 2.3)
    # the stall made every rover whose live period began in it due at once: 0.3 s of 0.4 s
    assert at_stall_end >= 140
    mine = set(ids)  # (the trial's own rovers, quiet, go out by the 2 Hz floor)
    later = [(t - base, r) for t, r in sent if base + 2.8 <= t < base + 4.4 and r in mine]
    bins = np.bincount([int((t - 2.8) / 0.1) for t, _r in later], minlength=16)
    mean = len(later) / 16
    assert abs(mean - 200 * 2.5 / 10) < 3  # 2.5 Hz per rover
    assert bins.max() < 1.7 * mean and bins.min() > 0.4 * mean, bins.tolist()
    per_rover = np.bincount([ids.index(r) for _t, r in later], minlength=200)
    assert per_rover.min() >= 3 and per_rover.max() <= 5  # 1.6 s at 2.5 Hz: 4 each


_T0_NS = 1_780_272_000_000_000_000


def _drive_r1(
    ev: LiveEvaluator,
    base: float,
    fixes: list[tuple[float, int]],
    ms: range,
    stalled: Callable[[float], bool] = lambda _s: False,
) -> list[tuple[float, int]]:
    """Rover r1's fixes, each (arrival s after `base`, GNSS time ns), handed to the evaluator
    as its main loop would: a pass every millisecond of `ms` (none while `stalled(s)`, so
    what arrives meanwhile is read after), a step every 10 ms. Returns r1's live messages as
    (time, last_seq)."""
    out: list[tuple[float, int]] = []
    clock = [0.0]

    class _Log:
        def put(self, payload: bytes) -> None:
            out.append((clock[0], int(msgpack.unpackb(payload)["last_seq"])))

    ev._pub = lambda key, reliable=False: (  # type: ignore[method-assign]
        _Log() if key.endswith("/r1/live") else _NullPublisher()
    )
    k = 0
    for m_s in ms:
        now = clock[0] = base + m_s / 1000.0
        if stalled(m_s / 1000.0):
            continue
        while k < len(fixes) and base + fixes[k][0] <= now:
            t = fixes[k][1]
            m = schema.Fix(rover="r1", seq=k, t_gnss_ns=t, t_pub_ns=t, lat_deg=41.76,
                           lon_deg=123.42 + k * 1e-7, h_m=40.0, quality=4)  # fmt: skip
            ev.on_fix_sample(keys.rover_fix("demo", "r1"), m.encode(), now)
            k += 1
        ev.publish_due(now)
        if m_s % 10 == 0:
            ev.step(now)
    return out


@pytest.mark.parametrize("offset_s", [-0.002, -0.0005, 0.0, 0.0005, 0.002, 0.05])
def test_fixes_jittering_around_the_start_of_a_live_period_never_wait_for_the_floor(
    offset_s: float,
) -> None:
    """A 10 Hz rover whose fixes lie right around the start of its live periods (GNSS times
    a few ms early or late, alternating, as a receiver stamping fixes by its own clock would
    give): every live message goes out at the fix that made it due (never by the floor with
    an older fix), at most 0.41 s apart, at 2.5 to 3.4 Hz."""
    trial = demo("whole")
    ev, _finals = unplugged_evaluator(EvaluatorConfig(trial=trial, live_hz=2.5))
    base = 800.0
    # periods start at the fixes' own moments (their GNSS times, about t0 + 0.1 s k)
    ev.rovers["r1"].pacing.phase_ns = (_T0_NS + round(offset_s * 1e9)) % 400_000_000
    arrive = {k: 0.1 * k + (0.002 if k % 2 else -0.002) for k in range(100)}
    # stamped as they arrive
    fixes = [(arrive[k], _T0_NS + round(arrive[k] * 1e9)) for k in range(100)]
    out = _drive_r1(ev, base, fixes, range(-10, 10_000))
    out = [(t, s) for t, s in out if t <= base + 9.9]  # while fixes come
    stale = [
        (round(t - base, 4), s, round(t - base - arrive[s], 4))
        for t, s in out
        if t - base - arrive[s] >= 0.0015
    ]
    assert not stale, stale[:5]
    gaps = np.diff([t for t, _s in out])
    assert gaps.max() <= 0.41
    assert 2.5 <= len(out) / 9.9 <= 3.4


def test_live_metrics_that_left_late_are_due_again_at_the_next_period_not_by_the_floor() -> None:
    """A 5 Hz rover whose live metrics left 120 ms late (the evaluator stood still when the
    fix that made them due came): the next ones go out at the first fix of its next live
    period in GNSS time, as always, carrying a fix milliseconds old. Counted from when the
    late fix was released instead, its next due fix would come after the 0.48 s floor,
    which would send a fix ~180 ms old."""
    trial = demo("whole")
    ev, _finals = unplugged_evaluator(EvaluatorConfig(trial=trial, live_hz=2.5))
    base = 900.0
    # periods start 50 ms before every other fix
    ev.rovers["r1"].pacing.phase_ns = (_T0_NS + 350_000_000) % 400_000_000
    fixes = [(0.2 * k, _T0_NS + k * 200_000_000) for k in range(30)]
    # a stall: fix 10 (2.0 s) is read, and its live metrics leave, at 2.12 s
    out = _drive_r1(ev, base, fixes, range(0, 6_000), stalled=lambda s: 1.995 < s < 2.12)
    out = [(round(t - base, 3), s) for t, s in out if t <= base + 5.8]
    assert (2.12, 10) in out  # the late one, and then fix 12 (2.4 s), 14, ...
    after = [(t, s) for t, s in out if t > 2.12]
    assert [s for _t, s in after] == list(range(12, 30, 2)), after
    assert all(abs(t - 0.2 * s) < 0.002 for t, s in after), after


def test_a_replay_at_ten_times_real_time_gets_live_metrics_at_5_hz() -> None:
    """Fixes whose GNSS time runs 10x faster than the evaluator's clock (`navtest replay`
    at 10x): every one falls in a later live period, but live metrics wait half a period
    (evaluator time) after the fix the last ones carried: 5 Hz, not 100 Hz."""
    trial = demo("whole")
    ev, _finals = unplugged_evaluator(EvaluatorConfig(trial=trial, live_hz=2.5))
    # 100 fixes a second, 0.1 s apart in GNSS time
    fixes = [(0.01 * k, _T0_NS + k * 100_000_000) for k in range(500)]
    out = _drive_r1(ev, 600.0, fixes, range(0, 5_000))
    gaps = np.diff([t for t, _s in out])
    assert 4.5 <= len(out) / 5.0 <= 5.2 and gaps.min() >= 0.199 and gaps.max() <= 0.22


def test_a_backlog_of_due_live_metrics_sends_the_fresh_first_and_still_drains_the_oldest() -> None:
    """More rovers due than a slice takes (a backlog after a stall): those due for under
    20 ms go first, newest first, up to half the slice; the rest of the slice goes to the
    oldest, in the order they fell due, so every rover still gets its turn."""
    trial = demo("whole")
    ev, _finals = unplugged_evaluator(EvaluatorConfig(trial=trial, live_hz=2.5))
    t0_ns = 1_780_272_000_000_000_000

    def first_fix(rid: str, now: float) -> None:
        m = schema.Fix(rover=rid, seq=0, t_gnss_ns=t0_ns, t_pub_ns=t0_ns, lat_deg=41.76,
                       lon_deg=123.42, h_m=40.0, quality=4)  # fmt: skip
        ev.on_fix_sample(keys.rover_fix("demo", rid), m.encode(), now)

    base = 700.0
    old = [f"u{i}" for i in range(10)]
    for rid in old:
        first_fix(rid, base)  # due at once, and left waiting (a stall)
    for rid in ("v0", "v1"):
        first_fix(rid, base + 0.1)
    assert [r.id for r in ev.schedule.due] == [*old, "v0", "v1"]

    def published(now: float) -> list[str]:
        return sorted(r.id for r in ev.rovers.values() if r.pacing.last_pub == now)

    assert ev.publish_due(base + 0.105, limit=4) == 4
    assert published(base + 0.105) == ["u0", "u1", "v0", "v1"]
    assert [r.id for r in ev.schedule.due] == old[2:]
    assert ev.publish_due(base + 0.2, limit=4) == 4  # nothing fresh: the oldest
    assert published(base + 0.2) == ["u2", "u3", "u4", "u5"]
    assert ev.publish_due(base + 0.3) == 4 and not ev.schedule.due  # no limit: every one
