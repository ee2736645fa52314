"""`navtest demo --duration N`: every real process (base, 5 rovers, evaluator, recorder,
viewer) started, the base cut midway, stopped cleanly; reports for every rover, a readable
recording, no process left behind (checked by PID). Ports: Zenoh 17660, HTTP 18660."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from navtest import recording
from navtest.proc import child_env, pid_alive
from navtest.trial import load_trial
from viewer.cli import DEMO_TRIAL

ROOT = Path(__file__).resolve().parent.parent
DURATION_S = 40


def test_demo_duration_reports_recording_no_leftovers(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "navtest_cli.main",
            "demo",
            "--duration",
            str(DURATION_S),
            "--out",
            str(out),
            "--endpoint",
            "tcp/127.0.0.1:17660",
            "--port",
            "18660",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        env=child_env(),
    )
    try:
        stdout, _ = p.communicate(timeout=DURATION_S + 90)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        stdout, _ = p.communicate()
        pytest.fail(f"demo did not finish:\n{stdout}")
    finally:
        pids = (
            json.loads((out / "pids.json").read_text())["children"]
            if (out / "pids.json").exists()
            else []
        )
        left = [pid for pid in pids if pid_alive(pid)]
        for pid in left:  # clean up before failing
            os.kill(pid, signal.SIGKILL)
    logs = "\n".join(
        f"== {f.name}\n{f.read_text(errors='replace')[-1500:]}"
        for f in sorted((out / "logs").glob("*.log"))
    )
    assert not left, f"processes left running: {left}"
    assert p.returncode == 0, f"demo failed:\n{stdout}\n{logs}"
    # what it printed: the URL, the recording, the reports, the outage
    assert "viewer:     http://127.0.0.1:" in stdout
    assert "cutting the base" in stdout and "base back on" in stdout
    trial = load_trial(DEMO_TRIAL)
    assert (
        len(pids) == 3 + 1 + len(trial.rovers) + 1
    )  # recorder, evaluator, viewer, base, rovers, restarted base
    for r in trial.rovers:
        reps = sorted(out.glob(f"reports/{r.id}-run*/report.json"))
        assert reps, f"no report for {r.id}:\n{stdout}\n{logs}"
        rep = json.loads(reps[0].read_text())
        assert rep["schema"] == "navtest.report/1"
    rec = recording.read_recording(out / "recording.mcap")
    assert not rec.truncated and not rec.errors, rec.errors
    for r in trial.rovers:
        n = len(rec.fixes.get(r.id, ()))
        assert n >= 0.6 * DURATION_S * r.sim.rate_hz, f"{r.id}: only {n} fixes recorded"
    assert {f["rover"] for f in rec.finals} >= {r.id for r in trial.rovers}
    # the outage is in the recording: fixes degraded below RTK fixed, then recovered
    # (every rover degrades; re-fixing takes a random 3-45 s time-to-fix, so within this short
    # run at least one rover must be back to RTK fixed after its degraded stretch)
    recovered = []
    for r in trial.rovers:
        q = rec.fixes[r.id].quality
        assert (q == 4).any() and (q != 4).any(), f"{r.id}: {q.tolist()}"
        first_bad = int(np.argmax(q != 4))
        recovered.append(bool((q[first_bad:] == 4).any()))
    assert any(recovered), "no rover re-fixed after the outage"


def test_demo_help_and_bad_duration() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "navtest_cli.main", "demo", "--duration", "-3"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "--duration" in r.stderr
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "navtest_cli.main", "demo", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and "--offline" in r.stdout and "--duration" in r.stdout
    assert time.monotonic() - t0 < 30


def test_demo_offline_prints_the_report(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "navtest_cli.main", "demo", "--offline", "--out", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["schema"] == "navtest.report/1"
    for run in rep["runs"]:
        assert run["rover"] in r.stdout  # one printed line per run
    assert "max|e|" in r.stdout and str(tmp_path) in r.stdout
