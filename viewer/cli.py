"""`navtest viewer`: the browser viewer of a trial (live over Zenoh, or a recording)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import threading
from typing import Any

from navtest.cliargs import Subcommands, add_command, add_trial_arg
from navtest.errors import ConfigError
from navtest.proc import require_free_port
from navtest.trial import DEMO_TRIAL_PATH

log = logging.getLogger("navtest.viewer")

#: the embedded default trial (what `--trial demo` means)
DEMO_TRIAL = DEMO_TRIAL_PATH


def register(sub: Subcommands) -> None:
    """Add `navtest viewer` to the `navtest` parser."""
    from navtest.zconf import add_zenoh_args

    p = add_command(
        sub,
        "viewer",
        run,
        help="browser viewer (viser): paths, errors, metrics, run control, replay",
        description="Serve a 3D browser view of a trial: planned paths, each rover's track "
        "coloured by the evaluator's signed error, markers with heading, the base station, "
        "per-rover panels (solution, correction age, run state with Start/Stop, the paper's "
        "metric table, error distribution, speed and heading). Live over Zenoh, or a "
        "recording with a timeline (--recording). Binds 127.0.0.1 by default: viser has no "
        "authentication, so whoever reaches the page controls the runs; --read-only for a "
        "public screen, docs/viewer.md for remote access (SSH tunnel or an authenticating "
        "reverse proxy).",
    )
    add_trial_arg(p, "trial file (TOML) whose paths to draw; 'demo' = the embedded demo trial")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to serve on (default 127.0.0.1; 0.0.0.0 exposes an unauthenticated page)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=8080,
        help="HTTP/websocket port (default 8080; when it is taken the viewer says by what "
        "and which --port is free, and exits 2)",
    )
    p.add_argument(
        "--recording",
        metavar="FILE.mcap",
        default=None,
        help="replay this recording with a timeline instead of subscribing live",
    )
    p.add_argument(
        "--error-range-m",
        type=float,
        default=0.3,
        help="the track colour scale spans ±this signed error in metres (default 0.3; "
        "changeable in the page)",
    )
    p.add_argument(
        "--trail-min",
        type=float,
        default=60.0,
        help="each rover's track shows (and the viewer keeps) the fixes that arrived in the "
        "last this many minutes (default 60: memory stays bounded over days of trials, about "
        "330 bytes a fix); 0 keeps every fix",
    )
    p.add_argument(
        "--read-only",
        action="store_true",
        help="a public screen: no Start/Stop buttons and no control messages ever sent "
        "(without it, whoever reaches the page can start and stop every rover's run)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="exit after this many seconds (scripts, tests)",
    )
    add_zenoh_args(p)


def load_viewer_trial(arg: str) -> Any:
    """The Trial to draw: a trial file, or the embedded demo for 'demo'."""
    from navtest.trial import require_trial

    return require_trial(arg, "the viewer")


def run(ns: argparse.Namespace) -> int:
    """Serve the viewer until Ctrl-C / SIGTERM (or --duration); returns the exit code."""
    from viewer.app import ViewerApp, ViewerOptions
    from viewer.link import control_sender, query_history, subscribe

    if not 0 < ns.port < 65536:
        raise ConfigError(f"--port {ns.port}: expected 1..65535")
    if not ns.error_range_m > 0:
        raise ConfigError(f"--error-range-m {ns.error_range_m}: expected a number > 0")
    if not 0 <= ns.trail_min <= 1e6:
        raise ConfigError(f"--trail-min {ns.trail_min}: expected minutes >= 0 (0: every fix)")
    trial = load_viewer_trial(ns.trial)
    require_free_port(ns.host, ns.port)  # viser would silently move to the next port
    opts = ViewerOptions(error_limit_m=ns.error_range_m, trail_s=ns.trail_min * 60.0)
    stop = threading.Event()

    def on_signal(_sig: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    session = None
    if ns.recording:
        from viewer.replay import Replayer, load_recording

        rec = load_recording(ns.recording, trial.name)
        app = ViewerApp(
            trial,
            host=ns.host,
            port=ns.port,
            options=opts,
            replay_mode=True,
            read_only=ns.read_only,
        )
        replayer = Replayer(app, rec)
        step = replayer.step
        print(
            f"navtest viewer: replaying {ns.recording} ({len(rec)} messages, "
            f"{rec.duration_s:.0f} s) at {app.url}",
            flush=True,
        )
    else:
        from navtest.zconf import open_session, options_from_args

        session = open_session(options_from_args(ns))
        app = ViewerApp(
            trial,
            host=ns.host,
            port=ns.port,
            options=opts,
            send_control=None if ns.read_only else control_sender(session, trial.name, "viewer"),
            read_only=ns.read_only,
        )
        subs = subscribe(app, session, trial.name)
        threading.Thread(target=query_history, args=(app, session, trial.name), daemon=True).start()
        step = None
        print(f"navtest viewer: trial {trial.name} at {app.url}", flush=True)
    if ns.host not in ("127.0.0.1", "localhost", "::1"):
        can = "see the trial" if ns.read_only else "see the trial and start/stop every run"
        log.warning(
            "serving on %s: anyone who can reach this address can %s (viser has no "
            "authentication); prefer an SSH tunnel or --read-only, see docs/viewer.md",
            ns.host,
            can,
        )
    t = threading.Thread(target=app.run_forever, args=(step,), daemon=True)
    t.start()
    try:
        stop.wait(ns.duration)
    finally:
        app.stop()
        t.join(timeout=5.0)
        if session is not None:
            for s in subs:
                with contextlib.suppress(Exception):
                    s.undeclare()
            session.close()
    if app.rejects:
        log.info("rejected messages by reason: %s", dict(app.rejects))
    return 0
