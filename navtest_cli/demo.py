"""`navtest demo`: the bundled simulated trial, every process of the system on this machine.

Starts, as child processes on the embedded Zenoh default (peers on loopback, no router): the
recorder, the live evaluator (automatic runs), the viewer, one simulated base and a simulated
rover per rover of the trial. Midway it cuts the base (stops the process) for a while so the
rovers degrade to float and single and recover when it returns. Ctrl-C (or --duration) stops
everything in order: producers first, then the evaluator (which writes the final reports),
the viewer, and the recorder last (so the recording holds the final reports and is closed).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from navtest.cliargs import Subcommands, add_command
from navtest.errors import ConfigError, NavtestError
from navtest.proc import child_env, require_free_port

#: how long a child gets to exit after SIGINT before SIGTERM, then SIGKILL (s)
STOP_GRACE_S = 15.0
KILL_GRACE_S = 3.0


def register(sub: Subcommands) -> None:
    """Add `navtest demo`."""
    p = add_command(
        sub,
        "demo",
        run,
        help="run a complete simulated multi-robot trial (base, rovers, evaluator, recorder, viewer)",
        description="Start a simulated base, one simulated rover per rover of the trial (the "
        "embedded demo: circle, line, quadrilateral, sine and a static-point test), the live "
        "evaluator with automatic runs, the recorder and the browser viewer, all on this "
        "machine as Zenoh peers on loopback. Prints the viewer's URL and where the recording "
        "and reports go. Ctrl-C stops every process cleanly.",
    )
    p.add_argument("--trial", default=None, help="trial file to run (default: the embedded demo)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="run for S seconds, then stop and write the final reports (scripts, CI)",
    )
    p.add_argument(
        "--offline",
        action="store_true",
        help="run the bundled offline example (no processes) and print its report",
    )
    p.add_argument(
        "--scenario",
        choices=("demo", "paper"),
        default="demo",
        help="with --offline: 'demo' (the bundled example) or 'paper' (the seed paper's two "
        "experiments simulated end to end, printed beside its Tables 1-4)",
    )
    p.add_argument(
        "--json",
        default=None,
        metavar="OUT.json",
        help="with --offline: also write the report JSON here",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="output folder (default: ./navtest-out/demo-<UTC time>/)",
    )
    p.add_argument("--host", default="127.0.0.1", help="viewer address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="viewer port (default 8080)")
    p.add_argument("--no-viewer", action="store_true", help="do not start the viewer")
    p.add_argument(
        "--no-outage", action="store_true", help="do not cut the base midway (on by default)"
    )
    p.add_argument(
        "--outage-at",
        type=float,
        default=None,
        metavar="S",
        help="cut the base S seconds after the start (default: 60, or 30%% of --duration)",
    )
    p.add_argument(
        "--outage-s",
        type=float,
        default=None,
        metavar="S",
        help="how long the base stays off (default: 40, at most 35%% of --duration)",
    )
    p.add_argument(
        "--endpoint",
        default=None,
        metavar="ENDPOINT",
        help="use this loopback endpoint instead of the embedded default tcp/127.0.0.1:7447 "
        "(the recorder listens on it, the others connect): for tests and parallel demos",
    )


@dataclass
class Child:
    """One child process of the demo."""

    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    log: TextIO | None = None
    restarts: int = 0
    expected_down: bool = False
    exits: list[int] = field(default_factory=list)
    on_start: Any = None

    def start(self) -> None:
        """Start (or restart) the process, output appended to its log file."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.log = self.log_path.open("a", encoding="utf-8")
        self.log.write(f"--- {time.strftime('%H:%M:%S')} starting: {' '.join(self.argv)}\n")
        self.log.flush()
        env = child_env()  # the child stops by itself if the demo dies (kill -9): no orphans
        env["PYTHONUNBUFFERED"] = "1"
        # own session: a terminal Ctrl-C reaches only the demo, which stops children in order
        self.proc = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
        )
        self.expected_down = False
        if self.on_start is not None:
            self.on_start()

    def alive(self) -> bool:
        """True while the process runs."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self, grace_s: float = STOP_GRACE_S) -> int | None:
        """SIGINT, then SIGTERM after grace_s, then SIGKILL; returns the exit code."""
        p = self.proc
        if p is None:
            return None
        self.expected_down = True
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGINT)
            try:
                p.wait(grace_s)
            except subprocess.TimeoutExpired:
                print(
                    f"navtest demo: {self.name} did not stop in {grace_s:.0f} s: SIGTERM",
                    file=sys.stderr,
                )
                with contextlib.suppress(ProcessLookupError):
                    p.terminate()
                try:
                    p.wait(KILL_GRACE_S)
                except subprocess.TimeoutExpired:
                    print(f"navtest demo: {self.name} still running: SIGKILL", file=sys.stderr)
                    with contextlib.suppress(ProcessLookupError):
                        p.kill()
                    p.wait()
        rc = p.returncode
        self.exits.append(rc)
        if self.log is not None:
            self.log.write(f"--- {time.strftime('%H:%M:%S')} exited with {rc}\n")
            self.log.close()
            self.log = None
        return int(rc)


def _navtest(*args: str) -> list[str]:
    return [sys.executable, "-m", "navtest_cli.main", *args]


def default_out_dir() -> Path:
    """./navtest-out/demo-<UTC time>/ (git-ignored)."""
    return Path("navtest-out") / time.strftime("demo-%Y%m%d-%H%M%S", time.gmtime())


def plan_outage(
    duration: float | None, at: float | None, length: float | None
) -> tuple[float, float]:
    """(start s, length s) of the scripted base outage: by default 60 s in for 40 s; with a
    duration, 30 % of the way in for at most 35 % of it, so the rovers recover before the end."""
    if duration is None:
        return (60.0 if at is None else at, 40.0 if length is None else length)
    start = 0.3 * duration if at is None else at
    ln = min(40.0, 0.35 * duration) if length is None else length
    return (start, ln)


def build_children(
    ns: argparse.Namespace, trial_arg: str, trial: Any, out: Path
) -> tuple[list[Child], Child | None, Child | None]:
    """The demo's processes in start order (recorder first), the base and the viewer."""
    logs = out / "logs"
    ep = ns.endpoint

    def z(first: bool) -> list[str]:
        if ep is None:
            return []  # the embedded default: every peer on tcp/127.0.0.1:7447
        return ["--no-default-endpoint", "--listen" if first else "--connect", ep]

    kids: list[Child] = [
        Child(
            "recorder",
            _navtest(
                "-q", "record", "--trial", trial_arg, "-o", str(out / "recording.mcap"), *z(True)
            ),
            logs / "recorder.log",
        ),
        Child(
            "evaluator",
            _navtest("evaluator", "--trial", trial_arg, "--out", str(out / "reports"), *z(False)),
            logs / "evaluator.log",
        ),
    ]
    viewer = None
    if not ns.no_viewer:
        viewer = Child(
            "viewer",
            _navtest(
                "viewer", "--trial", trial_arg, "--host", ns.host, "--port", str(ns.port), *z(False)
            ),
            logs / "viewer.log",
        )
        kids.append(viewer)
    base = Child(
        "base",
        _navtest("base", "--sim", "--trial", trial_arg, "--id", trial.base.id, *z(False)),
        logs / "base.log",
    )
    kids.append(base)
    for r in trial.rovers:
        kids.append(
            Child(
                f"rover {r.id}",
                _navtest(
                    "rover",
                    "--sim",
                    "--trial",
                    trial_arg,
                    "--id",
                    r.id,
                    "--journal",
                    str(out / "journal"),
                    *z(False),
                ),
                logs / f"rover-{r.id}.log",
            )
        )
    return kids, base, viewer


_URL_RE = re.compile(r"at (http://\S+)")


def _viewer_url(viewer: Child, timeout_s: float = 20.0) -> str | None:
    """The URL the viewer printed (None when it did not start in `timeout_s`)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        with contextlib.suppress(OSError):
            m = _URL_RE.search(viewer.log_path.read_text(encoding="utf-8", errors="replace"))
            if m:
                return m.group(1)
        if not viewer.alive():
            return None
        time.sleep(0.2)
    return None


def run_offline(out: Path, scenario: str = "demo", json_path: Path | None = None) -> int:
    """`navtest demo --offline`: the engine's bundled example (or, with scenario "paper",
    the paper's two experiments beside its tables), report printed."""
    try:
        from evaluator.example import (  # type: ignore[import-not-found,unused-ignore]
            offline_example,
            paper_example,
        )
    except ImportError as e:
        raise NavtestError(f"the offline example is not available in this install: {e}") from e
    out.mkdir(parents=True, exist_ok=True)
    report = paper_example(out) if scenario == "paper" else offline_example(out)
    if json_path is not None:
        try:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            json_path.write_text(
                json.dumps({k: v for k, v in report.items() if k != "summary"}, indent=2,
                           allow_nan=False) + "\n",
                encoding="utf-8",
            )  # fmt: skip
        except OSError as e:
            raise ConfigError(f"--json {json_path}: cannot write: {e}") from e
    summary = report.get("summary") if isinstance(report, dict) else None
    if isinstance(summary, str) and summary:
        print(summary)  # the paper's table, one line per run
    else:
        print(json.dumps(report, indent=2, default=str))
    files = sorted(p.name for p in out.iterdir())
    print(f"navtest demo --offline: report and figures in {out}/ ({', '.join(files)})")
    return 0


def run(ns: argparse.Namespace) -> int:
    """Run the demo until Ctrl-C or --duration; returns 0 when every process behaved."""
    from navtest.trial import load_trial
    from viewer.cli import DEMO_TRIAL

    out = Path(ns.out) if ns.out else default_out_dir()
    if ns.offline:
        return run_offline(out, ns.scenario, Path(ns.json) if ns.json else None)
    if ns.scenario != "demo" or ns.json:
        raise ConfigError("--scenario and --json go with --offline")
    if ns.duration is not None and not ns.duration > 0:
        raise ConfigError(f"--duration {ns.duration}: expected seconds > 0")
    trial_arg = str(Path(ns.trial).resolve()) if ns.trial else str(DEMO_TRIAL)
    trial = load_trial(trial_arg)
    if not ns.no_viewer:
        require_free_port(ns.host, ns.port)  # one line naming the holder, before any child starts
    out.mkdir(parents=True, exist_ok=True)
    kids, base, viewer = build_children(ns, trial_arg, trial, out)
    outage_at, outage_s = plan_outage(ns.duration, ns.outage_at, ns.outage_s)
    pids_file = out / "pids.json"
    started: list[int] = []

    def note_pids() -> None:
        # every PID the demo ever started (the base is restarted), so a script can check that
        # nothing is left running after the demo exits
        started[:] = sorted({*started, *(k.proc.pid for k in kids if k.proc is not None)})
        pids_file.write_text(json.dumps({"demo": os.getpid(), "children": started}) + "\n")

    for k in kids:
        k.on_start = note_pids
    outage = not ns.no_outage and base is not None

    stop = threading.Event()
    interrupts = [0]

    def on_signal(_sig: int, _frm: Any) -> None:
        interrupts[0] += 1
        stop.set()

    old_int = signal.signal(signal.SIGINT, on_signal)
    old_term = signal.signal(signal.SIGTERM, on_signal)
    t0 = time.monotonic()
    try:
        for k in kids:
            k.start()
            # the recorder and evaluator first, so they hear everything from the first fix
            time.sleep(0.8 if k.name in ("recorder", "evaluator") else 0.15)
            if stop.is_set():
                break
        rovers = ", ".join(
            f"{r.id} {r.path.kind if r.path is not None else 'static'}" for r in trial.rovers
        )
        url = _viewer_url(viewer) if viewer is not None else None
        print(f"navtest demo: trial {trial.name} · base {trial.base.id} · rovers {rovers}")
        if viewer is not None:
            print(f"  viewer:     {url or 'did not start, see ' + str(viewer.log_path)}")
        print(f"  recording:  {out / 'recording.mcap'}")
        print(f"  reports:    {out / 'reports'}/  (written when each run ends)")
        print(f"  logs:       {out / 'logs'}/")
        if outage:
            print(
                f"  base outage: at {outage_at:.0f} s for {outage_s:.0f} s (fixes degrade to "
                "float and single, then recover; --no-outage to skip)"
            )
        print(
            "  Ctrl-C stops everything."
            if ns.duration is None
            else f"  running for {ns.duration:.0f} s."
        )
        sys.stdout.flush()
        base_down_at: float | None = None
        next_outage = outage_at
        reported: set[str] = set()
        while not stop.is_set():
            el = time.monotonic() - t0
            if ns.duration is not None and el >= ns.duration:
                break
            if outage and base is not None:
                if base_down_at is None and el >= next_outage:
                    print(
                        f"navtest demo: {el:.0f} s: cutting the base for {outage_s:.0f} s",
                        flush=True,
                    )
                    base.stop()
                    base_down_at = el
                elif base_down_at is not None and el >= base_down_at + outage_s:
                    print(f"navtest demo: {el:.0f} s: base back on", flush=True)
                    base.start()
                    base_down_at = None
                    # once in a timed run; every 4 minutes in an open-ended one
                    next_outage = float("inf") if ns.duration is not None else el + 240.0
            for k in kids:
                if not k.alive() and not k.expected_down and k.name not in reported:
                    rc = k.proc.returncode if k.proc is not None else None
                    reported.add(k.name)
                    print(
                        f"navtest demo: {k.name} exited unexpectedly ({rc}); see {k.log_path}",
                        file=sys.stderr,
                        flush=True,
                    )
            stop.wait(0.25)
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
        rcs = _stop_all(kids, fast=interrupts[0] > 1)
    return _summary(out, kids, rcs)


def _stop_all(kids: list[Child], fast: bool = False) -> dict[str, int | None]:
    """Stop in order: rovers and base, then evaluator (final reports), viewer, recorder last."""
    print("navtest demo: stopping...", flush=True)
    grace = 5.0 if fast else STOP_GRACE_S
    order = [k for k in kids if k.name.startswith("rover") or k.name == "base"]
    order += [k for k in kids if k.name == "evaluator"]
    order += [k for k in kids if k.name == "viewer"]
    order += [k for k in kids if k.name == "recorder"]
    rcs: dict[str, int | None] = {}
    producers = [k for k in order if k.name.startswith("rover") or k.name == "base"]
    # producers in parallel: they are independent
    threads = [
        threading.Thread(target=lambda k=k: rcs.__setitem__(k.name, k.stop(grace)))
        for k in producers
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    time.sleep(1.0)  # let the evaluator take the last fixes
    for k in order[len(producers) :]:
        rcs[k.name] = k.stop(grace)
    return rcs


def _summary(out: Path, kids: list[Child], rcs: dict[str, int | None]) -> int:
    reports = sorted((out / "reports").rglob("*.json")) if (out / "reports").is_dir() else []
    rec = out / "recording.mcap"
    recs = sorted(out.glob("recording*.mcap"))
    size = sum(p.stat().st_size for p in recs)
    print(f"navtest demo: {len(reports)} report files in {out / 'reports'}")
    print(f"navtest demo: recording {rec} ({size / 1e6:.1f} MB in {len(recs)} file(s))")
    bad = {n: rc for n, rc in rcs.items() if rc not in (0, None, 130, -2)}
    left = [k.name for k in kids if k.alive()]
    if left:
        print(f"navtest demo: still running: {', '.join(left)}", file=sys.stderr)
    if bad:
        print(
            f"navtest demo: processes that exited with errors: {bad} (logs in {out / 'logs'})",
            file=sys.stderr,
        )
    return 1 if (bad or left) else 0
