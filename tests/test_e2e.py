"""End to end with real processes on loopback: a simulated base, three simulated rovers on
different paths, the live evaluator and the recorder; runs started and stopped with
`navtest run`; a rover killed and restarted mid-run; duplicate and reordered fixes injected
(and a rover the trial does not list). The live final reports must equal the re-evaluation of
the recording, number for number. Zenoh ports 17520-17539."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest

from evaluator.live_runs import evaluate_recording
from navtest.proc import child_env
from navtest.recording import read_recording
from navtest.trial import load_trial

ROOT = Path(__file__).resolve().parent.parent
NAVTEST = [sys.executable, "-m", "navtest_cli.main"]
HUB = 17520
Z = ["--no-default-endpoint", "--connect", f"tcp/127.0.0.1:{HUB}"]

TRIAL = """
name = "e2e"
origin = { lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }
min_quality = "rtk_fixed"
[runs]
mode = "control"
[base]
id = "base1"
[[rover]]
id = "r1"
path = { kind = "circle", center_m = [-30.0, 30.0], radius_m = 8.0, direction = "ccw" }
sim = { speed_mps = 2.0, rate_hz = 10.0, tracking_error_m = 0.05 }
[[rover]]
id = "r2"
path = { kind = "line", from_m = [-60.0, -20.0], to_m = [0.0, -20.0] }
sim = { speed_mps = 2.0, rate_hz = 10.0, tracking_error_m = 0.08 }
[[rover]]
id = "r3"
path = { kind = "polygon", vertices_m = [[10, 0], [50, 0], [50, 40], [10, 40]] }
sim = { speed_mps = 2.5, rate_hz = 10.0, tracking_error_m = 0.3 }
"""


class Procs:
    """Subprocesses of one test, each killed by PID at the end whatever happens."""

    def __init__(self, logdir: Path) -> None:
        self.logdir = logdir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        log = open(self.logdir / f"{name}.log", "ab")  # noqa: SIM115 (owned by the process)
        p = subprocess.Popen(
            [*NAVTEST, *args], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
            env=child_env({**os.environ, "PYTHONUNBUFFERED": "1"}),
        )  # fmt: skip
        self.procs[name] = p
        return p

    def stop(self, name: str, sig: int = signal.SIGINT, timeout: float = 30.0) -> int | None:
        p = self.procs.pop(name)
        if p.poll() is None:
            p.send_signal(sig)
            try:
                return p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
                return None
        return p.returncode

    def kill_all(self) -> None:
        for name in list(self.procs):
            p = self.procs.pop(name)
            if p.poll() is None:
                p.kill()
                p.wait(5)

    def log(self, name: str) -> str:
        return (self.logdir / f"{name}.log").read_text(errors="replace")


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    ps = Procs(tmp_path)
    try:
        yield ps
    finally:
        ps.kill_all()


def plain_session() -> Any:
    """A plain zenoh client of the hub (an outsider: no navtest helpers)."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{HUB}"]))
    c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


def run_ctl(action: str, rover: str, trial: Path) -> None:
    r = subprocess.run(
        [*NAVTEST, "run", action, "--rover", rover, "--trial", str(trial), "--wait", "20", *Z],
        cwd=ROOT, capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr + r.stdout


def test_field_trial_end_to_end(tmp_path: Path, procs: Procs) -> None:
    trial_file = tmp_path / "e2e.toml"
    trial_file.write_text(TRIAL)
    trial = load_trial(trial_file)
    out = tmp_path / "reports"
    rec_file = tmp_path / "trial.mcap"
    tf = str(trial_file)
    procs.start("evaluator", "evaluator", "--trial", tf, "--out", str(out), "--reorder-s", "0.5",
                "--no-default-endpoint", "--listen", f"tcp/127.0.0.1:{HUB}")  # fmt: skip
    time.sleep(1.0)
    procs.start("recorder", "record", "--trial", "e2e", "-o", str(rec_file), *Z)
    procs.start("base", "base", "--sim", "--trial", tf, *Z)
    sim = ("rover", "--sim", "--trial", tf, "--sim-ttf", "0.5", *Z)
    rover_args = {
        r: (*sim, "--id", r, "--journal", str(tmp_path / f"j-{r}")) for r in ("r1", "r2", "r3")
    }
    for r, a in rover_args.items():
        procs.start(r, *a)

    sess = plain_session()
    live: list[dict[str, Any]] = []
    finals: list[dict[str, Any]] = []
    try:
        sess.declare_subscriber(
            "navtest/e2e/eval/*/live", lambda s: live.append(msgpack.unpackb(s.payload.to_bytes()))
        )
        sess.declare_subscriber(
            "navtest/e2e/eval/*/final",
            lambda s: finals.append(msgpack.unpackb(s.payload.to_bytes())),
        )
        # every rover's fixes reach the evaluator (live metrics carry their last seq)
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            seen = {m["rover"] for m in live if m.get("last_seq") is not None}
            if {"r1", "r2", "r3"} <= seen:
                break
            time.sleep(0.2)
        else:
            pytest.fail("no fixes from the rovers: " + procs.log("r1")[-2000:])
        time.sleep(2.0)  # corrections arrive, the simulated receivers reach RTK fixed
        for r in ("r1", "r2", "r3", "x9"):
            run_ctl("start", r, trial_file)

        # injections: duplicates of r1's fixes, and an unlisted rover x9 whose fixes arrive
        # reordered in blocks of four
        import zenoh

        dup_pub = sess.declare_publisher(
            "navtest/e2e/rover/r1/fix", congestion_control=zenoh.CongestionControl.BLOCK
        )
        captured: list[bytes] = []
        cap = sess.declare_subscriber(
            "navtest/e2e/rover/r1/fix", lambda s: captured.append(s.payload.to_bytes())
        )
        x9 = sess.declare_publisher(
            "navtest/e2e/rover/x9/fix", congestion_control=zenoh.CongestionControl.BLOCK
        )
        t_x9 = time.time_ns()
        block: list[bytes] = []
        for i in range(40):
            now = time.time_ns()
            fix = {"type": "fix", "v": 1, "rover": "x9", "seq": i, "t_gnss_ns": t_x9 + i * 100_000_000,
                   "t_pub_ns": now, "lat_deg": 41.7601 + i * 1e-6, "lon_deg": 123.4201,
                   "h_m": 40.0, "quality": 4}  # fmt: skip
            block.append(msgpack.packb(fix))
            if len(block) == 4:
                for b in reversed(block):
                    x9.put(b)
                block = []
            if i % 8 == 0 and captured:
                dup_pub.put(captured[-1])  # an exact duplicate of a fix already published
            time.sleep(0.1)
        cap.undeclare()

        # kill r2 mid-run and restart it
        procs.stop("r2", signal.SIGKILL)
        time.sleep(1.5)
        procs.start("r2", *rover_args["r2"])
        time.sleep(4.0)
        for r in ("r1", "r2", "r3", "x9"):
            run_ctl("stop", r, trial_file)
        deadline = time.monotonic() + 20
        while len({f["rover"] for f in finals}) < 4 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert sorted({f["rover"] for f in finals}) == ["r1", "r2", "r3", "x9"], procs.log(
            "evaluator"
        )[-3000:]
        # an outsider asks for a finished run's report
        got = [
            msgpack.unpackb(r.ok.payload.to_bytes())
            for r in sess.get("navtest/e2e/eval/r3/final/1", timeout=3.0)
            if r.ok is not None
        ]
        assert got and got[0]["report"]["rover"] == "r3"
        status = [
            msgpack.unpackb(r.ok.payload.to_bytes())
            for r in sess.get("navtest/e2e/evaluator/**", timeout=3.0)
            if r.ok is not None
        ]
        assert status and "x9" in status[0]["unknown_rovers"]
    finally:
        sess.close()
    for name in ("r1", "r2", "r3", "base"):
        procs.stop(name)
    assert procs.stop("recorder") == 0
    assert procs.stop("evaluator") == 0

    by = {f["rover"]: f["report"] for f in finals}
    assert by["r2"]["sequence"]["resets"] == 1  # the restarted rover counts from 0 again
    assert by["r1"]["live"]["duplicates"] >= 3
    assert by["x9"]["live"]["reordered"] >= 20
    assert by["x9"]["sequence"]["missing"] == 0 and by["x9"]["fixes"]["total"] == 40
    for r in ("r1", "r2", "r3"):
        assert by[r]["fixes"]["by_quality"]["rtk_fixed"] > 30, by[r]["fixes"]
        assert by[r]["error_m"]["n"] > 30

    # the recording re-evaluated gives the same reports, number for number
    recording = read_recording(rec_file)
    assert not recording.truncated and not recording.errors
    again = evaluate_recording(recording, trial)
    offline = {it["rover"]: it for it in again["runs"]}
    assert sorted(offline) == ["r1", "r2", "r3", "x9"], (recording.controls, recording.topics)
    for r in ("r1", "r2", "r3", "x9"):
        live_item = {k: v for k, v in by[r].items() if k != "live"}
        assert offline[r] == live_item, r
    # and so does `navtest evaluate` on the recording (the offline command)
    out_json = tmp_path / "offline.json"
    r = subprocess.run(
        [*NAVTEST, "evaluate", "--trial", tf, str(rec_file), "--json", str(out_json)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    cli_runs = {it["rover"]: it for it in json.loads(out_json.read_text())["runs"]}
    for rv in ("r1", "r2", "r3", "x9"):
        live_item = {k: v for k, v in by[rv].items() if k != "live"}
        assert {k: v for k, v in cli_runs[rv].items() if k in live_item} == live_item, rv
    # so do the rovers' own journals (with the recorded controls)
    journals = sorted((tmp_path / "j-r1").rglob("*.mcap"))
    assert journals
    jrec = read_recording([*journals, rec_file])
    assert len(jrec.fixes["r1"]) > len(recording.fixes["r1"])  # journal + recording overlap
    j_again = evaluate_recording(jrec, trial)
    j_r1 = next(it for it in j_again["runs"] if it["rover"] == "r1")
    assert j_r1 == offline["r1"]
    # and the reports were written to disk
    disk = json.loads((out / "report.json").read_text())
    assert {it["rover"] for it in disk["runs"]} == {"r1", "r2", "r3", "x9"}
    assert any(p.suffix == ".png" for p in out.rglob("*.png"))
