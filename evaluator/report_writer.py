"""The live evaluator's report files, written by a child process.

A finished run's files (report.json, report.md, a PNG figure) take 0.6-1 s to write, nearly
all of it matplotlib drawing the figure. In a thread of the evaluator that work would hold
the interpreter lock against the main loop for as long as runs keep ending (with 1,000
rovers on 40-second loops, a dozen a second), and the figures' reference cycles would leave
garbage for the collector. So the files are written by one child process (spawned, not
forked: the parent runs Zenoh's threads), fed through a queue, while the final reports
themselves go out on Zenoh at once from the parent.

The child writes, for each finished run, `<out>/<rover>-run<NNN>/` with the report of that
run, and rewrites `<out>/report.json`, the report of every run finished so far (at most every
`SUMMARY_EVERY_S` while runs keep coming, and as soon as the queue is empty). When more than
`FIGURE_BACKLOG` runs wait, it writes their JSON and Markdown without the figure (a note in
the run's report says so) to catch up: files for every run, figures as the CPU allows.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing as mp
import os
import queue
import signal
import sys
import time
from pathlib import Path
from typing import Any

from evaluator.live_runs import assemble_report
from navtest.fixes import FixArray
from navtest.proc import watch_parent
from navtest.trial import RoverSpec, Trial

log = logging.getLogger("navtest.evaluator")

#: runs waiting beyond this many are written without their figure
FIGURE_BACKLOG = 32
#: the all-runs report.json is rewritten at most this often (s) while runs keep coming
SUMMARY_EVERY_S = 2.0
#: the child exits this long (s) after its parent is gone, whatever it is doing: a parent
#: killed in the middle of a `put` leaves half a job in the pipe, and the child (which holds
#: the queue's write end too, so it never sees the end of the pipe) would wait for the rest
#: forever (seen: orphaned writers of ~130 MB each after the soak's kill -9 of the evaluator)
ORPHAN_GRACE_S = 30.0


class ReportWriter:
    """The parent's side: `submit` finished runs, `close` at the end (waits for the files)."""

    def __init__(self, out_dir: Path, trial: Trial) -> None:
        self.out_dir = out_dir
        self.trial = trial
        self._ctx = mp.get_context("spawn")
        self._q: Any = None
        self._proc: Any = None
        self.restarts = 0

    def start(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._q = self._ctx.Queue()
        self._proc = self._ctx.Process(
            target=writer_main,
            args=(self._q, str(self.out_dir), self.trial, os.getpid()),
            name="navtest-report-writer",
            daemon=True,
        )
        self._proc.start()

    def submit(self, spec: RoverSpec | None, item: dict[str, Any], fixes: FixArray) -> None:
        """Queue a finished run's files (its report item, as published, and its fixes)."""
        if self._proc is None:
            self.start()
        elif not self._proc.is_alive():
            # the child died (killed, out of memory): a new one writes what comes next; the
            # runs it had not written yet are in the published finals and the recording
            log.error(
                "report writer (pid %s) exited with %s: starting another; files of the runs "
                "it had queued are missing from %s",
                self._proc.pid,
                self._proc.exitcode,
                self.out_dir,
            )
            self.restarts += 1
            self.start()
        self._q.put((spec, item, fixes))

    def close(self, timeout_s: float = 120.0) -> None:
        """Let the child write what is queued, then end it (killed after `timeout_s`)."""
        if self._proc is None:
            return
        with contextlib.suppress(Exception):
            self._q.put(None)
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            log.error("report writer still busy after %.0f s: stopped", timeout_s)
            self._proc.kill()
            self._proc.join(5)
        self._q.close()
        self._q.join_thread()
        self._proc = None


# ------------------------------------------------------------------------------ the child


def writer_main(
    q: Any, out_dir: str, trial: Trial, parent_pid: int, orphan_grace_s: float = ORPHAN_GRACE_S
) -> None:
    """The child's loop: write each run's files, keep the all-runs report up to date."""
    # Ctrl-C and a TERM to the process group are for the parent, which ends the runs,
    # queues their files and only then tells this process to finish
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # (its SIGTERM is ignored above: the exit after the grace is what ends an orphan)
    watch_parent(parent_pid, grace_s=orphan_grace_s)
    # background work: the live evaluator (and the rest of the rig) comes first
    with contextlib.suppress(OSError):
        os.nice(10)
    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="navtest report-writer: %(message)s"
    )
    from evaluator import report

    report.prepare_figures()  # matplotlib imported now, not when the first run ends
    out = Path(out_dir)
    w = _Writer(out, trial)
    last_summary = 0.0
    dirty = False
    while True:
        try:
            job = q.get(timeout=1.0)
        except queue.Empty:
            if dirty:
                w.summary()
                dirty = False
            if os.getppid() != parent_pid:
                return  # the parent is gone without saying so
            continue
        if job is None:
            if dirty:
                w.summary()
            return
        spec, item, fixes = job
        try:
            waiting = q.qsize()
        except NotImplementedError:  # (not on Linux)
            waiting = 0
        w.run(spec, item, fixes, figure=waiting <= FIGURE_BACKLOG, waiting=waiting)
        dirty = True
        now = time.monotonic()
        if now - last_summary >= SUMMARY_EVERY_S or q.empty():
            w.summary()
            dirty = False
            last_summary = now


class _Writer:
    def __init__(self, out: Path, trial: Trial) -> None:
        self.out = out
        self.trial = trial
        #: every run finished so far by (rover, run): a revision replaces its run in place
        self.finished: dict[tuple[str, int], tuple[RoverSpec | None, dict[str, Any]]] = {}

    def run(
        self,
        spec: RoverSpec | None,
        item: dict[str, Any],
        fixes: FixArray,
        *,
        figure: bool = True,
        waiting: int = 0,
    ) -> Path:
        from evaluator import live_engine, report

        self.finished[(str(item["rover"]), int(item["run"]))] = (spec, item)
        it = dict(item)
        if figure:
            rover = spec if spec is not None else RoverSpec(id=str(item["rover"]))
            it["_series"] = report._series(fixes, rover, self.trial, self.trial.min_quality)
        else:
            it["notes"] = [
                *it.get("notes", []),
                f"figure not drawn: {waiting} more finished runs were waiting for their files",
            ]
        rep = assemble_report(self.trial, [(spec, it)])
        d = self.out / f"{item['rover']}-run{int(item['run']):03d}"
        try:
            d.mkdir(parents=True, exist_ok=True)
            live_engine.write_report(rep, d, figures=figure)
        except Exception as e:  # a full disk, a figure matplotlib cannot draw
            log.error("report files for %s: %s", d, e)
            with contextlib.suppress(Exception):
                (d / "report.json").write_text(json.dumps(report.public_report(rep), indent=2))
        return d

    def summary(self) -> None:
        try:
            rep = assemble_report(self.trial, list(self.finished.values()))
            tmp = self.out / "report.json.tmp"
            tmp.write_text(json.dumps(rep, indent=2))
            tmp.replace(self.out / "report.json")
        except Exception as e:
            log.error("writing %s failed: %s", self.out / "report.json", e)
