"""`navtest replay` into a fresh live evaluator: yesterday's trial evaluated again live gives
the same final reports as re-evaluating the file. Zenoh ports 17550-17559."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from evaluator.live import EvaluatorConfig, LiveEvaluator
from evaluator.live_runs import evaluate_recording
from evaluator.replay import target_key
from evaluator.synthetic import simulate_path_run
from navtest import schema
from navtest.recording import RecordingWriter, read_recording
from navtest.trial import load_trial
from navtest.zconf import ZenohOptions

ROOT = Path(__file__).resolve().parent.parent
NAVTEST = [sys.executable, "-m", "navtest_cli.main"]
T_OLD = 1_780_272_000_000_000_000  # "yesterday": far from the wall clock


def write_old_trial(path: Path) -> Any:
    """A recording made long ago: two rovers, controls, and the old evaluator's output."""
    trial = load_trial(ROOT / "navtest" / "data" / "demo.toml")
    trial = dataclasses.replace(trial, runs=dataclasses.replace(trial.runs, mode="control"))
    w = RecordingWriter(path)
    events: list[tuple[int, str, bytes, str]] = []
    for rid in ("r1", "r2"):
        spec = trial.rover(rid)
        assert spec is not None
        fx = simulate_path_run(
            trial, spec, rate_hz=10.0, speed_mps=6.0, noise_m=0.02, t0_ns=T_OLD
        ).fixes
        for i in range(len(fx)):
            d = fx.record(i)
            t_pub = int(d["t_ns"]) + 40_000_000
            f = schema.Fix(rover=rid, seq=i, t_gnss_ns=d["t_ns"], t_pub_ns=t_pub, lat_deg=d["lat_deg"],
                           lon_deg=d["lon_deg"], h_m=d["h_m"], quality=4, speed_mps=d["speed_mps"],
                           course_deg=d["course_deg"])  # fmt: skip
            events.append((t_pub + 1_000_000, f"navtest/demo/rover/{rid}/fix", f.encode(), "fix"))
        for action, i in (("start", 5), ("stop", len(fx) - 5)):
            t_c = int(fx.t_ns[i]) + 40_000_000 + 1
            c = schema.Control(rover=rid, action=action, t_pub_ns=t_c, sender="old")
            events.append((t_c + 1_000_000, f"navtest/demo/control/{rid}", c.encode(), "control"))
    old_final = schema.FinalReport(rover="r1", run=1, t_pub_ns=T_OLD, report={"old": True})
    events.append((T_OLD + 10**9, "navtest/demo/eval/r1/final", old_final.encode(), "final"))
    for t, key, payload, mtype in sorted(events, key=lambda e: e[0]):
        w.write(key, payload, msg_type=mtype, log_time_ns=t)
    w.close()
    return trial


def test_target_key_rules() -> None:
    assert target_key("navtest/a/rover/r1/fix", None, False) == "navtest/a/rover/r1/fix"
    assert target_key("navtest/a/rover/r1/fix", "b", False) == "navtest/b/rover/r1/fix"
    assert target_key("navtest/a/eval/r1/final", None, False) is None
    assert target_key("navtest/a/eval/r1/final", None, True) == "navtest/a/eval/r1/final"
    assert target_key("foxglove/a/r1", None, True) is None


def test_replay_into_live_evaluator_equals_reevaluation(tmp_path: Path) -> None:
    rec_path = tmp_path / "old.mcap"
    trial = write_old_trial(rec_path)
    ev = LiveEvaluator(
        EvaluatorConfig(
            trial=trial, zenoh=ZenohOptions(listen=("tcp/127.0.0.1:17550",), default_endpoint=False)
        )
    )
    finals: list[dict[str, Any]] = []
    ev.on_final = finals.append
    th = threading.Thread(target=ev.run)
    th.start()
    try:
        assert ev.ready.wait(15)
        t0 = time.monotonic()
        r = subprocess.run(
            [*NAVTEST, "replay", str(rec_path), "--rate", "0", "--no-default-endpoint",
             "--connect", "tcp/127.0.0.1:17550"],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert "republished" in r.stderr
        wall = time.monotonic() - t0
        deadline = time.monotonic() + 15
        while len(finals) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        ev.stop()
        th.join(30)
    assert wall < 60
    live = {f["rover"]: {k: v for k, v in f.items() if k != "live"} for f in finals}
    assert sorted(live) == ["r1", "r2"]  # the old evaluator's final was not replayed
    again = {it["rover"]: it for it in evaluate_recording(read_recording(rec_path), trial)["runs"]}
    for rid in ("r1", "r2"):
        assert live[rid] == again[rid]
        assert live[rid]["fixes"]["total"] > 20
    assert np.isfinite(live["r1"]["error_m"]["max"])
