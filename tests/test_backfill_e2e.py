"""Journal backfill end to end, real processes on loopback: a simulated rover that withholds
two ranges of fixes (`--drop-seq`, as if the network lost them), the live evaluator and the
recorder. The first gap is backfilled while the run goes on; the second falls just before the
stop control, so the run's final goes out with the gap and is then revised by the backfill.
The revised final has no seq gap, carries the backfill counts, and equals the re-evaluation of
the recording (`navtest evaluate`), number for number. Zenoh port 17700 (range 17700-17719)."""

from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
from test_e2e import NAVTEST, ROOT, Procs, procs  # noqa: F401 (procs is a fixture)

from evaluator.live_cli import send_control
from evaluator.live_runs import evaluate_recording
from navtest.proc import wait_until
from navtest.recording import read_recording
from navtest.trial import load_trial
from navtest.zconf import ZenohOptions

HUB = 17700
Z = ["--no-default-endpoint", "--connect", f"tcp/127.0.0.1:{HUB}"]
OPTS = ZenohOptions(connect=(f"tcp/127.0.0.1:{HUB}",), default_endpoint=False)
GAP_A = (100, 119)  # backfilled into the open run
GAP_B = (200, 239)  # just before the stop: the final is revised

TRIAL = """
name = "bf"
origin = { lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }
min_quality = "single"
[runs]
mode = "control"
[[rover]]
id = "r1"
path = { kind = "circle", center_m = [0.0, 0.0], radius_m = 10.0, direction = "ccw" }
sim = { speed_mps = 2.0, rate_hz = 20.0, tracking_error_m = 0.05 }
"""


def session() -> Any:
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{HUB}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


def test_backfill_revises_final_equal_to_recording(tmp_path: Path, procs: Procs) -> None:  # noqa: F811
    trial_file = tmp_path / "bf.toml"
    trial_file.write_text(TRIAL)
    trial = load_trial(trial_file)
    tf = str(trial_file)
    out = tmp_path / "reports"
    rec_file = tmp_path / "bf.mcap"
    procs.start(
        "evaluator", "evaluator", "--trial", tf, "--out", str(out), "--reorder-s", "0.5",
        "--backfill-after-s", "2.0", "--no-default-endpoint", "--listen", f"tcp/127.0.0.1:{HUB}",
    )  # fmt: skip
    time.sleep(0.5)
    procs.start("recorder", "record", "--trial", "bf", "-o", str(rec_file), *Z)
    procs.start(
        "r1", "rover", "--sim", "--trial", tf, "--id", "r1", "--journal", str(tmp_path / "j"),
        "--drop-seq", f"{GAP_A[0]}-{GAP_A[1]}", "--drop-seq", f"{GAP_B[0]}-{GAP_B[1]}", *Z,
    )  # fmt: skip
    sess = session()
    mx = threading.Lock()
    finals: list[dict[str, Any]] = []
    status: list[dict[str, Any]] = []
    rover_status: list[dict[str, Any]] = []
    seqs: list[int] = []
    live_seen = threading.Event()

    def on_final(s: Any) -> None:
        with mx:
            finals.append(msgpack.unpackb(s.payload.to_bytes()))

    def on_status(s: Any) -> None:
        with mx:
            status.append(msgpack.unpackb(s.payload.to_bytes()))

    def on_rover_status(s: Any) -> None:
        with mx:
            rover_status.append(msgpack.unpackb(s.payload.to_bytes()))

    def on_fix(s: Any) -> None:
        d = msgpack.unpackb(s.payload.to_bytes())
        if d.get("type") == "fix":
            with mx:
                seqs.append(d["seq"])

    def on_live(s: Any) -> None:
        if msgpack.unpackb(s.payload.to_bytes()).get("last_seq") is not None:
            live_seen.set()

    subs = [
        sess.declare_subscriber("navtest/bf/eval/r1/final", on_final),
        sess.declare_subscriber("navtest/bf/evaluator/*/status", on_status),
        sess.declare_subscriber("navtest/bf/rover/r1/fix", on_fix),
        sess.declare_subscriber("navtest/bf/eval/r1/live", on_live),
        sess.declare_subscriber("navtest/bf/rover/r1/status", on_rover_status),
    ]
    try:
        assert live_seen.wait(30), procs.log("r1")[-2000:] + procs.log("evaluator")[-2000:]
        with mx:
            first_seq = min(seqs) if seqs else 0
        assert first_seq < GAP_A[0] - 20, "the run must start before the first gap"
        assert send_control(OPTS, "bf", "r1", "start", wait_s=10) == "confirmed"
        # the stop goes out right after the second gap (its fixes then wait in the reorder
        # window, and its backfill comes 2 s later: after the final)
        assert wait_until(lambda: any(s > GAP_B[1] for s in list(seqs)), 30), seqs[-5:]
        with mx:
            assert not set(seqs) & set(range(GAP_B[0], GAP_B[1] + 1))  # withheld, as lost
        assert send_control(OPTS, "bf", "r1", "stop", wait_s=10) == "confirmed"
        assert wait_until(lambda: any(f["revision"] >= 1 for f in list(finals)), 20), (
            [(f["revision"], f["report"]["sequence"]) for f in finals],
            procs.log("evaluator")[-3000:],
        )
        assert wait_until(
            lambda: bool(status) and status[-1]["backfill"].get("revisions", 0) >= 1, 5
        )
        # the rover's status says what it served (both gaps, from its in-memory ring)
        n_ab = GAP_A[1] - GAP_A[0] + 1 + GAP_B[1] - GAP_B[0] + 1
        assert wait_until(
            lambda: (
                bool(rover_status)
                and rover_status[-1]["backfill"].get("fixes_from_ring", 0) >= n_ab
            ),
            5,
        ), rover_status[-1:]
        assert rover_status[-1]["backfill"]["requests"] >= 2
    finally:
        for s in subs:
            s.undeclare()
        sess.close()
    assert procs.stop("r1") == 0
    assert procs.stop("recorder") == 0
    assert procs.stop("evaluator") == 0

    by_rev = {f["revision"]: f["report"] for f in finals}
    assert sorted(by_rev) == [0, 1], [(f["revision"], f["report"]["sequence"]) for f in finals]
    first, revised = by_rev[0], by_rev[1]
    # the first final: gap A was backfilled while the run went on, gap B was still open
    assert first["sequence"]["gaps"] == [list(GAP_B)]
    assert revised["sequence"]["gaps"] == [] and revised["sequence"]["missing"] == 0
    n_b = GAP_B[1] - GAP_B[0] + 1
    n_a = GAP_A[1] - GAP_A[0] + 1
    assert revised["fixes"]["total"] == first["fixes"]["total"] + n_b
    live = revised["live"]
    assert live["revision"] == 1 and live["revisions"] == 1
    assert live["backfill_requested"] >= 2 and live["backfill_closed"] == 2
    assert live["backfill_fixes"] == n_a + n_b and live["backfill_failed"] == 0
    assert live["late_into_final"] == n_b
    assert status[-1]["backfill"]["backfill_fixes"] == n_a + n_b
    # the rover republished the backfill: the recording has it, and re-evaluates to the
    # revised final, number for number
    recording = read_recording(rec_file)
    assert not recording.truncated and not recording.errors
    assert recording.topics["navtest/bf/rover/r1/fix"] > 0
    again = evaluate_recording(recording, trial)
    assert len(again["runs"]) == 1
    live_item = {k: v for k, v in revised.items() if k != "live"}
    assert again["runs"][0] == live_item
    out_json = tmp_path / "offline.json"
    r = subprocess.run(
        [*NAVTEST, "evaluate", "--trial", tf, str(rec_file), "--json", str(out_json)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    cli = json.loads(out_json.read_text())["runs"]
    assert len(cli) == 1 and {k: v for k, v in cli[0].items() if k in live_item} == live_item
    # the run's files on disk were rewritten with the revision
    disk = json.loads((out / "report.json").read_text())
    assert [it["sequence"]["gaps"] for it in disk["runs"]] == [[]]
    assert "backfill r1: seq" in procs.log("r1")
