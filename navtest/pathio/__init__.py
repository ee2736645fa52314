"""Planned paths from mission, map and field files: bytes in, named WGS84 features out, and
the trial's path or static target from one of them (in the trial's ENU frame).

Formats, found from the content (one module each): GeoJSON (`geojson`), KML (`kml`), GPX
(`gpx`), QGroundControl `.plan` (`qgc_plan`), `QGC WPL 110` waypoint lists (`qgc_wpl`),
AgOpenGPS field folders (`agopengps`), CSV of lat/lon vertices (`csvpath`). See
docs/inputs.md. Every error is a PathFileError (a TrialError) naming the file, the feature
and what is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from navtest.frame import LocalFrame, Origin
from navtest.pathio import agopengps, csvpath, geojson, gpx, kml, qgc_plan, qgc_wpl
from navtest.pathio.base import Feature, PathFileError
from navtest.trial import (
    LinePath,
    PathSpec,
    Point,
    PolygonPath,
    PolylinePath,
    RoverSpec,
    Trial,
    valid_id,
)

__all__ = [
    "Feature",
    "PathFileError",
    "detect_path_format",
    "path_spec",
    "read_path_file",
    "select_feature",
    "split_path_arg",
    "static_target",
    "trial_from_path",
]

#: a path file larger than this is refused (the largest real ones are a few MB)
MAX_BYTES = 256 << 20
FORMATS = ("geojson", "kml", "gpx", "qgc_plan", "qgc_wpl", "agopengps", "csv")
PATH_KINDS = ("line", "polyline", "polygon")


def detect_path_format(path: Path, data: bytes | None = None) -> str:
    """The format of a path file (one of FORMATS), found from the content; raises
    PathFileError when it is none of them."""
    if agopengps.folder_of(path) is not None and (
        path.is_dir() or path.name in ("Field.txt", "TrackLines.txt", "Boundary.txt")
    ):
        return "agopengps"
    if path.is_dir():
        raise PathFileError(f"{path}: a folder, but not an AgOpenGPS field (no Field.txt)")
    if data is None:
        data = _read_bytes(path)
    head = data[:4096].lstrip(b"\xef\xbb\xbf \t\r\n")
    if head.startswith(b"{"):
        doc = _json(data, path)
        if qgc_plan.looks_like(doc):
            return "qgc_plan"
        if geojson.looks_like(doc):
            return "geojson"
        raise PathFileError(f"{path}: JSON, but neither GeoJSON nor a QGroundControl plan")
    if head.startswith(b"<"):
        root = kml.parse_xml(data, str(path))
        tag = kml._local(root.tag)
        if tag == "kml":
            return "kml"
        if tag == "gpx":
            return "gpx"
        raise PathFileError(f"{path}: XML with root <{tag}>, expected <kml> or <gpx>")
    text = data.decode("utf-8", "replace")
    if qgc_wpl.looks_like(text):
        return "qgc_wpl"
    if csvpath.looks_like(text):
        return "csv"
    raise PathFileError(
        f"{path}: not a path file: expected GeoJSON, KML, GPX, a QGC .plan, QGC WPL 110, an "
        "AgOpenGPS field folder or a CSV with lat and lon columns"
    )


def _read_bytes(path: Path) -> bytes:
    try:
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise PathFileError(f"{path}: {size} bytes: larger than the {MAX_BYTES} a path may be")
        return path.read_bytes()
    except OSError as e:
        raise PathFileError(f"{path}: cannot read path file: {e.strerror or e}") from None


def _json(data: bytes, path: Path) -> object:
    try:
        return json.loads(data.decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise PathFileError(f"{path}: invalid JSON: {e}") from None


def read_path_file(path: str | Path) -> tuple[str, list[Feature]]:
    """(format, features in file order) of a path file or AgOpenGPS field folder."""
    p = Path(path)
    try:
        if not p.exists():
            raise PathFileError(f"{p}: no such path file")
        if not (p.is_file() or p.is_dir()):
            raise PathFileError(f"{p}: not a regular file or a folder")
        fmt = detect_path_format(p)
    except (OSError, ValueError) as e:  # a name too long, with a NUL byte, ...
        raise PathFileError(f"{str(p)[:200]}: cannot open path file: {e}") from None
    src = str(p)
    try:
        if fmt == "agopengps":
            folder = agopengps.folder_of(p)
            assert folder is not None
            return fmt, agopengps.read(folder)
        data = _read_bytes(p)
        if fmt in ("qgc_plan", "geojson"):
            doc = _json(data, p)
            return fmt, (qgc_plan.read(doc, src) if fmt == "qgc_plan" else geojson.read(doc, src))
        if fmt == "kml":
            return fmt, kml.read(kml.parse_xml(data, src), src)
        text = data.decode("utf-8", "replace")
        if fmt == "gpx":
            return fmt, gpx.read(text, src)
        if fmt == "qgc_wpl":
            return fmt, qgc_wpl.read(text, src)
        return fmt, csvpath.read(text, src)
    except RecursionError:
        raise PathFileError(f"{p}: nested too deeply to read") from None
    except OSError as e:
        raise PathFileError(f"{p}: cannot read path file: {e.strerror or e}") from None


def _describe(features: list[Feature]) -> str:
    shown = ", ".join(f"{f.label(i)} ({f.geometry})" for i, f in enumerate(features[:12]))
    more = f", ... ({len(features)} in all)" if len(features) > 12 else ""
    return shown + more if features else "none"


def select_feature(
    features: list[Feature], feature: str | int | None, want: tuple[str, ...], source: str
) -> tuple[int, Feature]:
    """(index, feature) picked by name (the first of that name), by 0-based index, or, when
    `feature` is None, the first whose geometry is in `want`."""
    if feature is None:
        for i, f in enumerate(features):
            if f.geometry in want:
                return i, f
        raise PathFileError(
            f"{source}: no usable geometry: no {' or '.join(want)} in the file "
            f"(features: {_describe(features)})"
        )
    if isinstance(feature, bool) or not isinstance(feature, str | int):
        raise PathFileError(f"{source}: feature {feature!r}: expected a name or an index")
    if isinstance(feature, int):
        if not 0 <= feature < len(features):
            raise PathFileError(
                f"{source}: feature {feature}: no such index; the file has {len(features)} "
                f"features (0..{len(features) - 1}): {_describe(features)}"
            )
        i = feature
    else:
        idx = [i for i, f in enumerate(features) if f.name == feature]
        if not idx:
            raise PathFileError(
                f"{source}: feature {feature!r}: no feature of that name; features: "
                f"{_describe(features)} (give feature = NAME or INDEX)"
            )
        i = idx[0]
    f = features[i]
    if f.geometry not in want:
        raise PathFileError(
            f"{source}: feature {f.label(i)}: is a {f.geometry}, expected a {' or '.join(want)}"
        )
    return i, f


def _enu_distinct(f: Feature, frame: LocalFrame) -> list[Point]:
    """The feature's vertices in the frame's ENU metres, consecutive repeats (in the file's
    degrees) dropped. pyproj's topocentric transform goes through ECEF, so a path far from
    the origin or across the antimeridian keeps its true shape."""
    lat, lon = f.lat_deg, f.lon_deg
    keep = np.ones(lat.shape, dtype=bool)
    keep[1:] = (lat[1:] != lat[:-1]) | (np.mod(lon[1:] - lon[:-1], 360.0) != 0.0)
    e, n, _u = frame.to_enu(lat[keep], lon[keep], None)
    return [(float(a), float(b)) for a, b in zip(e, n, strict=True)]


def path_spec(
    path: str | Path,
    frame: LocalFrame,
    *,
    feature: str | int | None = None,
    kind: str | None = None,
    closed: bool | None = None,
) -> PathSpec:
    """The planned path from one feature of a path file, in `frame`'s ENU metres.

    What the file implies: a polygon is a "polygon" path, an AgOpenGPS AB line a "line", any
    other line a "polyline" (closed when its last vertex repeats its first). `kind` and
    `closed` override it: kind "line" is the straight line from the first vertex to the last.
    """
    _fmt, feats = read_path_file(path)
    src = str(path)
    i, f = select_feature(feats, feature, ("line", "polygon"), src)
    where = f"{src}: feature {f.label(i)}"
    pts = _enu_distinct(f, frame)
    ring = len(pts) > 2 and pts[0] == pts[-1]
    if ring:
        pts = pts[:-1]
    if len(set(pts)) < 2:
        raise PathFileError(
            f"{where}: fewer than two distinct vertices ({len(set(pts))}): not a path"
        )
    if kind is None:
        kind = "line" if f.ab_line else ("polygon" if f.geometry == "polygon" else "polyline")
        if kind == "polygon" and closed is False:
            kind = "polyline"
    if kind not in PATH_KINDS:
        raise PathFileError(f"{where}: kind {kind!r}: expected one of {', '.join(PATH_KINDS)}")
    if kind == "line":
        if pts[0] == pts[-1]:
            raise PathFileError(f"{where}: kind 'line': first and last vertex are the same point")
        return LinePath(pts[0], pts[-1])
    if kind == "polygon":
        if len(pts) < 3:
            raise PathFileError(
                f"{where}: kind 'polygon': needs 3 distinct vertices, has {len(pts)}"
            )
        return PolygonPath(tuple(pts))
    is_closed = (ring or f.geometry == "polygon") if closed is None else closed
    return PolylinePath(tuple(pts), is_closed)


def static_target(
    path: str | Path, frame: LocalFrame, *, feature: str | int | None = None
) -> Point:
    """ENU metres of a point feature of a path file (a static test's target)."""
    _fmt, feats = read_path_file(path)
    _i, f = select_feature(feats, feature, ("point",), str(path))
    e, n, _u = frame.to_enu(f.lat_deg[:1], f.lon_deg[:1], None)
    return (float(e[0]), float(n[0]))


def split_path_arg(arg: str) -> tuple[Path, str | int | None]:
    """`FILE[#FEATURE]` -> (file, feature): a name, or an index when all digits. A file
    whose own name holds '#' is taken whole when it exists."""
    p = Path(arg)
    if p.exists() or "#" not in arg:
        return p, None
    file, _sep, feat = arg.rpartition("#")
    if not feat:
        return Path(file), None
    return Path(file), int(feat) if feat.isdigit() else feat


def trial_from_path(
    arg: str,
    rover_ids: list[str],
    *,
    name: str | None = None,
    min_quality: str = "rtk_fixed",
) -> Trial:
    """A trial with every rover driving the path of `arg` (`FILE[#FEATURE]`): the origin is
    the feature's first vertex (height 0), the name `name` or the file's stem made an id."""
    file, feature = split_path_arg(arg)
    _fmt, feats = read_path_file(file)
    _i, f = select_feature(feats, feature, ("line", "polygon"), str(file))
    origin = Origin(float(f.lat_deg[0]), float(f.lon_deg[0]), 0.0)
    spec = path_spec(file, LocalFrame(origin), feature=feature)
    for rid in rover_ids:
        if not valid_id(rid):
            raise PathFileError(
                f"rover id {rid!r}: expected 1-64 letters, digits, '_', '-', '.' "
                "(starting with a letter or digit)"
            )
    if name is None:
        stem = "".join(ch if ch.isalnum() or ch in "_-." else "_" for ch in file.stem)
        name = stem.lstrip("_-.")[:64] or "path"
    if not valid_id(name):
        raise PathFileError(f"trial name {name!r}: expected letters, digits, '_', '-', '.'")
    rovers = tuple(RoverSpec(rid, path=spec) for rid in dict.fromkeys(rover_ids))
    return Trial(name, origin, min_quality, None, rovers, source=f"{file} (--path)")
