"""Offline evaluation: receiver logs and recordings in, a trial report out (`navtest evaluate`).

Library functions only; `evaluator/offline_cli.py` is the thin command-line wrapper.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import decimal
import math
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evaluator.report import Split, build_report
from navtest.errors import ConfigError, NavtestError, SourceError
from navtest.fixes import FixArray
from navtest.logio.report import read_input_bytes
from navtest.recording.convention import MAGIC
from navtest.trial import Trial


def parse_log_arg(arg: str) -> tuple[str, Path]:
    """`ROVER=FILE` -> (rover id, path); raises ConfigError naming the argument."""
    rover, sep, path = arg.partition("=")
    if not sep or not rover or not path:
        raise ConfigError(f"--log {arg!r}: expected ROVER=FILE (e.g. --log r1=rover1.nmea)")
    return rover, Path(path)


def _time_ns(text: str, what: str) -> int:
    """ISO 8601 (UTC unless an offset is given) or Unix seconds -> ns since the epoch."""
    try:
        # Decimal keeps nanoseconds exact (a float of 1.7e9 s holds ~0.2 us)
        v = decimal.Decimal(text)
        if v.is_finite():
            return int(v * 1_000_000_000)
    except decimal.InvalidOperation:
        pass
    try:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError as e:
        raise ConfigError(
            f"--split: {what} {text!r} is neither Unix seconds nor an ISO 8601 time"
        ) from e
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.UTC)
    d = t - dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
    return (d.days * 86_400 + d.seconds) * 1_000_000_000 + d.microseconds * 1000


def parse_split(text: str) -> Split:
    """`whole`, `auto`, or comma-separated time windows `START/END` (ISO 8601 or Unix s)."""
    if text in ("whole", "auto"):
        return text
    windows: list[tuple[int, int]] = []
    for part in text.split(","):
        a, sep, b = part.strip().partition("/")
        if not sep:
            raise ConfigError(
                f"--split {text!r}: expected whole, auto, or windows START/END[,START/END...] "
                "(ISO 8601 UTC or Unix seconds)"
            )
        ta, tb = _time_ns(a.strip(), "start"), _time_ns(b.strip(), "end")
        if tb <= ta:
            raise ConfigError(f"--split window {part.strip()!r}: end is not after start")
        windows.append((ta, tb))
    return windows


def default_split(trial: Trial) -> tuple[Split, list[str]]:
    """Offline each log is one run unless the trial FILE itself sets `[runs] mode = "auto"`
    (the parsed Trial defaults to auto for the live service even when the file says nothing)."""
    notes: list[str] = []
    src = Path(trial.source)
    mode = None
    if src.is_file():
        try:
            data = tomllib.loads(src.read_text("utf-8"))
            runs = data.get("runs")
            if isinstance(runs, dict):
                mode = runs.get("mode")
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            mode = None
    if mode == "auto":
        return "auto", notes
    if mode == "control":
        notes.append("trial runs.mode is 'control': offline each log is evaluated as one run")
    return "whole", notes


def _is_mcap(path: Path) -> bool:
    return read_input_bytes(path, len(MAGIC)) == MAGIC


def read_input(path: Path, trial: Trial, topic: str | None = None) -> tuple[FixArray, Any]:
    """One receiver log or ROS bag (format found from the content) -> (fixes, InputReport).
    `topic`: a bag's NavSatFix / LocationFix topic (needed when it has several)."""
    from navtest.logio.rosbag import is_bag, read_bag

    if is_bag(path):
        return read_bag(path, topic=topic, options=trial.ros)
    if not path.is_file():
        raise SourceError(f"{path}: no such file")
    try:
        from navtest.logio import read_log
    except ImportError as e:
        raise NavtestError(
            f"{path}: the log readers (navtest.logio.read_log) are not available"
        ) from e
    fixes, rep = read_log(path, frame=trial.frame())
    return fixes, rep


def read_recording_items(path: Path) -> list[tuple[str, FixArray, Any]]:
    """An MCAP recording or rover journal -> (rover, fixes, input report) per rover."""
    try:
        from navtest import recording
        from navtest.logio import InputReport
    except ImportError as e:
        raise NavtestError(f"{path}: MCAP reading (navtest.recording) is not available") from e
    fixes_by_rover = recording.read_fixes(path)
    items: list[tuple[str, FixArray, Any]] = []
    for rover, fx in sorted(fixes_by_rover.items()):
        inp = InputReport(
            source=str(path),
            format="mcap",
            bytes_total=path.stat().st_size,
            epochs=len(fx),
            messages={"fix": len(fx)},
        )
        items.append((rover, fx, inp))
    return items


def evaluate_inputs(
    trial: Trial,
    logs: Sequence[tuple[str, Path]] = (),
    recordings: Sequence[Path] = (),
    *,
    split: Split | None = None,
    min_quality: str | None = None,
    bin_width_m: float | None = None,
    series: bool = True,
    topic: str | None = None,
) -> dict[str, Any]:
    """Read every log (`(rover, path)`) and recording and build the trial report.
    `topic`: the fix topic of ROS bag logs (see navtest.logio.rosbag).

    `split` None means the default (`default_split`). Malformed input is counted per file and
    reason in report["input"]; raises NavtestError only for unreadable files.
    """
    if bin_width_m is not None and not (bin_width_m > 0 and math.isfinite(bin_width_m)):
        raise ConfigError(f"--bin-width {bin_width_m}: expected a positive number of metres")
    notes: list[str] = []
    explicit_split = split is not None
    if split is None:
        split, notes = default_split(trial)
    items: list[tuple[str, FixArray, Any]] = []
    recorded: list[dict[str, Any]] = []
    for rec in recordings:
        if not rec.is_file():
            raise SourceError(f"{rec}: no such file")
        if not _is_mcap(rec):
            raise SourceError(
                f"{rec}: not an MCAP recording (no MCAP magic); give receiver logs as --log ROVER=FILE"
            )
        sub = None if explicit_split else _recording_as_live(rec, trial, min_quality, bin_width_m)
        if sub is None:
            items += read_recording_items(rec)
        else:
            recorded.append(sub)
    from navtest.logio.rosbag import is_bag

    for rover, path in logs:
        if path.is_file() and _is_mcap(path) and not is_bag(path):
            # a rover's journal given as --log: its fixes of that rover (or of its only rover)
            got = read_recording_items(path)
            mine = [it for it in got if it[0] == rover]
            if not mine and len(got) == 1:
                mine = [(rover, got[0][1], got[0][2])]
            if not mine:
                found = ", ".join(r for r, _f, _i in got) or "none"
                raise SourceError(
                    f"--log {rover}={path}: no fixes of rover {rover!r} (found: {found})"
                )
            items += mine
            continue
        fx, inp = read_input(path, trial, topic)
        items.append((rover, fx, inp))
    report = build_report(
        trial, items, split=split, min_quality=min_quality, bin_width_m=bin_width_m, series=series
    )
    for sub in recorded:
        # runs of a recording as the live evaluator segmented them (controls included)
        report["runs"] += sub.get("runs", [])
        report["static"] += sub.get("static", [])
        report["input"] += sub.get("input", [])
        report["notes"] += sub.get("notes", [])
    report["split"] = split if isinstance(split, str) else [list(w) for w in split]
    if recorded:
        report["split"] = (
            "as recorded (live run rules and control messages)"
            if not items
            else f"{report['split']} for logs; as recorded for recordings"
        )
    report["notes"] = notes + report["notes"]
    return report


def _recording_as_live(
    path: Path, trial: Trial, min_quality: str | None, bin_width_m: float | None
) -> dict[str, Any] | None:
    """Report of a recording with the live evaluator's run segmentation (recorded control
    messages, automatic rule), or None when that part of navtest is not installed."""
    try:
        from evaluator.live_runs import evaluate_recording
        from navtest.recording import read_recording
    except ImportError:
        return None
    eff = dataclasses.replace(
        trial,
        min_quality=min_quality or trial.min_quality,
        bin_width_m=bin_width_m if bin_width_m is not None else trial.bin_width_m,
    )
    rec = read_recording(path)
    out: dict[str, Any] = evaluate_recording(rec, eff)
    return out


def input_error_lines(report: dict[str, Any]) -> list[str]:
    """One line per input file with malformed input: 'ROVER=SOURCE: N reason, ...'."""
    out = []
    for inp in report.get("input", []):
        errs = inp.get("errors") or {}
        if errs:
            parts = ", ".join(f"{v} {k}" for k, v in sorted(errs.items()))
            out.append(f"{inp.get('rover')}={inp.get('source')}: malformed input: {parts}")
    return out
