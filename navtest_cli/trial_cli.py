"""`navtest trial new` (a commented trial file from a planned-path file) and `navtest trial
teach` (a reference drive's log becomes a planned path, GeoJSON)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from navtest.cliargs import Subcommands, add_actions, add_command

F64 = npt.NDArray[np.float64]


def register(sub: Subcommands) -> None:
    """Add `navtest trial new` and `navtest trial teach` to the `navtest` parser."""
    p = sub.add_parser(
        "trial",
        help="write a trial file from a path file, or a planned path from a reference drive",
        description="Trial files without hand-written ENU vertices: `new` writes an editable "
        "trial file whose rovers drive a path from a mission, map or field file; `teach` turns "
        "a carefully driven log into a planned path (GeoJSON).",
    )
    tsub = add_actions(p, "trial_command")
    n = add_command(
        tsub,
        "new",
        _new,
        help="write a commented trial file whose rovers drive a path file's path",
        description="Write a trial file (TOML) that `navtest evaluate --trial` and the live "
        "evaluator load: origin at the path's first vertex, each rover's path a `file = ...` "
        "reference to FILE (relative to the trial file), comments saying what each key means.",
    )
    n.add_argument(
        "--path",
        required=True,
        metavar="FILE[#FEATURE]",
        help="GeoJSON, KML, GPX, QGC .plan or WPL, AgOpenGPS field folder, lat/lon CSV",
    )
    n.add_argument(
        "--rover",
        action="append",
        default=[],
        metavar="ID",
        help="a rover id (repeatable; default r1)",
    )
    n.add_argument("--name", help="the trial name (default: the path file's stem)")
    n.add_argument("-o", "--output", metavar="TRIAL.toml", help="write here (default: stdout)")
    n.add_argument("--force", action="store_true", help="overwrite an existing output file")
    t = add_command(
        tsub,
        "teach",
        _teach,
        help="turn a reference drive (a receiver log or ROS bag) into a planned path",
        description="The log's used fixes (at or above --min-quality), simplified so that "
        "every fix lies within --tolerance-m of the result (Douglas-Peucker), written as a "
        "GeoJSON LineString, or a Polygon when the drive ends within --close-m of its start.",
    )
    t.add_argument("log", metavar="LOG", help="NMEA, UBX, CSV, TUM (lat/lon) or a ROS bag")
    t.add_argument("-o", "--output", required=True, metavar="PATH.geojson")
    t.add_argument("--tolerance-m", type=float, default=0.02, metavar="M")
    t.add_argument(
        "--min-quality",
        choices=("rtk_fixed", "rtk_float", "dgps", "single"),
        default="rtk_fixed",
        help="use fixes at or above this solution type (default rtk_fixed)",
    )
    t.add_argument(
        "--close-m",
        type=float,
        default=1.0,
        metavar="M",
        help="a drive ending within this of its start is a closed loop (Polygon; default 1)",
    )
    t.add_argument("--topic", metavar="NAME", help="the fix topic of a ROS bag with several")
    t.add_argument("--name", help="the feature's name (default: the log's stem)")
    t.add_argument(
        "--ros-gbas-quality",
        choices=("rtk_fixed", "rtk_float", "dgps"),
        default="rtk_float",
        help="quality of a ROS NavSatFix STATUS_GBAS_FIX (default rtk_float)",
    )


def _toml_str(s: str) -> str:
    return json.dumps(s)  # a JSON string is a valid TOML basic string


def trial_text(path_arg: str, rovers: list[str], out_dir: Path, name: str | None) -> str:
    """The text of a trial file whose rovers drive `path_arg` (see `navtest trial new`)."""
    from navtest.pathio import read_path_file, select_feature, split_path_arg, trial_from_path

    trial = trial_from_path(path_arg, rovers, name=name)
    file, feature = split_path_arg(path_arg)
    fmt, feats = read_path_file(file)
    idx, f = select_feature(feats, feature, ("line", "polygon"), str(file))
    ref = os.path.relpath(file.resolve(), out_dir.resolve())
    if ref.startswith(os.path.join(os.pardir, os.pardir)):
        ref = str(file.resolve())  # far away: absolute is clearer than ../../..
    feat_value = (
        _toml_str(f.name) if f.name and [g.name for g in feats].count(f.name) == 1 else str(idx)
    )
    listing = "; ".join(f"{g.label(i)} {g.geometry}" for i, g in enumerate(feats[:20]))
    if len(feats) > 20:
        listing += f"; ... ({len(feats)} in all)"
    o = trial.origin
    lines = [
        f"# navtest trial file, written by `navtest trial new --path {path_arg}`. Edit freely;",
        '# every key is described in docs/inputs.md and the README\'s "Trial file".',
        "",
        "# The trial's id: in Zenoh key expressions and reports (letters, digits, '_', '-', '.').",
        f"name = {_toml_str(trial.name)}",
        "# Origin of the local East-North-Up frame (WGS84 degrees, ellipsoidal height in m);",
        "# here the path's first vertex. Any point near the trial area will do.",
        f"origin = {{ lat_deg = {o.lat_deg!r}, lon_deg = {o.lon_deg!r}, h_m = 0.0 }}",
        "# Fixes at or above this solution type are used: rtk_fixed | rtk_float | dgps | single.",
        f"min_quality = {_toml_str(trial.min_quality)}",
        "# Error distribution bin width (m); default: chosen from the data.",
        "# bin_width_m = 0.01",
        "# ROS bag logs: what a NavSatFix STATUS_GBAS_FIX counts as (NavSatFix cannot tell RTK",
        "# fixed from float): rtk_fixed | rtk_float | dgps; and/or a horizontal standard",
        "# deviation (m) at or below which a GBAS fix with a known covariance is RTK fixed.",
        '# ros_gbas_quality = "rtk_float"',
        "# ros_fixed_max_std_m = 0.03",
        "",
        "# How runs are cut live: auto (leave the start moving, end at the path end), control",
        "# (start/stop messages) or whole. Offline each log is one run unless mode is auto.",
        "# [runs]",
        '# mode = "auto"',
        '# Defaults derived from each rover\'s path (docs/metrics.md, "Runs"): the start',
        "# radius is 10 % of the path's length within 0.2-2 m; the moving threshold drives",
        "# the path in 200 s, within 0.02-0.2 m/s.",
        "# start_radius_m = 2.0",
        "# moving_speed_mps = 0.2",
    ]
    for r in trial.rovers:
        lines += [
            "",
            "[[rover]]",
            "# The rover's id, as its agent publishes it (navtest rover --id).",
            f"id = {_toml_str(r.id)}",
            *textwrap.wrap(
                f"Its planned path: feature {feat_value} of {ref} ({fmt}; a relative file is "
                f"relative to this file). Features there: {listing}.",
                88,
                initial_indent="# ",
                subsequent_indent="# ",
                break_on_hyphens=False,
            ),
            '# kind = "line" | "polyline" | "polygon" and closed = true | false override what',
            "# the file implies (here: "
            + (r.path.kind if r.path is not None else "?")
            + "). Instead of path: static = { file = ..., feature = ..., capture_radius_m = 1.0 }.",
            f"path = {{ file = {_toml_str(ref)}, feature = {feat_value} }}",
        ]
    return "\n".join(lines) + "\n"


def _new(ns: argparse.Namespace) -> int:
    from navtest.errors import ConfigError
    from navtest.trial import load_trial

    rovers = ns.rover or ["r1"]
    out = Path(ns.output) if ns.output else None
    text = trial_text(ns.path, rovers, out.parent if out else Path.cwd(), ns.name)
    if out is None:
        sys.stdout.write(text)
        return 0
    if out.exists() and not ns.force:
        raise ConfigError(f"{out}: exists; give --force to overwrite it")
    out.write_text(text)
    load_trial(out)  # it must load back
    print(f"navtest trial new: wrote {out} ({len(rovers)} rover(s))", file=sys.stderr)
    return 0


def simplify(x: F64, y: F64, tolerance_m: float) -> npt.NDArray[np.intp]:
    """Indices of the points Douglas-Peucker keeps: every other point lies within
    `tolerance_m` of the segment between the kept points around it (distance to the
    segment, not its line). First and last are always kept."""
    n = x.shape[0]
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        px, py = x[a + 1 : b] - x[a], y[a + 1 : b] - y[a]
        dx, dy = x[b] - x[a], y[b] - y[a]
        l2 = dx * dx + dy * dy
        t = np.clip((px * dx + py * dy) / l2, 0.0, 1.0) if l2 > 0 else np.zeros_like(px)
        d = np.hypot(px - t * dx, py - t * dy)
        i = int(np.argmax(d))
        if d[i] > tolerance_m:
            m = a + 1 + i
            keep[m] = True
            stack += [(a, m), (m, b)]
    return np.flatnonzero(keep)


def _teach(ns: argparse.Namespace) -> int:
    from evaluator.offline import read_input
    from navtest.errors import ConfigError, EvaluationError
    from navtest.frame import LocalFrame, Origin
    from navtest.quality import RANK_BY_NAME, rank_of
    from navtest.trial import RosOptions, Trial

    if not (ns.tolerance_m > 0 and math.isfinite(ns.tolerance_m)):
        raise ConfigError(f"--tolerance-m {ns.tolerance_m}: expected a positive number of metres")
    if not (ns.close_m >= 0 and math.isfinite(ns.close_m)):
        raise ConfigError(f"--close-m {ns.close_m}: expected a number of metres >= 0")
    log = Path(ns.log)
    # (a placeholder trial: its origin matters only for ENU inputs, which teach cannot take)
    probe = Trial("teach", Origin(0.0, 0.0), ros=RosOptions(gbas_quality=ns.ros_gbas_quality))
    fixes, _rep = read_input(log, probe, ns.topic)
    used = (
        (rank_of(fixes.quality) >= RANK_BY_NAME[ns.min_quality])
        & np.isfinite(fixes.lat_deg)
        & np.isfinite(fixes.lon_deg)
    )
    if not used.any():
        raise EvaluationError(
            f"{log}: no fixes at or above {ns.min_quality} ({len(fixes)} fixes in all); "
            "lower --min-quality or drive again with a better fix"
        )
    order = np.argsort(fixes.t_ns[used], kind="stable")
    lat, lon = fixes.lat_deg[used][order], fixes.lon_deg[used][order]
    frame = LocalFrame(Origin(float(lat[0]), float(lon[0]), 0.0))
    e, n, _u = frame.to_enu(lat, lon, None)
    # consecutive repeats (a robot standing still) are one vertex
    move = np.ones(e.shape, dtype=bool)
    move[1:] = (np.diff(e) != 0) | (np.diff(n) != 0)
    e, n, lat, lon = e[move], n[move], lat[move], lon[move]
    if e.shape[0] < 2:
        raise EvaluationError(f"{log}: the used fixes are all at one point: no path to teach")
    length = float(np.sum(np.hypot(np.diff(e), np.diff(n))))
    gap = math.hypot(float(e[-1] - e[0]), float(n[-1] - n[0]))
    closed = gap <= ns.close_m and length > 10.0 * max(gap, ns.close_m) and e.shape[0] >= 4
    if closed:
        # the loop's last leg back to the start is part of the path
        e, n = np.append(e, e[0]), np.append(n, n[0])
        lat, lon = np.append(lat, lat[0]), np.append(lon, lon[0])
    k = simplify(e, n, ns.tolerance_m)
    coords = [[float(lon[i]), float(lat[i])] for i in k]
    if closed and len(coords) < 4:
        closed = False
    geometry: dict[str, Any] = (
        {"type": "Polygon", "coordinates": [coords]}
        if closed
        else {"type": "LineString", "coordinates": coords}
    )
    name = ns.name or log.stem
    doc = {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {
                    "name": name,
                    "source": str(log),
                    "tolerance_m": ns.tolerance_m,
                    "min_quality": ns.min_quality,
                    "fixes_used": int(used.sum()),
                },
                "geometry": geometry,
            }
        ],
    }
    Path(ns.output).write_text(json.dumps(doc, indent=1) + "\n")
    print(
        f"navtest trial teach: wrote {ns.output}: {geometry['type']} '{name}' of "
        f"{len(coords)} vertices from {int(used.sum())} fixes ({length:.1f} m driven, "
        f"tolerance {ns.tolerance_m} m)",
        file=sys.stderr,
    )
    return 0
