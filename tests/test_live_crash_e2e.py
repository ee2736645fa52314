"""The evaluator survives its own crash, real processes on loopback (issue 21): a simulated
rover with a journal, an evaluator that never stops (the reference), and one with a state
file that is killed with SIGKILL in the middle of the run and started again with the same
command line. The restarted one resumes the open run, gets the fixes it lost (those it had
before the crash and those sent while it was down) from the rover's journal, and its final
equals the reference's key for key (the arrival counters of the "live" section aside).
Zenoh port 17712 (the live helper's range 17700-17719)."""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
from test_e2e import Procs, procs  # noqa: F401 (procs is a fixture)

from evaluator.live_cli import send_control
from navtest.proc import wait_until
from navtest.zconf import ZenohOptions, open_session

HUB = 17712
Z = ["--no-default-endpoint", "--connect", f"tcp/127.0.0.1:{HUB}"]
OPTS = ZenohOptions(connect=(f"tcp/127.0.0.1:{HUB}",), default_endpoint=False)

TRIAL = """
name = "cr"
origin = { lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }
min_quality = "single"
[runs]
mode = "control"
[[rover]]
id = "r1"
path = { kind = "circle", center_m = [0.0, 0.0], radius_m = 10.0, direction = "ccw" }
sim = { speed_mps = 2.0, rate_hz = 20.0, tracking_error_m = 0.05 }
"""


def _runs(out: Path) -> list[dict[str, Any]]:
    try:
        return list(json.loads((out / "report.json").read_text())["runs"])
    except (OSError, ValueError, KeyError):
        return []


def test_an_evaluator_killed_mid_run_resumes_it_with_the_final_of_one_never_stopped(
    tmp_path: Path,
    procs: Procs,  # noqa: F811
) -> None:
    trial_file = tmp_path / "cr.toml"
    trial_file.write_text(TRIAL)
    tf = str(trial_file)
    out_ref, out_a = tmp_path / "ref", tmp_path / "a"
    state = tmp_path / "a.state"
    procs.start(
        "ref", "evaluator", "--trial", tf, "--id", "ref", "--out", str(out_ref),
        "--reorder-s", "0.5", "--no-default-endpoint", "--listen", f"tcp/127.0.0.1:{HUB}",
    )  # fmt: skip
    a_args = [
        "evaluator", "--trial", tf, "--id", "a", "--out", str(out_a), "--state", str(state),
        "--reorder-s", "0.5", "--backfill-after-s", "0.5", *Z,
    ]  # fmt: skip
    time.sleep(0.5)
    procs.start("a", *a_args)
    procs.start("r1", "rover", "--sim", "--trial", tf, "--id", "r1", "--journal",
                str(tmp_path / "j"), *Z)  # fmt: skip
    sess = open_session(OPTS)
    mx = threading.Lock()
    status: dict[str, dict[str, Any]] = {}
    seqs: list[int] = []

    def on_status(s: Any) -> None:
        d = msgpack.unpackb(s.payload.to_bytes())
        with mx:
            status[d["evaluator"]] = d

    def on_fix(s: Any) -> None:
        d = msgpack.unpackb(s.payload.to_bytes())
        if d.get("type") == "fix":
            with mx:
                seqs.append(d["seq"])

    subs = [
        sess.declare_subscriber("navtest/cr/evaluator/*/status", on_status),
        sess.declare_subscriber("navtest/cr/rover/r1/fix", on_fix),
    ]

    def fixes_of(ev: str) -> int:
        with mx:
            return int(status.get(ev, {}).get("fixes_total", 0))

    def newest() -> int:
        with mx:
            return max(seqs, default=-1)

    try:
        assert wait_until(lambda: fixes_of("ref") > 5 and fixes_of("a") > 5, 30), (
            procs.log("a")[-2000:] + procs.log("r1")[-2000:]
        )
        assert send_control(OPTS, "cr", "r1", "start", wait_s=10) == "confirmed"
        s0 = newest()
        assert wait_until(lambda: newest() >= s0 + 60, 20)  # 3 s of the run
        assert wait_until(state.exists, 5)
        st = json.loads(state.read_text())["rovers"]["r1"]["open"]
        assert st["run"] == 1 and st["started_by"] == "control"
        procs.stop("a", sig=signal.SIGKILL)
        s1 = newest()
        assert wait_until(lambda: newest() >= s1 + 40, 20)  # 2 s down
        with mx:
            status.pop("a", None)
        procs.start("a", *a_args)  # the same command line
        # the restarted one asks the journal for what it lost, and gets it
        assert wait_until(
            lambda: status.get("a", {}).get("backfill", {}).get("backfill_closed", 0) >= 1, 30
        ), procs.log("a")[-3000:]
        assert "run 1 resumed" in procs.log("a")
        assert send_control(OPTS, "cr", "r1", "stop", wait_s=10) == "confirmed"
        assert wait_until(lambda: len(_runs(out_ref)) == 1 and len(_runs(out_a)) == 1, 30), (
            procs.log("a")[-3000:]
        )
    finally:
        for s in subs:
            s.undeclare()
        sess.close()
    assert procs.stop("r1") == 0
    assert procs.stop("a") == 0
    assert procs.stop("ref") == 0
    assert not state.exists()  # a clean end: nothing left to resume
    (ref,), (a,) = _runs(out_ref), _runs(out_a)
    assert a["live"]["backfill_fixes"] >= 80 and a["sequence"]["gaps"] == []
    assert ref["fixes"]["total"] >= 100

    def strip(item: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in item.items() if k not in ("live", "figure", "_series")}

    assert strip(a) == strip(ref)
