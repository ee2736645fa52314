"""The recorder fetches what it missed from the rovers' journals (issue 21): seq gaps it sees
and, started again after a crash, the span since the last fix of its earlier files. In-process
with the rover's own backfill server answering (no network), then with real processes on
loopback: router, a simulated rover with a journal, a recorder killed with `kill -9` and
started again with the same command line; at the end every journaled fix is in the union of
the recording files. Zenoh ports: free ones of 127.0.0.1."""

from __future__ import annotations

import os
import re
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
from test_base import Procs, procs
from test_reconnect import Router, _client_args, free_port

from evaluator.backfill import BackfillConfig
from evaluator.recorder import Recorder, RecorderConfig, RecordGaps, recorder_backfill
from navtest import keys, schema
from navtest.proc import wait_until
from navtest.recording import Recording, iter_messages, read_recording
from navtest.zconf import ZenohOptions
from rover_agent.backfill import BackfillServer

__all__ = ["procs"]  # the fixture, imported from test_base

T0 = 1_780_272_000_000_000_000
STEP = 100_000_000  # 10 Hz


def fix(seq: int, rover: str = "r1", t0: int = T0) -> schema.Fix:
    t = t0 + seq * STEP
    return schema.Fix(rover=rover, seq=seq, t_gnss_ns=t, t_pub_ns=t + 20_000_000,
                      lat_deg=41.76 + seq * 1e-6, lon_deg=123.42, quality=4)  # fmt: skip


class Rig:
    """RecordGaps with the rover's BackfillServer answering in-process (replies queued until
    `serve()`), and what it writes."""

    def __init__(self, cfg: BackfillConfig | None = None) -> None:
        self.server = BackfillServer("t", "r1", keep=10_000)
        self.written: list[dict[str, Any]] = []
        self.selectors: list[str] = []
        self.pending: list[tuple[str, Callable[..., None], Callable[[], None]]] = []
        cfg = cfg or recorder_backfill()
        cfg.after_s = cfg.backoff_s = 0.0
        self.gaps = RecordGaps("t", cfg, self.write, self.request, reorder_s=0.2)

    def write(self, key: str, payload: bytes, d: dict[str, Any], log_time_ns: int) -> None:
        assert key == keys.rover_fix("t", "r1") and msgpack.unpackb(payload) == d
        self.written.append(d)

    def request(self, selector: str, on_reply: Any, on_done: Any) -> bool:
        self.selectors.append(selector)
        self.pending.append((selector.split("?", 1)[1], on_reply, on_done))
        return True

    def serve(self) -> None:
        for params, on_reply, on_done in self.pending:
            a = self.server.answer(params)
            for b in a.batches:
                on_reply(b, None)
            on_done()
        self.pending.clear()

    def live(self, f: schema.Fix, now: float, *, deliver: bool = True) -> None:
        """The rover makes fix f (kept for backfill); the recorder receives it if `deliver`."""
        p = f.encode()
        self.server.keep(f.seq, f.t_gnss_ns, p)
        if deliver:
            self.gaps.on_sample(keys.rover_fix("t", "r1"), msgpack.unpackb(p), "fix", now)


def test_a_seq_gap_is_asked_of_the_journal_and_written_as_fixes() -> None:
    rig = Rig()
    for s in range(30):
        rig.live(fix(s), s * 0.1, deliver=not 10 <= s < 20)
    now = 3.0
    for _ in range(3):
        rig.gaps.tick(now)
        rig.serve()
        now += 0.1
    rig.gaps.tick(now)
    assert rig.selectors == [
        f"navtest/t/rover/r1/journal?from=10;to=19;after={T0 + 9 * STEP};before={T0 + 20 * STEP}"
    ]  # no publish=1: the recorder writes the replies itself
    assert [d["seq"] for d in rig.written] == list(range(10, 20))
    st = rig.gaps.status()["r1"]
    assert st["seq_gaps"] == 1 and st["gap_fixes"] == 10 and st["backfill_requested"] == 1
    assert st["backfill_fixes"] == st["backfill_written"] == 10
    assert st["backfill_closed"] == 1 and st["backfill_failed"] == st["backfill_missing"] == 0


def test_what_the_journal_lacks_is_asked_a_few_times_then_counted_missing() -> None:
    rig = Rig()
    for s in range(30):
        f = fix(s)
        if 10 <= s < 15:  # never journaled either (a rover killed before its flush)
            continue
        rig.live(f, s * 0.1, deliver=not 10 <= s < 20)
    now = 3.0
    for _ in range(40):
        rig.gaps.tick(now)
        rig.serve()
        now += 0.1
    st = rig.gaps.status()["r1"]
    assert st["backfill_requested"] == recorder_backfill().tries == 8 and st["backfill_failed"] == 1
    assert st["backfill_written"] == 5 and st["backfill_missing"] == 5
    assert sorted(d["seq"] for d in rig.written) == list(range(15, 20))


def test_resume_asks_from_the_last_recorded_fix_and_inner_gaps() -> None:
    """A restarted recorder: the earlier files hold seq 0-49 less 20-24; it receives from 70
    on. It asks for 20-24 (a seq gap) and for every fix between 49 and 70 by GNSS time."""
    rig = Rig()
    for s in range(70):
        rig.server.keep(s, fix(s).t_gnss_ns, fix(s).encode())
    rec = Recording()
    ff = [fix(s) for s in range(50) if not 20 <= s < 25]
    from evaluator.ordering import fix_columns

    fx, tp = fix_columns(ff)
    rec.fixes["r1"], rec.fix_t_pub_ns["r1"] = fx, tp
    rig.gaps.resume({"r1": (fx, tp)}, 0.0)
    for s in range(70, 80):
        rig.live(fix(s), 0.1 * (s - 70))
    now = 2.0
    for _ in range(10):
        rig.gaps.tick(now)
        rig.serve()
        now += 0.1
    assert sorted(d["seq"] for d in rig.written) == [*range(20, 25), *range(50, 70)]
    st = rig.gaps.status()["r1"]
    assert st["seq_gaps"] == 1 and st["gap_fixes"] == 5 and st["backfill_missing"] == 0
    assert st["restart_spans"] == 1 and not rig.gaps.rovers["r1"].backfill.gaps
    by_time = f"journal?after={fix(49).t_gnss_ns};before={fix(70).t_gnss_ns}"
    assert any(x.endswith(by_time) for x in rig.selectors), rig.selectors


def test_a_rover_restarted_while_the_recorder_was_down_is_asked_for_by_time() -> None:
    """The earlier files hold seq 0-49 of the rover's process run A (which went on to 99);
    the rover restarted (run B, seq 0 again) and the restarted recorder first hears B's seq
    60: B's seqs 0-59 repeat A's, so only a request by time gets A's 50-99 and B's 0-59."""
    rig = Rig()
    t_b = T0 + 105 * STEP
    run_a = [fix(s) for s in range(100)]
    run_b = [fix(s, t0=t_b) for s in range(80)]
    for f in run_a + run_b:
        rig.server.keep(f.seq, f.t_gnss_ns, f.encode())
    from evaluator.ordering import fix_columns

    fx, tp = fix_columns(run_a[:50])
    rig.gaps.resume({"r1": (fx, tp)}, 0.0)
    for i, f in enumerate(run_b[60:]):
        rig.gaps.on_sample(keys.rover_fix("t", "r1"), f.to_dict(), "fix", 0.1 * i)
    now = 3.0
    for _ in range(10):
        rig.gaps.tick(now)
        rig.serve()
        now += 0.1
    got = sorted((d["seq"], d["t_gnss_ns"]) for d in rig.written)
    assert got == sorted((f.seq, f.t_gnss_ns) for f in run_a[50:] + run_b[:60])
    st = rig.gaps.status()["r1"]
    assert st["backfill_written"] == 110 and st["backfill_missing"] == 0


def test_a_rover_first_heard_after_its_start_is_asked_from_seq_0() -> None:
    rig = Rig()
    for s in range(20):
        rig.live(fix(s), s * 0.1, deliver=s >= 5)
    now = 3.0
    for _ in range(3):
        rig.gaps.tick(now)
        rig.serve()
        now += 0.1
    assert rig.selectors == [
        f"navtest/t/rover/r1/journal?from=0;to=4;after=0;before={T0 + 5 * STEP}"
    ]
    assert [d["seq"] for d in rig.written] == list(range(5))


def test_across_a_rover_restart_the_tail_and_the_head_are_asked_for() -> None:
    """Run A (seq 0-29) reached the recorder up to seq 19; run B (seq 0 again, 5 s later)
    from seq 3: A's 20-29 (how many: not known to the recorder) and B's 0-2 are asked for."""
    rig = Rig()
    t_b = T0 + 35 * STEP
    for s in range(30):
        rig.live(fix(s), s * 0.1, deliver=s < 20)
    for s in range(10):
        rig.live(fix(s, t0=t_b), 3.5 + s * 0.1, deliver=s >= 3)
    now = 5.0
    for _ in range(5):
        rig.gaps.tick(now)
        rig.serve()
        now += 0.1
    got = sorted((d["t_gnss_ns"] - T0) // STEP for d in rig.written)
    assert got == [*range(20, 30), 35, 36, 37], rig.selectors
    st = rig.gaps.status()["r1"]
    assert st["seq_restarts"] == 1 and st["restart_spans"] == 1
    assert st["backfill_failed"] == 0 and not rig.gaps.rovers["r1"].backfill.gaps
    # the tail's span: seqs from 20, bracketed by A's last fix received and B's first
    assert any("from=20;to=" in x and f"before={t_b + 3 * STEP}" in x for x in rig.selectors)


def test_a_reply_fix_already_recorded_is_not_written_again() -> None:
    rig = Rig()
    for s in range(30):
        rig.live(fix(s), s * 0.1, deliver=not 10 <= s < 20)
    # the evaluator's backfill (publish=1) republished some of them on the fix key first
    batch = schema.FixBatch(rover="r1", t_pub_ns=1, fixes=[fix(s).to_dict() for s in range(10, 15)])
    rig.gaps.on_sample(keys.rover_fix("t", "r1"), msgpack.unpackb(batch.encode()), "fix_batch", 2.9)
    now = 3.0
    for _ in range(3):
        rig.gaps.tick(now)
        rig.serve()
        now += 0.1
    assert "from=15;to=19" in rig.selectors[0]
    assert sorted(d["seq"] for d in rig.written) == list(range(15, 20))


def test_bad_replies_and_other_rovers_are_counted_not_written() -> None:
    rig = Rig()
    for s in range(3):
        rig.live(fix(s), s * 0.1)
    rig.gaps.backfill_reply("r1", b"\xc1garbage", 1.0)
    other = schema.FixBatch(rover="r1", t_pub_ns=1, fixes=[fix(5, rover="r2").to_dict()])
    rig.gaps.backfill_reply("r1", other.encode(), 1.0)
    rig.gaps.backfill_reply("nobody", other.encode(), 1.0)
    assert rig.written == [] and rig.gaps.rovers["r1"].counts["backfill_rejected"] == 2
    # ids from the network: only so many rovers are followed
    small = RecordGaps("t", recorder_backfill(), rig.write, max_rovers=1)
    small.on_sample(keys.rover_fix("t", "a"), fix(0, "a").to_dict(), "fix", 0.0)
    small.on_sample(keys.rover_fix("t", "b"), fix(0, "b").to_dict(), "fix", 0.0)
    assert list(small.rovers) == ["a"] and small.untracked["rover_not_followed"] == 1


def test_requests_are_rate_limited_over_every_rover() -> None:
    sent: list[str] = []
    cfg = recorder_backfill()
    cfg.rate_hz, cfg.after_s = 2.0, 0.0
    gaps = RecordGaps("t", cfg, lambda *_a: None, lambda sel, _r, _d: sent.append(sel) or True)
    for k in range(10):
        rid = f"r{k}"
        for s in (0, 1, 5):  # 2-4 missing
            gaps.on_sample(keys.rover_fix("t", rid), fix(s, rid).to_dict(), "fix", 0.0)
    now = 2.0
    while now < 3.0:
        gaps.tick(now)
        now += 0.05
    assert 2 <= len(sent) <= 4  # a burst of 2, then 2 a second
    assert len({x.split("/")[3] for x in sent}) == len(sent)  # different rovers


def test_earlier_files_are_the_chain_of_this_output_name(tmp_path: Path) -> None:
    out = tmp_path / "day.mcap"
    for name in ("day.mcap", "day.1.mcap", "day.3.mcap", "other.mcap", "day-000.mcap"):
        (tmp_path / name).write_bytes(b"x")
    rec = Recorder(RecorderConfig(trial="t", output=out, zenoh=ZenohOptions()))
    assert rec.earlier_files() == [out, tmp_path / "day.1.mcap"]
    rot = Recorder(RecorderConfig(trial="t", output=out, zenoh=ZenohOptions(), rotate_s=60.0))
    (tmp_path / "day-001.mcap").write_bytes(b"x")
    (tmp_path / "day-x.mcap").write_bytes(b"x")
    assert rot.earlier_files() == [tmp_path / "day-000.mcap", tmp_path / "day-001.mcap"]


def test_a_restart_reads_only_the_last_hour_of_the_earlier_files(tmp_path: Path) -> None:
    """An earlier recording of 3 hours (1 Hz, a chunk a minute, cut short by a crash) with a
    gap in its first hour and one in its last: the restarted recorder passes the first two
    hours' chunks over unread (from their headers), asks for the last hour's gap and for
    the span after the last fix, not for the old gap (its process asked for that)."""
    from navtest.recording import RecordingWriter, last_log_time_ns

    out = tmp_path / "day.mcap"
    w = RecordingWriter(out)
    key = keys.rover_fix("t", "r1")
    step = 1_000_000_000
    for s in range(3 * 3600):
        if s in (600, 601, 10_000, 10_001):
            continue  # the two gaps
        f = fix(s, t0=T0 - 0).to_dict()
        f["t_gnss_ns"] = T0 + s * step
        w.write(key, msgpack.packb(f), msg_type="fix", log_time_ns=T0 + s * step)
        if s % 60 == 59:
            w.flush()
    w.flush()
    w._file.close()  # a crash: no summary, no footer
    assert last_log_time_ns([out]) == T0 + (3 * 3600 - 1) * step
    rec = read_recording([out], since_log_ns=T0 + 7200 * step)
    assert rec.chunks_skipped >= 119 and len(rec.fixes["r1"]) <= 3600 + 60
    assert int(rec.fixes["r1"].t_ns[-1]) == T0 + (3 * 3600 - 1) * step

    asked: list[str] = []

    def requester(selector: str, _on_reply: Any, _on_done: Any) -> bool:
        asked.append(selector.split("?", 1)[1])
        return True

    cfg = RecorderConfig(trial="t", output=out, zenoh=ZenohOptions(), resume_window_s=3600.0)
    r = Recorder(cfg)
    assert r.gaps is not None
    r.gaps.manager.requester = requester
    r.resume(0.0)
    assert r.gaps.rovers["r1"].counts["seq_gaps"] == 1  # the last hour's, not the first's
    late = fix(3 * 3600 + 20)
    r.gaps.on_sample(key, {**late.to_dict(), "t_gnss_ns": T0 + (3 * 3600 + 20) * step}, "fix", 1.0)
    for k in range(30):
        r.gaps.tick(2.0 + k)
    assert any("from=10000;to=10001" in a for a in asked), asked
    assert not any("from=600;" in a for a in asked), asked
    t_end = T0 + (3 * 3600 - 1) * step
    assert any(a.startswith(f"after={t_end};") for a in asked), asked


# ----------------------------------------------------------------------------- processes

TRIAL = """
name = "rb"
origin = { lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }
[[rover]]
id = "r1"
path = { kind = "circle", center_m = [0.0, 0.0], radius_m = 10.0 }
sim = { speed_mps = 1.5, rate_hz = 10.0, tracking_error_m = 0.05 }
"""


def fix_times(paths: list[Path], topic: str) -> set[int]:
    """GNSS times (ns) of the fixes (single or batched) on `topic` in these files."""
    out: set[int] = set()
    for p in paths:
        if not p.exists():
            continue
        for m in iter_messages(p, Recording()):
            if m.topic == topic:
                d = msgpack.unpackb(m.data)
                out |= {int(f["t_gnss_ns"]) for f in d.get("fixes", [d])}
    return out


def test_a_recorder_killed_and_restarted_gets_the_gap_from_the_journal(
    procs: Procs, tmp_path: Path
) -> None:
    port = free_port()
    (tmp_path / "rb.toml").write_text(TRIAL)
    router = Router(port, tmp_path)
    router.start()
    zc = _client_args(port)
    out = tmp_path / "rec.mcap"
    rec_args = ("record", "--trial", "rb", "-o", str(out), "--flush-s", "0.3", *zc)
    jdir = tmp_path / "journal"
    try:
        rec = procs.start("rec0", *rec_args)
        rover = procs.start("r1", "rover", "--sim", "--id", "r1", "--trial",
                            str(tmp_path / "rb.toml"), "--journal", str(jdir), *zc)  # fmt: skip
        topic = keys.rover_fix("rb", "r1")
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end and len(fix_times([out], topic)) < 30:
            time.sleep(0.5)
        assert len(fix_times([out], topic)) >= 30, procs.log("rec0")[-2000:]
        os.kill(rec.pid, signal.SIGKILL)
        rec.wait(10)
        time.sleep(4.0)  # ~40 fixes the recorder never sees
        procs.start("rec1", *rec_args)  # the same command line
        files = [out, tmp_path / "rec.1.mcap"]
        down = fix_times(sorted(jdir.rglob("*.mcap")), topic)
        # the restarted recorder gets what it missed (the rover's journal answers)
        assert wait_until(lambda: down <= fix_times(files, topic), 30), procs.log("rec1")[-3000:]
        assert procs.stop(rover, 20) == 0
        time.sleep(1.5)  # the rover's last fixes
    finally:
        procs.stop_all()
        router.stop()
    assert files[1].exists() and not (tmp_path / "rec.2.mcap").exists()
    assert read_recording(files[0]).truncated  # the crashed one, kept
    journaled = fix_times(sorted(jdir.rglob("*.mcap")), topic)
    recorded = fix_times(files, topic)
    assert len(journaled) >= 70  # (30 before the kill, ~40 while it was down)
    lost = journaled - recorded
    assert not lost, f"{len(lost)} of {len(journaled)} journaled fixes not recorded"
    log = procs.log("rec1")
    assert "following on from" in log, log[-2000:]
    m = re.search(r"backfill totals r1: (\d+) gaps \((\d+) fixes missing\), (\d+) requests, "
                  r"(\d+) fixes came \((\d+) written\).* (\d+) spans asked for by time",
                  log)  # fmt: skip
    assert m, log[-2000:]
    _gaps, _missing, _reqs, came, written, spans = map(int, m.groups())
    # the span from its last recorded fix to the first it then heard, asked for by time
    assert spans >= 1 and written >= 30 and came >= written
