"""`navtest evaluate` (offline evaluation of logs and recordings) and `navtest ape` (evo-style
absolute pose error of a TUM estimate against a TUM reference). Thin wrappers over
evaluator.offline and evaluator.ape."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from navtest.cliargs import Subcommands, add_command


def register(sub: Subcommands) -> None:
    """Add `navtest evaluate` and `navtest ape` to the `navtest` parser."""
    p = add_command(
        sub,
        "evaluate",
        _evaluate,
        help="evaluate receiver logs or an MCAP recording against the trial's planned paths",
        description=(
            "Evaluate each rover's fixes against its planned path (or static target) and print "
            "the paper's metrics. Inputs: --log ROVER=FILE (NMEA, UBX, mixed NMEA/UBX/RTCM3, "
            "CSV, TUM or a ROS bag; format found from the content) and/or MCAP recordings. "
            "Paths: --trial TRIAL.toml, or --path FILE for one planned path for every rover. Malformed input "
            "is counted per file and reason (stderr and the JSON 'input' section)."
        ),
    )
    p.add_argument("recordings", nargs="*", metavar="FILE.mcap", help="MCAP recordings or journals")
    p.add_argument(
        "--trial", metavar="TRIAL.toml", help='trial file, or "demo" for the embedded demo trial'
    )
    p.add_argument(
        "--path",
        metavar="FILE[#FEATURE]",
        help="instead of --trial: every --log rover drives this planned path (GeoJSON, KML, "
        "GPX, QGC .plan or WPL, AgOpenGPS field, lat/lon CSV; FEATURE a name or 0-based "
        "index); the origin is its first vertex, min_quality rtk_fixed",
    )
    p.add_argument(
        "--topic",
        metavar="NAME",
        help="the NavSatFix / LocationFix topic of ROS bag logs (needed when a bag has several)",
    )
    p.add_argument(
        "--log",
        action="append",
        default=[],
        metavar="ROVER=FILE",
        help="a receiver log of one rover (repeatable)",
    )
    p.add_argument(
        "--ros-gbas-quality",
        choices=("rtk_fixed", "rtk_float", "dgps"),
        help="quality of a ROS NavSatFix STATUS_GBAS_FIX (RTK fixed or float: NavSatFix "
        "cannot tell; default: the trial's ros_gbas_quality, else rtk_float)",
    )
    p.add_argument("--json", metavar="OUT.json", help="write the report JSON here")
    p.add_argument("--out", metavar="DIR", help="write report.json, report.md and figures here")
    p.add_argument(
        "--min-quality",
        choices=("rtk_fixed", "rtk_float", "dgps", "single"),
        help="use fixes at or above this solution type (default: the trial's min_quality)",
    )
    p.add_argument(
        "--bin-width", type=float, metavar="M", help="error distribution bin width in metres"
    )
    p.add_argument(
        "--split",
        metavar="MODE",
        help="whole (each log one run), auto (the automatic run rule), or time windows "
        "START/END[,START/END...] in ISO 8601 UTC or Unix seconds (default: whole, or auto "
        "when the trial file sets [runs] mode = 'auto')",
    )
    p.add_argument("--markdown", action="store_true", help="print the Markdown report instead")

    a = add_command(
        sub,
        "ape",
        _ape,
        help="absolute pose error (translation) of a TUM estimate against a TUM reference",
        description=(
            "evo-style APE: poses associated by nearest timestamp (max difference 0.01 s), no "
            "alignment unless --align; prints and writes {'stats': {rmse, mean, median, std, min, "
            "max}} (std is the population std, as evo's). Lat/lon TUM files (header "
            "'# timestamp lat lon h' or --latlon) are converted to ENU about the reference's "
            "first point."
        ),
    )
    a.add_argument("ref", metavar="REF.tum")
    a.add_argument("est", metavar="EST.tum")
    a.add_argument("--json", metavar="OUT.json", help="write the result JSON here")
    a.add_argument("--latlon", action="store_true", help="both files hold lat_deg lon_deg h_m")
    a.add_argument("--align", "-a", action="store_true", help="Umeyama SE(3) alignment first")
    a.add_argument(
        "--correct-scale",
        "-s",
        action="store_true",
        help="with --align: also fit the scale (Sim(3))",
    )
    a.add_argument(
        "--t-max-diff", type=float, default=0.01, metavar="S", help="max timestamp difference (s)"
    )
    a.add_argument("--t-offset", type=float, default=0.0, metavar="S", help="add to EST times (s)")


def _evaluate(ns: argparse.Namespace) -> int:
    from evaluator.offline import evaluate_inputs, input_error_lines, parse_log_arg, parse_split
    from evaluator.report import render_markdown, summary_text, write_json, write_report
    from navtest.errors import ConfigError
    from navtest.trial import require_trial

    logs = [parse_log_arg(x) for x in ns.log]
    if not logs and not ns.recordings:
        raise ConfigError("nothing to evaluate: give --log ROVER=FILE and/or FILE.mcap")
    if (ns.trial is None) == (ns.path is None):
        raise ConfigError("give the planned paths: --trial TRIAL.toml or --path FILE[#FEATURE]")
    if ns.path is not None:
        from navtest.pathio import trial_from_path

        if ns.recordings:
            raise ConfigError("--path evaluates --log files; give recordings with --trial")
        trial = trial_from_path(ns.path, [r for r, _p in logs])
    else:
        trial = require_trial(ns.trial, "navtest evaluate")
    if ns.ros_gbas_quality:
        import dataclasses

        trial = dataclasses.replace(
            trial, ros=dataclasses.replace(trial.ros, gbas_quality=ns.ros_gbas_quality)
        )
    split = parse_split(ns.split) if ns.split else None
    report = evaluate_inputs(
        trial,
        logs,
        [Path(r) for r in ns.recordings],
        split=split,
        min_quality=ns.min_quality,
        bin_width_m=ns.bin_width,
        series=bool(ns.out),
        topic=ns.topic,
    )
    for line in input_error_lines(report):
        print(f"navtest evaluate: {line}", file=sys.stderr)
    for note in report.get("notes", []):
        print(f"navtest evaluate: note: {note}", file=sys.stderr)
    if ns.out:
        write_report(report, Path(ns.out))
    if ns.json:
        write_json(report, Path(ns.json))
    print(render_markdown(report) if ns.markdown else summary_text(report))
    return 0


def _ape(ns: argparse.Namespace) -> int:
    import json

    from evaluator.ape import ape_files, format_stats

    result = ape_files(
        Path(ns.ref),
        Path(ns.est),
        latlon=True if ns.latlon else None,
        align=ns.align,
        correct_scale=ns.correct_scale,
        max_diff_s=ns.t_max_diff,
        offset_s=ns.t_offset,
    )
    print(format_stats(result))
    if ns.json:
        Path(ns.json).write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    return 0
