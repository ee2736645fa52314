"""Journal backfill, with known truth and no network: request parameters (malformed ones
included), the rover's ring and journal fallback across a restart (seq numbers repeat), the
evaluator's gap ranges, and a final revised by backfilled fixes equal to the batch evaluation
of every fix. Real processes: tests/test_backfill_e2e.py."""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_live import demo, sim_fixes, strip, unplugged_evaluator

from evaluator.backfill import BackfillConfig, split_gap
from evaluator.live import EvaluatorConfig, RoverLive
from evaluator.live_runs import evaluate_recording
from navtest import keys, schema
from navtest.backfill_query import MAX_REQUEST_SPAN, BackfillRequest, parse_request
from navtest.errors import ConfigError, SchemaError
from navtest.fixes import FixArray
from navtest.journal import Journal
from navtest.recording import ControlRecord, Recording
from rover_agent.agent import encode_fix
from rover_agent.backfill import (
    BackfillServer,
    FixRing,
    encode_batches,
    journal_files,
    journal_find,
    parse_seq_ranges,
    seq_filter,
)

T0 = 1_780_272_000_000_000_000
LAT = 25_000_000  # publish latency of the synthetic fixes (ns)


def fix_payloads(fx: FixArray, rover: str, seq0: int = 0) -> list[bytes]:
    """The exact payloads a rover would publish for these fixes (seq from seq0)."""
    out = []
    for i in range(len(fx)):
        d = fx.record(i)
        f = schema.Fix(
            rover=rover, seq=seq0 + i, t_gnss_ns=int(d["t_ns"]), t_pub_ns=int(d["t_ns"]) + LAT,
            lat_deg=float(d["lat_deg"]), lon_deg=float(d["lon_deg"]), h_m=float(d["h_m"]),
            quality=4, speed_mps=float(d["speed_mps"]), course_deg=float(d["course_deg"]),
        )  # fmt: skip
        out.append(encode_fix(f))
    return out


def batch_maps(batches: list[bytes]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for b in batches:
        out += schema.decode(b, schema.FixBatch).fixes
    return out


# ------------------------------------------------------------------------- parameters


def test_parse_request_valid_forms() -> None:
    assert parse_request("from=3;to=9") == BackfillRequest(3, 9)
    r = parse_request("to=9;from=3;publish=1;after=100;before=200;future=x")
    assert r == BackfillRequest(3, 9, 100, 200, True)
    assert parse_request(r.parameters()) == r
    assert parse_request("from=0;to=0;publish=0").publish is False
    assert r.admits(3, 150) and not r.admits(3, 100) and not r.admits(3, 200)
    assert not r.admits(10, 150)
    # by GNSS time alone: any seq inside the bracket
    b = parse_request("after=100;before=200;publish=1")
    assert b == BackfillRequest.between(100, 200, True) and b.by_time and not r.by_time
    assert parse_request(b.parameters()) == b and b.parameters() == "after=100;before=200;publish=1"
    assert b.admits(0, 150) and b.admits(10**9, 199) and not b.admits(5, 200)


@pytest.mark.parametrize(
    ("params", "reason"),
    [
        ("", "missing_param"),
        ("to=5", "missing_param"),
        ("from=1", "missing_param"),
        ("from=abc;to=5", "bad_param"),
        ("from=-1;to=5", "bad_param"),
        ("from=1.5;to=5", "bad_param"),
        ("from=;to=5", "bad_param"),
        ("from=1;to=5;from=2", "bad_param"),
        (f"from=0;to={1 << 63}", "bad_param"),
        ("from=1;to=5;publish=yes", "bad_param"),
        ("from=1;to=5;after=x", "bad_param"),
        ("from=\x00\xff;to=5", "bad_param"),
        ("from=9;to=5", "bad_range"),
        (f"from=0;to={MAX_REQUEST_SPAN}", "bad_range"),
        ("from=1;to=5;after=10;before=10", "bad_range"),
        ("after=10", "missing_param"),
        ("before=10", "missing_param"),
        ("from=1;after=10;before=20", "missing_param"),
        ("after=20;before=10", "bad_range"),
        ("after=x;before=10", "bad_param"),
    ],
)
def test_parse_request_rejects_malformed(params: str, reason: str) -> None:
    with pytest.raises(SchemaError) as ei:
        parse_request(params)
    assert ei.value.reason == reason


@settings(max_examples=400, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["from", "to", "after", "before", "publish", "x", ""]),
            st.one_of(st.integers(-5, 2**64).map(str), st.text(max_size=8)),
        ),
        max_size=6,
    ).map(lambda kv: ";".join(f"{k}={v}" for k, v in kv))
    | st.text(max_size=60)
)
def test_parse_request_raises_only_schema_errors(params: str) -> None:
    """Whatever a peer puts in the selector: a request that round-trips, or SchemaError."""
    try:
        r = parse_request(params)
    except SchemaError as e:
        assert e.reason in ("missing_param", "bad_param", "bad_range")
        return
    assert parse_request(r.parameters()) == r
    assert r.by_time or (r.from_seq is not None and r.to_seq is not None)
    assert not r.by_time or (r.after_t_ns is not None and r.before_t_ns is not None)


def test_drop_seq_ranges() -> None:
    assert parse_seq_ranges(["10-20", "5", "1-2,7-9"]) == [(10, 20), (5, 5), (1, 2), (7, 9)]
    pred = seq_filter(parse_seq_ranges(["10-12"]))
    assert pred is not None and [s for s in range(20) if pred(s)] == [10, 11, 12]
    assert seq_filter([]) is None
    for bad in ("a-b", "9-3", "-3", "1-2-3", ""):
        with pytest.raises(ConfigError):
            parse_seq_ranges([bad])


# ------------------------------------------------------------------------- rover side


def test_ring_is_bounded_and_finds_exact_payloads() -> None:
    ring = FixRing(keep=100)
    payloads = [msgpack.packb({"seq": s}) for s in range(250)]
    for s, p in enumerate(payloads):
        ring.append(s, 1000 + s, p)
    assert len(ring) == 100
    got = ring.find(BackfillRequest(140, 160))  # (GNSS ns, seq) -> payload
    assert sorted(got) == [(1000 + s, s) for s in range(150, 161)]  # 140..149 were let go
    assert all(got[(t, s)] == payloads[s] for t, s in got)
    # GNSS times 1000 + seq: the bracket (1152, 1155) holds seqs 153 and 154
    assert sorted(ring.find(BackfillRequest(150, 160, after_t_ns=1152, before_t_ns=1155))) == [
        (1153, 153),
        (1154, 154),
    ]
    # by time alone: every kept fix of the bracket, whatever its seq
    assert sorted(ring.find(BackfillRequest.between(1200, 1204))) == [
        (1000 + s, s) for s in range(201, 204)
    ]
    assert ring.find(BackfillRequest(300, 400)) == {}
    assert FixRing(keep=0).find(BackfillRequest(0, 10)) == {}
    with pytest.raises(ConfigError):
        FixRing(keep=-1)


def test_batches_are_chunked_published_maps() -> None:
    fx = sim_fixes(demo("whole"), "r2", t0_ns=T0, speed_mps=0.5)
    payloads = fix_payloads(fx, "r2")[:1201]
    batches = encode_batches("r2", payloads, max_per=500)
    assert [len(schema.decode(b, schema.FixBatch).fixes) for b in batches] == [500, 500, 201]
    assert batch_maps(batches) == [msgpack.unpackb(p) for p in payloads]
    empty = encode_batches("r2", [])
    assert len(empty) == 1 and schema.decode(empty[0], schema.FixBatch).fixes == []


def _journal_run(root: Path, payloads: list[bytes], stamp_ns: int, key: str) -> Path:
    j = Journal(root, "demo", "r2", flush_interval_s=0.0, fsync=False)
    for p in payloads:
        d = msgpack.unpackb(p)
        j.write(
            key, schema.Fix, p, log_time_ns=stamp_ns, publish_time_ns=stamp_ns, sequence=d["seq"]
        )
    j.close()
    assert j.path is not None
    return j.path


def test_server_ring_then_journal_across_a_restart(tmp_path: Path) -> None:
    """Two process runs of rover r2, each counting seq from 0: the old one only in its
    journal file, the current one in the journal and (its latest 100) in the ring. The GNSS
    bracket picks the right one; without it the newest wins."""
    fx = sim_fixes(demo("whole"), "r2", t0_ns=T0, speed_mps=0.5)
    key = keys.rover_fix("demo", "r2")
    old = fix_payloads(fx.take(slice(0, 300)), "r2")  # first process run: seq 0..299
    new = fix_payloads(fx.take(slice(400, 700)), "r2")  # after the restart: seq 0..299 again
    _journal_run(tmp_path, old, T0, key)
    _journal_run(tmp_path, new, T0 + 60_000_000_000, key)
    jdir = tmp_path / "demo" / "r2"
    assert len(journal_files(jdir)) == 2
    srv = BackfillServer("demo", "r2", keep=100, journal_dir=jdir)
    for p in new:
        d = msgpack.unpackb(p)
        srv.keep(d["seq"], d["t_gnss_ns"], p)
    # recent: all from memory
    a = srv.answer("from=250;to=259")
    assert a.error is None and a.fixes == 10
    assert batch_maps(a.batches) == [msgpack.unpackb(p) for p in new[250:260]]
    assert srv.counts["fixes_from_ring"] == 10 and srv.counts["fixes_from_journal"] == 0
    # older than the ring: from the journal of this process run (the newest file)
    a = srv.answer("from=10;to=19")
    assert batch_maps(a.batches) == [msgpack.unpackb(p) for p in new[10:20]]
    assert srv.counts["fixes_from_journal"] == 10
    # the same seqs inside the old run's GNSS span: the old process run's fixes
    t_a = msgpack.unpackb(old[9])["t_gnss_ns"]
    t_b = msgpack.unpackb(old[20])["t_gnss_ns"]
    a = srv.answer(f"from=10;to=19;after={t_a};before={t_b};publish=1")
    assert a.request is not None and a.request.publish
    assert batch_maps(a.batches) == [msgpack.unpackb(p) for p in old[10:20]]
    # nothing in that span: an empty answer, not someone else's fixes
    a = srv.answer(f"from=280;to=289;after={t_a};before={t_b}")
    assert a.fixes == 0 and batch_maps(a.batches) == []
    # bad parameters: an error naming the reason, counted; the server goes on
    a = srv.answer("from=x;to=3")
    assert a.request is None and a.error is not None and a.error.startswith("bad_param:")
    assert srv.counts["error_bad_param"] == 1
    assert srv.answer("from=0;to=0").fixes == 1


def test_a_request_by_time_gets_every_process_run_in_the_span(tmp_path: Path) -> None:
    """A span across a restart of the rover (seqs 0..299, then 0..299 again): asked for by
    time, the answer holds both process runs' fixes in it, in GNSS-time order, from the
    journal of the old one and the ring of the new one; a span wider than the answer's limit
    gets its earliest fixes, counted."""
    fx = sim_fixes(demo("whole"), "r2", t0_ns=T0, speed_mps=0.5)
    key = keys.rover_fix("demo", "r2")
    old = fix_payloads(fx.take(slice(0, 300)), "r2")
    new = fix_payloads(fx.take(slice(300, 600)), "r2")
    _journal_run(tmp_path, old, T0, key)
    _journal_run(tmp_path, new, T0 + 60_000_000_000, key)
    srv = BackfillServer("demo", "r2", keep=100, journal_dir=tmp_path / "demo" / "r2")
    for p in new:
        d = msgpack.unpackb(p)
        srv.keep(d["seq"], d["t_gnss_ns"], p)
    t = fx.t_ns
    a = srv.answer(f"after={t[249]};before={t[560]}")
    assert a.error is None and a.request is not None and a.request.by_time
    assert batch_maps(a.batches) == [msgpack.unpackb(p) for p in old[250:] + new[:260]]
    # the new run's last 100 from memory, the rest from both journals
    assert srv.counts["fixes_from_ring"] == 60 and srv.counts["fixes_from_journal"] == 250
    # within what the ring holds: the journal is not read
    a = srv.answer(f"after={t[560]};before={t[590]}")
    assert batch_maps(a.batches) == [msgpack.unpackb(p) for p in new[261:290]]
    assert srv.counts["fixes_from_journal"] == 250 and srv.counts["fixes_from_ring"] == 89
    # the old run's span: the files newest first, and none older than the one starting
    # before the span (an unreadable file older than both is never opened)
    (tmp_path / "demo" / "r2" / "0000-junk.mcap").write_bytes(b"not an mcap file")
    a = srv.answer(f"after={t[100]};before={t[110]}")
    assert batch_maps(a.batches) == [msgpack.unpackb(p) for p in old[101:110]]
    assert "journal_unreadable" not in srv.counts
    # a bracket with nothing in it: one empty batch (every file read, the junk counted)
    a = srv.answer(f"after={T0 - 10**9};before={T0 - 1}")
    assert a.fixes == 0 and batch_maps(a.batches) == []
    assert srv.counts["journal_unreadable"] == 1
    srv2 = BackfillServer("demo", "r2", keep=1000, max_answer=100)
    for i, p in enumerate(old):
        srv2.keep(i, int(t[i]), p)
    a = srv2.answer(f"after={t[0] - 1};before={t[299] + 1}")
    assert batch_maps(a.batches) == [msgpack.unpackb(p) for p in old[:100]]
    assert srv2.counts["answers_cut"] == 1


def test_journal_cut_short_still_answers(tmp_path: Path) -> None:
    fx = sim_fixes(demo("whole"), "r2", t0_ns=T0, speed_mps=0.5)
    key = keys.rover_fix("demo", "r2")
    payloads = fix_payloads(fx.take(slice(0, 400)), "r2")
    j = Journal(tmp_path, "demo", "r2", chunk_size=4096, flush_interval_s=1e9, fsync=False)
    for p in payloads:
        d = msgpack.unpackb(p)
        j.write(key, schema.Fix, p, log_time_ns=T0, publish_time_ns=T0, sequence=d["seq"])
    j.close()
    assert j.path is not None
    data = j.path.read_bytes()
    j.path.write_bytes(data[: len(data) * 2 // 3])  # a crash: the end is gone
    found, errors = journal_find([j.path], key, BackfillRequest(0, 399), set(range(400)))
    assert 50 < len(found) < 400 and errors.get("journal_truncated") == 1
    seqs = sorted(s for _t, s in found)
    assert seqs == list(range(len(found)))  # every complete chunk, in order
    assert all(found[k] == payloads[k[1]] for k in found)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    found2, errors2 = journal_find(
        [tmp_path / "junk.mcap", j.path], key, BackfillRequest(0, 9), set(range(10))
    )
    assert sorted(s for _t, s in found2) == list(range(10)) and errors2


# ------------------------------------------------------------------------- evaluator gaps


def test_split_gap_pieces_and_parameters() -> None:
    gs = split_gap(9, 1000, 25, 2000, 5.0, max_request=6)
    assert [(g.lo, g.hi) for g in gs] == [(10, 15), (16, 21), (22, 24)]
    assert all((g.after_t_ns, g.before_t_ns, g.due) == (1000, 2000, 5.0) for g in gs)
    g = gs[0]
    g.got |= {10, 11, 15}
    assert g.parameters() == "from=12;to=14;after=1000;before=2000;publish=1"
    assert parse_request(g.parameters()) == BackfillRequest(12, 14, 1000, 2000, True)
    assert g.covers(12, 1500) and not g.covers(12, 2000) and not g.covers(16, 1500)


def _fixes(fx: FixArray, seqs: np.ndarray[Any, Any]) -> list[schema.Fix]:
    out = []
    for i, s in enumerate(seqs.tolist()):
        d = fx.record(i)
        f = schema.Fix(rover="r2", seq=int(s), t_gnss_ns=int(d["t_ns"]), t_pub_ns=int(d["t_ns"]) + LAT,
                       lat_deg=float(d["lat_deg"]), lon_deg=float(d["lon_deg"]), quality=4)  # fmt: skip
        out.append(f)
    return out


def test_gaps_after_reorder_window_and_restart_is_no_gap() -> None:
    trial = demo("whole")
    fx = sim_fixes(trial, "r2", t0_ns=T0).take(slice(0, 120))
    # seqs: 0..39, (40..44 lost), 45..59, then the rover restarts: 0..59 again
    seqs = np.r_[np.arange(40), np.arange(45, 60), np.arange(60)]
    fixes = _fixes(fx, seqs)
    r = RoverLive("r2", trial.rover("r2"), trial, True, reorder_s=0.5)
    r.backfill.cfg = BackfillConfig(after_s=1.0)
    wall = time.time_ns()
    now = 0.0
    for f in fixes:
        now += 0.1
        r.order.arrive(f, now, wall)
        r.order.release(now, 0.5)
    r.order.release(now + 1.0, 0.5)
    assert [(g.lo, g.hi) for g in r.backfill.gaps] == [(40, 44)]
    g = r.backfill.gaps[0]
    t39, t45 = fixes[39].t_gnss_ns, fixes[40].t_gnss_ns
    assert (g.after_t_ns, g.before_t_ns) == (t39, t45)
    assert r.counts["seq_gaps"] == 1  # the restart (seq back to 0) is not a gap
    # the missing fixes arrive (late, GNSS times inside the bracket): the gap closes
    missing = [
        dataclasses.replace(fixes[39], seq=s, t_gnss_ns=t39 + (s - 39) * (t45 - t39) // 6)
        for s in range(40, 45)
    ]
    g.requested = True  # as if asked for (the manager sets it when it sends the request)
    r.order.arrive(missing[0], now, wall)
    assert r.backfill.gaps == [g] and g.got == {40}
    for f in [*missing, *missing]:
        r.order.arrive(f, now, wall)
    assert r.backfill.gaps == [] and r.counts["backfill_fixes"] == 5
    assert r.counts["backfill_closed"] == 1


# ------------------------------------------------------------------------- revision


def test_revised_final_equals_batch_evaluation(caplog: pytest.LogCaptureFixture) -> None:
    """Control mode, no network: fixes 180-199 lost just before the stop control (the final
    goes out with the gap), backfilled from the rover's ring by the real BackfillServer
    answer: revision 1 equals the batch evaluation of every fix. Seq 100 is lost for good:
    requested, retried with back-off, abandoned; when it turns up after the revision window it
    is counted, not evaluated."""
    caplog.set_level(logging.INFO, logger="navtest.evaluator")
    trial = demo("control")
    fx = sim_fixes(trial, "r2", t0_ns=T0, speed_mps=1.0, noise_m=0.02).take(slice(0, 300))
    n = len(fx)
    payloads = fix_payloads(fx, "r2")
    lost_for_good = {100}
    withheld = set(range(180, 200)) | lost_for_good
    srv = BackfillServer("demo", "r2", keep=10_000)
    for s, p in enumerate(payloads):
        if s not in lost_for_good:
            srv.keep(s, int(fx.t_ns[s]), p)
    asked: list[str] = []

    def requester(selector: str, on_reply: Any, on_done: Any) -> bool:
        key, _, params = selector.partition("?")
        assert key == keys.rover_journal("demo", "r2")
        asked.append(params)
        a = srv.answer(params)
        for b in a.batches:
            on_reply(b, None)
        on_done()
        return True

    cfg = BackfillConfig(after_s=1.0, tries=3, backoff_s=0.5, revise_window_s=60.0)
    ev, finals = unplugged_evaluator(EvaluatorConfig(trial=trial, reorder_s=0.5, backfill=cfg))
    ev._backfill.requester = requester
    t_pub = fx.t_ns + LAT
    c_start = schema.Control(rover="r2", action="start", t_pub_ns=int(t_pub[10]) + 1, sender="t")
    c_stop = schema.Control(rover="r2", action="stop", t_pub_ns=int(t_pub[205]) + 1, sender="t")
    base = 1000.0

    def mono(t_ns: int) -> float:
        return base + (t_ns - T0) / 1e9

    step_t = mono(int(t_pub[0]))
    fix_key = keys.rover_fix("demo", "r2")
    ckey = keys.control("demo", "r2")
    for i in range(n):
        arr = mono(int(t_pub[i]))
        while step_t < arr:
            ev.step(step_t)
            step_t += 0.01
        if i not in withheld:
            ev.on_fix_sample(fix_key, payloads[i], arr)
        if i == 10:
            ev.on_control_sample(ckey, c_start.encode(), arr)
        if i == 205:
            ev.on_control_sample(ckey, c_stop.encode(), arr)
    for _ in range(300):  # 3 s more of the loop: requests, revision
        ev.step(step_t)
        step_t += 0.01
    r = ev.rovers["r2"]
    assert [f["live"]["revision"] for f in finals] == [0, 1], [f["sequence"] for f in finals]
    first, revised = finals
    assert first["sequence"]["gaps"] == [[100, 100], [180, 199]]
    assert revised["sequence"]["gaps"] == [[100, 100]]
    assert revised["fixes"]["total"] == first["fixes"]["total"] + 20
    assert revised["live"]["backfill_fixes"] == 20 and revised["live"]["revisions"] == 1
    assert revised["live"]["late_into_final"] == 20
    # the query cache serves the revision, by number and as the latest final
    for k in (keys.eval_final_run("demo", "r2", 1), keys.eval_final("demo", "r2")):
        fr = schema.decode(ev._cache[k], schema.FinalReport)
        assert fr.revision == 1 and fr.report == revised
    # the revised final equals the batch evaluation of every fix that reached the evaluator
    rec = Recording()
    keep = np.array([s not in lost_for_good for s in range(n)])
    rec.fixes["r2"] = fx.take(keep)
    rec.fix_t_pub_ns["r2"] = t_pub[keep]
    rec.controls = [
        ControlRecord("r2", c.action, c.t_pub_ns, c.t_pub_ns, c.sender) for c in (c_start, c_stop)
    ]
    offline = evaluate_recording(rec, trial)["runs"]
    assert len(offline) == 1 and strip(revised) == offline[0]
    assert strip(first) != offline[0]
    # seq 100: asked 3 times (back-off), then given up
    assert sum(p.startswith("from=100;to=100;") for p in asked) == 3
    assert r.counts["backfill_failed"] == 1 and r.counts["backfill_requested"] == 4
    assert r.backfill.gaps == []
    st = ev._backfill.status()
    assert st["backfill_fixes"] == 20 and st["revisions"] == 1 and st["gaps_open"] == 0
    assert any("revised (revision 1)" in m for m in caplog.messages)
    assert any("abandoned after 3 requests" in m for m in caplog.messages)
    # after the revision window, the missing fix turns up: counted, the final stays
    for _ in range(5):
        ev.step(step_t + 61.0)
        step_t += 0.06
    ev.on_fix_sample(fix_key, payloads[100], step_t + 61.0)
    ev.step(step_t + 62.0)
    assert r.counts["late_after_final"] == 1 and len(finals) == 2
    # a late fix already in the run (a second copy of a backfilled one) changes nothing
    ev.on_fix_sample(fix_key, payloads[185], step_t + 62.0)
    assert r.counts["duplicates"] >= 1 and len(finals) == 2


def test_status_schema_carries_backfill_and_revision() -> None:
    st = schema.EvaluatorStatus(evaluator="e", t_pub_ns=1, backfill={"backfill_requested": 2})
    assert schema.decode(st.encode(), schema.EvaluatorStatus).backfill == {"backfill_requested": 2}
    fr = schema.FinalReport(rover="r1", run=1, t_pub_ns=1, revision=2)
    assert schema.decode(fr.encode(), schema.FinalReport).revision == 2
    # an older evaluator's final (no revision field) still decodes, as revision 0
    d = msgpack.unpackb(fr.encode())
    del d["revision"]
    assert schema.from_dict(d, schema.FinalReport).revision == 0
    d["revision"] = -1
    with pytest.raises(SchemaError):
        schema.from_dict(d, schema.FinalReport)


def test_a_stopping_evaluator_waits_for_the_fixes_being_sent() -> None:
    """A gap asked of the rover's journal (after a crash: a resumed run's whole history) is
    still being answered when the evaluator stops: it waits for the answer (bounded by
    `shutdown_wait_s`), so the final holds those fixes instead of a gap."""
    import threading

    trial = demo("control")
    fx = sim_fixes(trial, "r2", t0_ns=T0, speed_mps=1.0, noise_m=0.02).take(slice(0, 300))
    payloads = fix_payloads(fx, "r2")
    withheld = set(range(150, 200))
    srv = BackfillServer("demo", "r2", keep=10_000)
    for s, p in enumerate(payloads):
        srv.keep(s, int(fx.t_ns[s]), p)
    asked: list[str] = []

    def requester(selector: str, on_reply: Any, on_done: Any) -> bool:
        params = selector.partition("?")[2]
        asked.append(params)

        def answer() -> None:  # the rover's journal takes its time (a loaded machine)
            time.sleep(0.5)
            for b in srv.answer(params).batches:
                on_reply(b, None)
            on_done()

        threading.Thread(target=answer, daemon=True).start()
        return True

    cfg = BackfillConfig(after_s=1.0, revise_window_s=60.0, shutdown_wait_s=10.0)
    ev, finals = unplugged_evaluator(EvaluatorConfig(trial=trial, reorder_s=0.5, backfill=cfg))
    ev._backfill.requester = requester
    t_pub = fx.t_ns + LAT
    c_start = schema.Control(rover="r2", action="start", t_pub_ns=int(t_pub[10]) + 1, sender="t")
    base = 1000.0
    step_t = base
    for i in range(len(payloads)):
        arr = base + (int(t_pub[i]) - T0) / 1e9
        while step_t < arr:
            ev.step(step_t)
            step_t += 0.01
        if i not in withheld:
            ev.on_fix_sample(keys.rover_fix("demo", "r2"), payloads[i], arr)
        if i == 10:
            ev.on_control_sample(keys.control("demo", "r2"), c_start.encode(), arr)
    for _ in range(200):  # 2 s more of the loop: the gap is asked for
        ev.step(step_t)
        step_t += 0.01
    assert asked and not finals
    ev._shutdown()
    assert len(finals) == 1
    assert finals[0]["sequence"]["gaps"] == []
    assert finals[0]["live"]["backfill_fixes"] == len(withheld)
