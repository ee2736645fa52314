"""The live evaluator's report files, written by a child process (evaluator.report_writer)."""

from __future__ import annotations

import json
import logging
import os
import signal
import time
from pathlib import Path
from typing import Any

import pytest

from evaluator.live import _jsonable
from evaluator.live_runs import RunSlice, run_item
from evaluator.report_writer import ReportWriter, _Writer
from evaluator.synthetic import simulate_path_run
from navtest.fixes import FixArray
from navtest.trial import Trial, load_trial

DEMO = Path(__file__).resolve().parent.parent / "navtest" / "data" / "demo.toml"


def finished_run(trial: Trial, rover: str, run: int, noise_m: float) -> tuple[Any, Any, FixArray]:
    """(spec, report item as the evaluator publishes it, fixes) of one simulated run."""
    spec = trial.rover(rover)
    assert spec is not None
    fx = simulate_path_run(trial, spec, rate_hz=5.0, t0_ns=run * 10**12, noise_m=noise_m).fixes
    sl = RunSlice(rover, run, fx, fx.t_ns.copy(), "control", "control")
    item = _jsonable(run_item(sl, spec, trial))
    item["live"] = {"received": len(fx), "revision": 0}
    return spec, item, fx


def test_child_writes_each_run_and_the_all_runs_report_with_revisions(tmp_path: Path) -> None:
    trial = load_trial(DEMO)
    w = ReportWriter(tmp_path / "out", trial)
    w.start()
    runs = [finished_run(trial, "r1", 1, 0.02), finished_run(trial, "r2", 1, 0.05)]
    for spec, item, fx in runs:
        w.submit(spec, item, fx)
    # a revision of r1's run 1 (late fixes): it replaces run 1 in the all-runs report
    spec, rev, fx = finished_run(trial, "r1", 1, 0.03)
    rev["live"]["revision"] = 1
    w.submit(spec, rev, fx)
    w.close()
    out = tmp_path / "out"
    for rover in ("r1", "r2"):
        d = out / f"{rover}-run001"
        rep = json.loads((d / "report.json").read_text())
        assert rep["schema"] == "navtest.report/1" and rep["runs"][0]["rover"] == rover
        assert (d / f"{rover}-run1.png").stat().st_size > 10_000
        assert f"]({rover}-run1.png)" in (d / "report.md").read_text()
    summary = json.loads((out / "report.json").read_text())
    by = {(it["rover"], it["run"]): it for it in summary["runs"]}
    assert sorted(by) == [("r1", 1), ("r2", 1)]
    assert by[("r1", 1)]["live"]["revision"] == 1
    assert by[("r1", 1)]["error_m"]["mean_abs"] == pytest.approx(rev["error_m"]["mean_abs"])
    assert by[("r2", 1)]["error_m"]["mean_abs"] == runs[1][1]["error_m"]["mean_abs"]


def test_a_backlog_gets_its_files_without_figures(tmp_path: Path) -> None:
    """The child's writer, called as its loop calls it when more runs wait than it can draw."""
    trial = load_trial(DEMO)
    spec, item, fx = finished_run(trial, "r1", 2, 0.02)
    d = _Writer(tmp_path, trial).run(spec, item, fx, figure=False, waiting=40)
    assert sorted(p.name for p in d.iterdir()) == ["report.json", "report.md"]
    rep = json.loads((d / "report.json").read_text())
    assert any("figure not drawn: 40 more finished runs" in n for n in rep["runs"][0]["notes"])
    assert rep["runs"][0]["error_m"] == item["error_m"]
    assert "figure not drawn" not in " ".join(item["notes"])  # the published item is unchanged


def test_a_child_that_died_is_replaced_and_later_runs_still_get_files(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    trial = load_trial(DEMO)
    w = ReportWriter(tmp_path / "out", trial)
    w.start()
    assert w._proc is not None
    pid = w._proc.pid
    os.kill(pid, signal.SIGKILL)  # the child this test started, by its pid
    w._proc.join(10)
    spec, item, fx = finished_run(trial, "r2", 3, 0.02)
    with caplog.at_level(logging.ERROR, logger="navtest.evaluator"):
        w.submit(spec, item, fx)
    assert w.restarts == 1 and w._proc.pid != pid
    assert any("report writer" in r.message and "exited" in r.message for r in caplog.records)
    w.close()
    assert json.loads((tmp_path / "out" / "r2-run003" / "report.json").read_text())["runs"]
    assert [
        it["run"] for it in json.loads((tmp_path / "out" / "report.json").read_text())["runs"]
    ] == [3]


def test_the_child_leaves_when_its_parent_is_gone(tmp_path: Path) -> None:
    """A child whose parent died without a word (kill -9) ends by itself within ~1 s."""
    import multiprocessing as mp

    from evaluator.report_writer import writer_main

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    # the "parent" pid the child watches is one that is not its parent: as after a kill -9
    p = ctx.Process(target=writer_main, args=(q, str(tmp_path), load_trial(DEMO), 1), daemon=True)
    p.start()
    t0 = time.monotonic()
    p.join(20)
    assert p.exitcode == 0 and time.monotonic() - t0 < 15
    q.close()


def test_an_orphan_stuck_on_half_a_job_exits_after_the_grace(tmp_path: Path) -> None:
    """A parent killed in the middle of a `put` leaves half a job in the pipe; the child, which
    holds the queue's write end too, would wait for the rest forever: it exits once its
    parent has been gone for the grace (evaluator.report_writer.ORPHAN_GRACE_S)."""
    import multiprocessing as mp
    import struct
    import subprocess
    import sys

    from evaluator.report_writer import writer_main

    parent = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(
        target=writer_main, args=(q, str(tmp_path), load_trial(DEMO), parent.pid, 1.0), daemon=True
    )
    p.start()
    try:
        # a message header announcing 1 MiB, then 100 bytes of it: what a kill -9 mid-put leaves
        os.write(q._writer.fileno(), struct.pack("!i", 1 << 20) + b"x" * 100)
        time.sleep(1.0)
        parent.kill()
        parent.wait(5)
        p.join(30)
        assert p.exitcode is not None, "the orphaned report writer is still waiting"
    finally:
        if p.is_alive():
            p.kill()
            p.join(5)
        if parent.poll() is None:
            parent.kill()
            parent.wait(5)
