"""`navtest evaluator`, `navtest run start|stop`, `navtest record`, `navtest replay`.

Thin wrappers: each handler parses flags and calls a library function (evaluator.live,
evaluator.recorder, evaluator.replay) that tests and notebooks call too.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

from navtest.cliargs import Subcommands, add_command, add_trial_arg
from navtest.errors import ConfigError
from navtest.zconf import add_zenoh_args, options_from_args

log = logging.getLogger("navtest.evaluator")


def _trial_arg(p: argparse.ArgumentParser, required_file: bool) -> None:
    add_trial_arg(
        p,
        "trial file (TOML)"
        + ("" if required_file else " or bare trial name")
        + " (default: demo, the embedded demo trial)",
    )


def load_trial_arg(arg: str) -> Any:
    """A Trial from --trial: a file, or "demo" for the embedded demo trial."""
    from navtest.trial import require_trial

    return require_trial(arg, "the evaluator")


def trial_name_arg(arg: str) -> str:
    """The trial name from --trial (file or bare name)."""
    from navtest.trial import trial_or_name

    t = trial_or_name(arg)
    return t if isinstance(t, str) else t.name


def _install_signals(stop: Any) -> None:
    def handler(_sig: int, _frm: Any) -> None:
        stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


# ---------------------------------------------------------------------------- evaluator


def _cmd_evaluator(ns: argparse.Namespace) -> int:
    from evaluator.live import EvaluatorConfig, LiveEvaluator

    if ns.live_hz < 2.0:
        raise ConfigError(f"--live-hz {ns.live_hz}: expected at least 2 (the live contract)")
    if ns.path:  # one planned path for --path-rover ids (--trial is then just the name)
        from navtest.pathio import trial_from_path

        trial = trial_from_path(ns.path, ns.path_rover or ["r1"], name=trial_name_arg(ns.trial))
    else:
        trial = load_trial_arg(ns.trial)
    if ns.runs:
        import dataclasses

        trial = dataclasses.replace(trial, runs=dataclasses.replace(trial.runs, mode=ns.runs))
    cfg = EvaluatorConfig(
        trial=trial,
        zenoh=options_from_args(ns),
        evaluator_id=ns.id,
        rovers=ns.rovers,
        out_dir=Path(ns.out) if ns.out else None,
        live_hz=ns.live_hz,
        reorder_s=ns.reorder_s,
        grace_s=ns.grace_s,
        evaluate_unknown=not ns.ignore_unknown,
        backfill=_backfill_config(ns),
        state_path=Path(ns.state) if ns.state else None,
        **_bounds_config(ns),
    )
    ev = LiveEvaluator(cfg)
    _install_signals(ev.stop)
    rc = ev.run()
    if cfg.out_dir is not None:
        print(f"navtest evaluator: reports in {cfg.out_dir}", file=sys.stderr)
    return rc


def _bounds_config(ns: argparse.Namespace) -> dict[str, Any]:
    """The bounds on what peers may send that were given (EvaluatorConfig fields), checked."""
    out: dict[str, Any] = {}
    for flag, key, lo in (
        ("--max-ahead-s", "max_ahead_s", 0.0),
        ("--max-behind-s", "max_behind_s", 0.0),
        ("--max-unknown-rovers", "max_unknown_rovers", -1),
        ("--max-payload-bytes", "max_payload_bytes", 1023),
        ("--control-rate-hz", "control_rate_hz", 0.0),
    ):
        v = getattr(ns, key)
        if v is None:
            continue
        if not v > lo:
            raise ConfigError(f"{flag} {v}: expected a value > {lo}")
        out[key] = v
    return out


def _backfill_config(ns: argparse.Namespace) -> Any:
    from evaluator.backfill import BackfillConfig

    if ns.backfill_after_s < 0:
        raise ConfigError(f"--backfill-after-s {ns.backfill_after_s}: expected >= 0")
    if not 1 <= ns.backfill_tries <= 100:
        raise ConfigError(f"--backfill-tries {ns.backfill_tries}: expected 1..100")
    if ns.backfill_shutdown_wait_s < 0:
        raise ConfigError(
            f"--backfill-shutdown-wait-s {ns.backfill_shutdown_wait_s}: expected >= 0"
        )
    if ns.revise_window_s < 0:
        raise ConfigError(f"--revise-window-s {ns.revise_window_s}: expected >= 0 (0: never)")
    return BackfillConfig(
        enabled=not ns.no_backfill,
        after_s=ns.backfill_after_s,
        tries=ns.backfill_tries,
        shutdown_wait_s=ns.backfill_shutdown_wait_s,
        revise_window_s=ns.revise_window_s,
    )


# ---------------------------------------------------------------------------- run


def send_control(
    opts: Any,
    trial: str,
    rover: str,
    action: str,
    *,
    sender: str = "navtest-run",
    wait_s: float = 3.0,
) -> str:
    """Publish one Control for a rover and confirm it took effect.

    A put from a session that has just opened can be lost even when the publisher already
    sees the subscriber, so the same message (same bytes, same time) is sent again until the
    evaluator's live state for the rover shows the action (start: running; stop: not
    running), up to `wait_s`. Repeats are harmless: a start while running and a stop while
    idle change nothing, live and on re-evaluation, and the evaluator drops exact repeats.
    After the confirmation the message goes out once more, for the other subscribers (the
    recorder). Returns "confirmed", "sent" (a
    subscriber was there but no evaluator answered) or "no_subscriber"."""
    import msgpack

    from navtest import keys, schema
    from navtest.zconf import open_session, publisher_fix

    key = keys.control(trial, rover)
    live_key = keys.eval_live(trial, rover)
    session = open_session(opts)
    try:
        pub = publisher_fix(session, key)
        t_end = time.monotonic() + wait_s
        while not pub.matching_status and time.monotonic() < t_end:
            time.sleep(0.02)
        if not pub.matching_status:
            return "no_subscriber"
        payload = schema.Control(
            rover=rover, action=action, t_pub_ns=time.time_ns(), sender=sender
        ).encode()
        time.sleep(0.3)  # let the new session's routes settle before the first put
        next_put = 0.0
        while time.monotonic() < t_end:
            now = time.monotonic()
            if now >= next_put:
                pub.put(payload)
                next_put = now + 1.0
            time.sleep(0.15)
            for reply in session.get(live_key, timeout=0.5):
                if reply.ok is None:
                    continue
                try:
                    state = msgpack.unpackb(reply.ok.payload.to_bytes()).get("state")
                except Exception:
                    continue
                if (action == "start") == (state == "running"):
                    # once more, so other subscribers (the recorder) surely have it too;
                    # the evaluator drops the repeat
                    pub.put(payload)
                    time.sleep(0.2)
                    pub.undeclare()
                    return "confirmed"
        pub.undeclare()
        return "sent"
    finally:
        session.close()


def _cmd_run(ns: argparse.Namespace) -> int:
    from navtest.keys import control

    trial = trial_name_arg(ns.trial)
    key = control(trial, ns.rover)
    outcome = send_control(
        options_from_args(ns), trial, ns.rover, ns.action, sender=ns.sender, wait_s=ns.wait
    )
    if outcome == "no_subscriber":
        print(
            f"navtest run: error: no evaluator subscribed to {key} within {ns.wait:g} s; "
            "nothing was sent",
            file=sys.stderr,
        )
        return 1
    if outcome == "sent":
        print(
            f"navtest run: warning: {ns.action} sent on {key}, but no evaluator confirmed it "
            f"within {ns.wait:g} s",
            file=sys.stderr,
        )
        return 1
    print(f"navtest run: {ns.action} confirmed for rover {ns.rover} on {key}")
    return 0


# ---------------------------------------------------------------------------- record


def _cmd_record(ns: argparse.Namespace) -> int:
    from evaluator.recorder import Recorder, RecorderConfig

    cfg = RecorderConfig(
        trial=trial_name_arg(ns.trial),
        output=Path(ns.output),
        zenoh=options_from_args(ns),
        compression=ns.compression,
        chunk_size=ns.chunk_kib * 1024,
        flush_s=ns.flush_s,
        rotate_bytes=int(ns.rotate_mb * 1024 * 1024) if ns.rotate_mb else None,
        rotate_s=ns.rotate_min * 60.0 if ns.rotate_min else None,
        location_fix=not ns.no_location_fix,
        resume_window_s=ns.resume_window_min * 60.0,
    )
    if not 0 < ns.resume_window_min <= 1e6:
        raise ConfigError(f"--resume-window-min {ns.resume_window_min}: expected minutes > 0")
    if ns.no_backfill:
        cfg.backfill = None
    rec = Recorder(cfg)
    _install_signals(rec.stop)
    rc = rec.run()
    print(
        f"navtest record: {rec.messages} messages in {', '.join(str(p) for p in rec.files)}",
        file=sys.stderr,
    )
    return rc


# ---------------------------------------------------------------------------- replay


def _cmd_replay(ns: argparse.Namespace) -> int:
    from evaluator.replay import ReplayConfig, replay

    if ns.rate < 0:
        raise ConfigError(f"--rate {ns.rate}: expected >= 0 (0 = as fast as possible)")
    cfg = ReplayConfig(
        paths=[Path(p) for p in ns.recording],
        zenoh=options_from_args(ns),
        rate=ns.rate,
        trial=ns.trial,
        include_eval=ns.include_eval,
        wait_s=ns.wait,
    )
    st = replay(cfg)
    print(
        f"navtest replay: {st.published} messages republished in {st.wall_s:.1f} s "
        f"({st.skipped} skipped)",
        file=sys.stderr,
    )
    return 0


# ---------------------------------------------------------------------------- registration


def register(sub: Subcommands) -> None:
    """Add `evaluator`, `run`, `record` and `replay` to the `navtest` parser."""
    p = add_command(
        sub,
        "evaluator",
        _cmd_evaluator,
        help="live evaluator: metrics of every rover while it drives, final reports",
        description="Subscribe to every rover of the trial (one wildcard subscription), "
        "segment runs (control messages or automatically), publish live metrics on "
        "navtest/<trial>/eval/<rover>/live at >= 2 Hz, final reports on .../final (and "
        "--out DIR), answer `get` on navtest/<trial>/eval/**.",
    )
    _trial_arg(p, True)
    p.add_argument(
        "--path",
        metavar="FILE[#FEATURE]",
        help="instead of a trial file: the rovers of --path-rover drive this planned path "
        "(origin its first vertex; --trial then only names the trial)",
    )
    p.add_argument(
        "--path-rover", action="append", default=[], metavar="ID", help="with --path (default r1)"
    )
    p.add_argument("--id", default="eval1", help="this evaluator's id (status key; default eval1)")
    p.add_argument(
        "--rovers",
        default="*",
        metavar="KEYEXPR",
        help="which rovers this process evaluates: a rover-id chunk in Zenoh key-expression "
        "syntax (e.g. 'a$*' for ids starting with a) or a whole key expression; several "
        "evaluators share a trial's rovers this way (default: all)",
    )
    p.add_argument("--out", default=None, metavar="DIR", help="write each run's report here")
    p.add_argument(
        "--state",
        default=None,
        metavar="FILE",
        help="keep the open runs here; started again after a crash with the same command line, "
        "the evaluator resumes them (their fixes come back from the rovers' journals)",
    )
    p.add_argument(
        "--runs",
        choices=("auto", "control", "whole"),
        default=None,
        help="override the trial's run mode",
    )
    p.add_argument("--live-hz", type=float, default=2.5, help="live metrics rate per rover")
    p.add_argument(
        "--reorder-s",
        type=float,
        default=1.0,
        help="how long a fix after a sequence gap waits for the missing ones (s)",
    )
    p.add_argument(
        "--grace-s",
        type=float,
        default=2.0,
        help="how long a control waits for the rover's fixes to pass its time (s)",
    )
    p.add_argument(
        "--ignore-unknown",
        action="store_true",
        help="list rovers the trial does not name, but do not evaluate them",
    )
    # (defaults None: EvaluatorConfig's own apply; evaluator.live is not imported to build
    # the parser)
    b = p.add_argument_group(
        "bounds on what any peer may send (each refusal is counted in the status's rejects)"
    )
    b.add_argument(
        "--max-ahead-s",
        type=float,
        default=None,
        metavar="S",
        help="refuse a fix whose GNSS time is this far ahead of this machine's clock "
        "(time_future; default one day)",
    )
    b.add_argument(
        "--max-behind-s",
        type=float,
        default=None,
        metavar="S",
        help="refuse a fix this much older than the rover's newest (time_past; default one day)",
    )
    b.add_argument(
        "--max-unknown-rovers",
        type=int,
        default=None,
        metavar="N",
        help="track at most this many rovers the trial does not list "
        "(unknown_rover_cap; default 256)",
    )
    b.add_argument(
        "--max-payload-bytes",
        type=int,
        default=None,
        metavar="N",
        help="refuse larger fix and control payloads undecoded (payload_too_large; default 1 MiB)",
    )
    b.add_argument(
        "--control-rate-hz",
        type=float,
        default=None,
        metavar="HZ",
        help="handle at most this many controls a second, a tenth of it per rover "
        "(control_rate; default 50)",
    )
    g = p.add_argument_group("journal backfill and revised finals")
    g.add_argument(
        "--no-backfill",
        action="store_true",
        help="do not ask rovers (navtest/<trial>/rover/<id>/journal) for fixes lost in seq gaps",
    )
    g.add_argument(
        "--backfill-after-s",
        type=float,
        default=1.0,
        metavar="S",
        help="ask for a gap still open this long after the reorder window (default 1 s)",
    )
    g.add_argument(
        "--backfill-tries",
        type=int,
        default=8,
        metavar="N",
        help="requests per gap (back-off 1, 2, 4 s ...) before it is given up (default 8, "
        "about 2 minutes)",
    )
    g.add_argument(
        "--backfill-shutdown-wait-s",
        type=float,
        default=30.0,
        metavar="S",
        help="on stop, wait at most this long for fixes the rovers' journals are still "
        "sending before the finals are written (default 30 s)",
    )
    g.add_argument(
        "--revise-window-s",
        type=float,
        default=300.0,
        metavar="S",
        help="keep a finished run's fixes this long: late fixes in its span (a backfill) "
        "publish a revised final (revision 1, 2, ...); later ones are only counted "
        "(default 300; 0: never revise)",
    )
    add_zenoh_args(p)

    p = add_command(
        sub,
        "run",
        _cmd_run,
        help="start or stop a rover's run (control message to the evaluator)",
        description="Publish a run control (navtest/<trial>/control/<rover>).",
    )
    p.add_argument("action", choices=("start", "stop"))
    p.add_argument("--rover", required=True, help="rover id")
    _trial_arg(p, False)
    p.add_argument("--sender", default="navtest-run", help="who asks (logged)")
    p.add_argument(
        "--wait",
        type=float,
        default=5.0,
        help="seconds to wait for the evaluator to confirm (default 5)",
    )
    add_zenoh_args(p)

    p = add_command(
        sub,
        "record",
        _cmd_record,
        help="record every sample of a trial to MCAP",
        description="Record everything on navtest/<trial>/** into MCAP (one channel per key, "
        "msgpack with schemas, plus a Foxglove LocationFix channel per rover). Chunks are "
        "flushed every --flush-s so a crash loses at most that much.",
    )
    _trial_arg(p, False)
    p.add_argument("-o", "--output", required=True, metavar="FILE.mcap")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    p.add_argument("--chunk-kib", type=int, default=256, help="chunk size (KiB)")
    p.add_argument("--flush-s", type=float, default=1.0, help="close a chunk at least this often")
    p.add_argument(
        "--rotate-mb", type=float, default=None, help="start a new file after this many MB"
    )
    p.add_argument(
        "--rotate-min", type=float, default=None, help="start a new file after this many minutes"
    )
    p.add_argument(
        "--no-location-fix", action="store_true", help="no Foxglove LocationFix channels"
    )
    p.add_argument(
        "--no-backfill",
        action="store_true",
        help="do not ask the rovers' journals for fixes missing from the recording (seq gaps, "
        "and the time since the last fix of the earlier files of this output name)",
    )
    p.add_argument(
        "--resume-window-min",
        type=float,
        default=60.0,
        help="started again, read this many minutes of the earlier files (before their last "
        "chunk) for each rover's last fix and the gaps to ask for (default 60; older chunks "
        "are passed over, so a restart after days of recording stays quick)",
    )
    add_zenoh_args(p)

    p = add_command(
        sub,
        "replay",
        _cmd_replay,
        help="republish a recording onto Zenoh at its recorded pace (or faster)",
        description="Republish the messages of a recording (payloads unchanged) on their keys "
        "at recorded pace x --rate; the evaluator's own output (eval/**, evaluator/**) is left "
        "out unless --include-eval.",
    )
    p.add_argument("recording", nargs="+", metavar="FILE.mcap")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (0: as fast as possible)")
    p.add_argument(
        "--trial", default=None, help="republish under this trial name instead of the recorded one"
    )
    p.add_argument("--include-eval", action="store_true", help="also republish eval/** messages")
    p.add_argument(
        "--wait", type=float, default=2.0, help="seconds to wait for a subscriber before starting"
    )
    add_zenoh_args(p)
