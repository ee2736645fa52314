"""GPX 1.0/1.1 (read with gpxpy): each track segment, each route and each waypoint is a
feature. Names: the track's or route's <name> (a track of several segments: NAME[i]), the
waypoint's <name>."""

from __future__ import annotations

import gpxpy
import gpxpy.gpx

from navtest.pathio.base import Feature, PathFileError, make_feature


def read(text: str, source: str) -> list[Feature]:
    """Features of a GPX document: tracks' segments, then routes, then waypoints."""
    try:
        doc = gpxpy.parse(text)
    except Exception as e:  # gpxpy raises several kinds on malformed input (not only its own)
        raise PathFileError(f"{source}: invalid GPX: {str(e)[:200]}") from None
    out: list[Feature] = []
    for trk in doc.tracks:
        segs = [s for s in trk.segments if s.points]
        for i, seg in enumerate(segs):
            name = f"{trk.name}[{i}]" if trk.name and len(segs) > 1 else trk.name
            lat = [p.latitude for p in seg.points]
            lon = [p.longitude for p in seg.points]
            out.append(make_feature(source, name, "line", lat, lon))
    for rte in doc.routes:
        if rte.points:
            lat = [p.latitude for p in rte.points]
            lon = [p.longitude for p in rte.points]
            out.append(make_feature(source, rte.name, "line", lat, lon))
    for w in doc.waypoints:
        out.append(make_feature(source, w.name, "point", [w.latitude], [w.longitude]))
    return out
