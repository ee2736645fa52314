"""One bad fix must not cost a run: GNSS times far ahead or behind, one rover's failure in
its final or live metrics, and what any peer may send without access control (unknown rover
ids, control floods, huge payloads). The evaluator is driven in-process (no Zenoh), with the
real malformed messages as bytes; tests/test_live_hostile.py sends them over real Zenoh."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import msgpack
import pytest
from test_live import demo, sim_fixes, strip

import evaluator.live_core as live_mod
from evaluator.live import EvaluatorConfig, LiveEvaluator
from evaluator.live_runs import RunTracker
from navtest import keys, schema
from navtest.fixes import FixArray
from navtest.trial import Trial

#: 1024 GPS weeks: what a week-number rollover puts between a fix's time and the true one
ROLLOVER_NS = 1024 * 7 * 86_400 * 1_000_000_000


class _Pub:
    def __init__(self, sent: dict[str, list[bytes]], key: str) -> None:
        self.sent, self.key = sent, key

    def put(self, payload: bytes) -> None:
        self.sent.setdefault(self.key, []).append(payload)


def evaluator(
    trial: Trial, **kw: Any
) -> tuple[LiveEvaluator, list[dict[str, Any]], dict[str, list[bytes]]]:
    """An evaluator without Zenoh: its finals (as `on_final` gets them) and every payload it
    published, by key."""
    ev = LiveEvaluator(EvaluatorConfig(trial=trial, reorder_s=0.3, **kw))
    sent: dict[str, list[bytes]] = {}
    ev._pub = lambda key, reliable=False: _Pub(sent, key)  # type: ignore[method-assign]
    finals: list[dict[str, Any]] = []
    ev.on_final = finals.append
    return ev, finals, sent


def fix_msg(rid: str, fx: FixArray, i: int, **over: Any) -> bytes:
    d = fx.record(i)
    f = dict(rover=rid, seq=int(fx.seq[i]), t_gnss_ns=int(d["t_ns"]),
             t_pub_ns=int(d["t_ns"]) + 20_000_000, lat_deg=d["lat_deg"], lon_deg=d["lon_deg"],
             h_m=d["h_m"], quality=4)  # fmt: skip
    f.update(over)
    return schema.Fix(**f).encode()


Stream = list[tuple[str, bytes]]


def good_streams(trial: Trial, rovers: tuple[str, ...], n: int) -> dict[str, FixArray]:
    # an hour ago: GNSS times the evaluator's clock accepts, whenever the test runs
    t0 = time.time_ns() - 3_600_000_000_000
    return {
        rid: sim_fixes(trial, rid, t0_ns=t0, loops=3.0, speed_mps=1.5).take(slice(0, n))
        for rid in rovers
    }


def drive(ev: LiveEvaluator, msgs: Stream, *, dt_s: float = 0.02) -> None:
    """Each message `dt_s` after the previous (evaluator time), a step between them, then the
    service's own shutdown (finals of the open runs)."""
    now = 1000.0
    for key, payload in msgs:
        ev.on_fix_sample(key, payload, now)
        ev.step(now)
        now += dt_s
    for _ in range(50):  # the reorder window passes
        now += dt_s
        ev.step(now)
    ev._shutdown()


def interleave(streams: dict[str, FixArray], skip: dict[str, set[int]] | None = None) -> Stream:
    out: Stream = []
    n = max(len(fx) for fx in streams.values())
    for i in range(n):
        for rid, fx in streams.items():
            if i < len(fx) and i not in (skip or {}).get(rid, set()):
                out.append((keys.rover_fix("demo", rid), fix_msg(rid, fx, i)))
    return out


def lives(sent: dict[str, list[bytes]], rid: str) -> list[schema.LiveMetrics]:
    return [schema.decode(b, schema.LiveMetrics) for b in sent.get(keys.eval_live("demo", rid), [])]


def last_status(sent: dict[str, list[bytes]], ev: LiveEvaluator) -> schema.EvaluatorStatus:
    b = sent[keys.evaluator_status("demo", ev.cfg.evaluator_id)][-1]
    return schema.decode(b, schema.EvaluatorStatus)


# ------------------------------------------------------------------- GNSS time outliers


@pytest.mark.parametrize(
    ("offset_ns", "reason"),
    [(ROLLOVER_NS, "time_future"), (-ROLLOVER_NS, "time_past"), (400 * 86_400 * 10**9, "time_future")],
)  # fmt: skip
def test_a_fix_dated_years_away_is_left_out_and_later_fixes_still_count(
    offset_ns: int, reason: str
) -> None:
    """Fix 100 of r1 comes with its GNSS time a rollover (or a year) off: it is rejected with
    a counted reason, every later real fix still moves the live metrics on (none is `late`),
    and the finals equal those of the same stream without that fix."""
    trial = demo("whole")
    streams = good_streams(trial, ("r1", "r2"), 300)
    fx = streams["r1"]
    bad_i = 100
    bad = fix_msg("r1", fx, bad_i, t_gnss_ns=int(fx.t_ns[bad_i]) + offset_ns)
    hurt: Stream = []
    for key, payload in interleave(streams):
        if key.endswith("/r1/fix") and payload == fix_msg("r1", fx, bad_i):
            payload = bad  # the receiver sent epoch 100 with a wrong time
        hurt.append((key, payload))
    ev, finals, sent = evaluator(trial)
    drive(ev, hurt)
    ev0, finals0, _sent0 = evaluator(trial)
    drive(ev0, interleave(streams, skip={"r1": {bad_i}}))

    assert ev.rejects == {reason: 1}
    r1 = ev.rovers["r1"]
    assert r1.counts[reason] == 1 and r1.counts["late"] == 0
    assert last_status(sent, ev).rejects == {reason: 1}
    # live metrics after the bad fix went on with the real fixes, to the last one
    lm = [m for m in lives(sent, "r1") if m.state == "running"]
    after = [m for m in lm if m.last_seq is not None and m.last_seq > bad_i]
    assert len(after) >= 10
    assert after[-1].last_fix_t_ns == int(fx.t_ns[-1])
    totals = [m.metrics["fixes"]["total"] for m in after]
    assert totals == sorted(totals) and totals[-1] > totals[0]
    # the finals are those of the undisturbed stream (the arrival counters aside)
    assert len(finals) == len(finals0) == 2
    by0 = {(f["rover"], f["run"]): f for f in finals0}
    for f in finals:
        assert strip(f) == strip(by0[(f["rover"], f["run"])])
    assert finals[0]["live"][reason] + finals[1]["live"][reason] == 1


def test_a_late_fix_within_the_bound_still_joins_its_run() -> None:
    """The bound leaves ordinary late fixes alone: one a few seconds old joins the run."""
    trial = demo("whole")
    streams = good_streams(trial, ("r1",), 120)
    msgs = interleave(streams, skip={"r1": {50}})
    msgs.append((keys.rover_fix("demo", "r1"), fix_msg("r1", streams["r1"], 50)))
    ev, finals, _sent = evaluator(trial)
    drive(ev, msgs)
    assert ev.rejects == {} and ev.rovers["r1"].counts["late"] == 1
    assert finals[0]["fixes"]["total"] == 120


# ------------------------------------------------------------------- one rover's failure


def test_one_rovers_failing_final_costs_no_other_rover_its_final(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    trial = demo("whole")
    streams = good_streams(trial, ("r1", "r2", "r3"), 80)
    real = live_mod.run_item

    def run_item(sl: Any, spec: Any, tr: Trial) -> dict[str, Any]:
        if spec is not None and spec.id == "r2":
            raise ZeroDivisionError("float division by zero")
        return real(sl, spec, tr)

    monkeypatch.setattr(live_mod, "run_item", run_item)
    ev, finals, sent = evaluator(trial)
    with caplog.at_level(logging.ERROR, logger="navtest.evaluator"):
        drive(ev, interleave(streams))
    assert sorted(f["rover"] for f in finals) == ["r1", "r3"]
    published = {schema.decode(b, schema.FinalReport).rover for k, v in sent.items()
                 if "/final/" in k or k.endswith("/final") for b in v}  # fmt: skip
    assert published == {"r1", "r3"}
    assert ev.errors == {"final": 1} and last_status(sent, ev).errors == {"final": 1}
    (rec,) = [r for r in caplog.records if "failed for rover" in r.getMessage()]
    assert "rover r2 run 1" in rec.getMessage() and "ZeroDivisionError" in rec.getMessage()


def test_one_rovers_failing_shutdown_and_live_metrics_cost_the_others_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    trial = demo("whole")
    streams = good_streams(trial, ("r1", "r2", "r3"), 80)
    snap = RunTracker.snapshot

    def snapshot(self: RunTracker) -> dict[str, Any] | None:
        if self.rover_id == "r3":
            raise ValueError("boom in r3's live metrics")
        return snap(self)

    finish = RunTracker.finish

    def finish_r1(self: RunTracker) -> Any:
        if self.rover_id == "r1":
            raise KeyError("boom in r1's shutdown")
        return finish(self)

    monkeypatch.setattr(RunTracker, "snapshot", snapshot)
    monkeypatch.setattr(RunTracker, "finish", finish_r1)
    ev, finals, sent = evaluator(trial)
    drive(ev, interleave(streams))
    assert [f["rover"] for f in finals] == ["r2", "r3"]  # r3's live failed, not its final
    assert ev.errors["shutdown"] == 1 and ev.errors["live"] >= 5
    r2 = [m for m in lives(sent, "r2") if m.state == "running"]
    assert len(r2) >= 5 and r2[-1].last_seq == 79 and "error" not in r2[-1].metrics
    r3 = [m for m in lives(sent, "r3") if m.state == "running"]
    assert r3 and r3[-1].metrics["error"].startswith("ValueError")


# ------------------------------------------------------------------- bounds on any peer


def test_unknown_rover_ids_are_capped() -> None:
    trial = demo("whole")
    ev, _finals, sent = evaluator(trial, max_unknown_rovers=10)
    t = time.time_ns() - 10**12
    for i in range(2000):
        rid = f"x{i}"
        f = schema.Fix(rover=rid, seq=0, t_gnss_ns=t, t_pub_ns=t, lat_deg=41.76, lon_deg=123.42)
        ev.on_fix_sample(keys.rover_fix("demo", rid), f.encode(), 1.0)
        c = schema.Control(rover=rid, action="start", t_pub_ns=t + i).encode()
        ev.on_control_sample(keys.control("demo", rid), c, 1.0 + i)
    unknown = sorted(k for k, r in ev.rovers.items() if r.spec is None)
    assert len(unknown) == 10 and len(ev.rovers) == len(trial.rovers) + 10
    assert ev.rejects == {"unknown_rover_cap": 2 * 1990}
    ev._publish_status()
    st = last_status(sent, ev)
    assert len(st.unknown_rovers) == 10 and st.rejects["unknown_rover_cap"] == 3980


def test_a_control_flood_is_rate_limited_counted_and_barely_logged(
    caplog: pytest.LogCaptureFixture,
) -> None:
    trial = demo("control")
    ev, _finals, _sent = evaluator(trial)
    t = time.time_ns()
    key = keys.control("demo", "r1")
    spacing_s = 2e-5  # 50,000 in one second
    with caplog.at_level(logging.INFO, logger="navtest.evaluator"):
        for i in range(50_000):  # within one second of evaluator time
            action = "start" if i % 2 else "stop"
            c = schema.Control(rover="r1", action=action, t_pub_ns=t + i, sender="x").encode()
            ev.on_control_sample(key, c, 10.0 + i * spacing_s)
        ev.step(11.0)
    r1 = ev.rovers["r1"]
    handled = len(r1.control_ids)
    # the rover's own limit: a burst of 20 (a tenth of the evaluator's 200) and 5/s after;
    # the evaluator's: 200 and 50/s
    assert 20 <= handled <= 20 + 5
    assert ev.rejects == {"control_rate": 50_000 - handled}
    passed = 50_000 - ev.rejects["control_rate"] + r1.counts["controls_rate_limited"]
    assert 200 <= passed <= 200 + 50
    assert len(r1.controls) <= handled and len(r1.control_order) <= 256
    assert len(caplog.records) <= 10
    # a second later the rover's controls pass again
    c = schema.Control(rover="r1", action="start", t_pub_ns=t - 1, sender="run").encode()
    ev.on_control_sample(key, c, 13.0)
    assert len(r1.control_ids) == handled + 1


def test_a_huge_payload_is_rejected_before_it_is_decoded() -> None:
    trial = demo("whole")
    ev, _finals, _sent = evaluator(trial)
    big = msgpack.packb({"type": "fix", "v": 1, "rover": "r1", "pad": b"\0" * (2 << 20)})
    ev.on_fix_sample(keys.rover_fix("demo", "r1"), big, 1.0)
    ev.on_control_sample(keys.control("demo", "r1"), big, 1.0)
    assert ev.rejects == {"payload_too_large": 1, "control_payload_too_large": 1}
    assert ev.rovers["r1"].counts["received"] == 0


def test_values_beyond_the_engine_columns_are_refused_by_the_schema() -> None:
    """A seq or time beyond int64, a satellite count beyond int16: `navtest.schema` refuses
    them (bad_field, a single fix or an item of a backfill batch), saying what it got."""
    trial = demo("whole")
    ev, _finals, _sent = evaluator(trial)
    t = time.time_ns()
    ok = schema.Fix(rover="r1", seq=1, t_gnss_ns=t, t_pub_ns=t, lat_deg=41.7, lon_deg=123.4)
    key = keys.rover_fix("demo", "r1")
    for over in ({"seq": 1 << 63}, {"t_pub_ns": (1 << 64) - 1}, {"sats": 40_000}):
        ev.on_fix_sample(key, msgpack.packb({**ok.to_dict(), **over}), 1.0)
    batch = schema.FixBatch(rover="r1", t_pub_ns=t, fixes=[{**ok.to_dict(), "t_gnss_ns": 1 << 63}])
    ev.on_fix_sample(key, batch.encode(), 1.0)
    assert ev.rejects == {"bad_field": 3, "batch_bad_field": 1}
    assert ev.rovers["r1"].counts["received"] == 0
    with pytest.raises(
        schema.SchemaError, match=r"'sats': got 40000, expected a value in \[0, 32767\]"
    ):
        schema.decode(msgpack.packb({**ok.to_dict(), "sats": 40_000}), schema.Fix)


# ------------------------------------------------------------------- a fix at 0, 0


def zero_fix_scenario() -> dict[str, Any]:
    """One RTK-fixed fix at latitude 0, longitude 0 in the middle of r1's run (r1 and r2 at
    10 Hz for 20 s, in-process): what the service made of it (run in a child process by the
    test below, which bounds its time and reads its peak RSS)."""
    import resource

    trial = demo("whole")
    streams = good_streams(trial, ("r1", "r2"), 200)
    fx = streams["r1"]
    zero = fix_msg("r1", fx, 100, lat_deg=0.0, lon_deg=0.0, h_m=0.0)
    msgs = [
        (k, zero if k.endswith("/r1/fix") and p == fix_msg("r1", fx, 100) else p)
        for k, p in interleave(streams)
    ]
    ev, finals, sent = evaluator(trial)
    drive(ev, msgs, dt_s=0.05)  # 2 messages per 0.1 s: both rovers at 10 Hz
    return {
        "finals": sorted(f["rover"] for f in finals),
        "r2_live_running": len([m for m in lives(sent, "r2") if m.state == "running"]),
        "errors": dict(ev.errors),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def test_a_fix_at_lat_0_lon_0_mid_run_costs_the_live_service_nothing() -> None:
    """The other rovers' live metrics keep their rate, r1's final is published, memory stays
    bounded. In a child process with a time limit: without the engine's outlier handling the
    live metrics of r1 take minutes and gigabytes, and stall every rover."""
    import json
    import subprocess
    import sys

    code = "import json, test_live_badfix as t; print(json.dumps(t.zero_fix_scenario()))"
    here = str(Path(__file__).resolve().parent)
    try:
        out = subprocess.run(
            [sys.executable, "-c", code], cwd=here, capture_output=True, text=True, timeout=40,
            check=True,
        )  # fmt: skip
    except subprocess.TimeoutExpired:
        pytest.fail("one fix at 0, 0 held the evaluator for over 40 s")
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["finals"] == ["r1", "r2"]
    assert got["r2_live_running"] >= 2 * 19  # >= 2 Hz over r2's 20 s of fixes
    assert got["errors"] == {}
    assert got["peak_rss_mib"] < 500
