"""GeoJSON (RFC 7946): LineString, MultiLineString, Polygon (outer ring), MultiPolygon, Point,
MultiPoint, GeometryCollection; bare geometries, Feature and FeatureCollection. A feature's
name is its `name` property; the parts of a multi-geometry are features of their own, named
NAME[i]. Coordinates are [longitude, latitude(, height)]."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from navtest.pathio.base import Feature, PathFileError, as_float, make_feature

GEOMETRY_TYPES = (
    "Point",
    "MultiPoint",
    "LineString",
    "MultiLineString",
    "Polygon",
    "MultiPolygon",
    "GeometryCollection",
)
TYPES = (*GEOMETRY_TYPES, "Feature", "FeatureCollection")


def looks_like(doc: Any) -> bool:
    """True for a decoded JSON document that is GeoJSON."""
    return isinstance(doc, Mapping) and doc.get("type") in TYPES


def _coords(source: str, name: str | None, pts: Any, what: str) -> tuple[list[float], list[float]]:
    if not isinstance(pts, list) or not all(isinstance(p, list) and len(p) >= 2 for p in pts):
        raise PathFileError(
            f"{source}: feature {name!r}: {what}: expected a list of [lon, lat] positions"
        )
    lon = [as_float(p[0]) for p in pts]
    lat = [as_float(p[1]) for p in pts]
    if None in lon or None in lat:
        raise PathFileError(f"{source}: feature {name!r}: {what}: non-numeric position")
    return lat, lon  # type: ignore[return-value]


def _geometry(source: str, name: str | None, g: Any, out: list[Feature]) -> None:
    if g is None:
        return
    if not isinstance(g, Mapping) or g.get("type") not in GEOMETRY_TYPES:
        raise PathFileError(f"{source}: feature {name!r}: not a GeoJSON geometry: {g!r:.80}")
    kind = g["type"]
    if kind == "GeometryCollection":
        parts = g.get("geometries")
        if not isinstance(parts, list):
            raise PathFileError(f"{source}: feature {name!r}: GeometryCollection without list")
        for i, p in enumerate(parts):
            _geometry(source, f"{name}[{i}]" if name and len(parts) > 1 else name, p, out)
        return
    c = g.get("coordinates")
    if kind == "Point":
        lat, lon = _coords(source, name, [c], "Point")
        out.append(make_feature(source, name, "point", lat, lon))
    elif kind == "LineString":
        lat, lon = _coords(source, name, c, "LineString")
        out.append(make_feature(source, name, "line", lat, lon))
    elif kind == "Polygon":
        if not isinstance(c, list) or not c:
            raise PathFileError(f"{source}: feature {name!r}: Polygon without rings")
        lat, lon = _coords(source, name, c[0], "Polygon outer ring")
        out.append(make_feature(source, name, "polygon", lat, lon))
    else:
        if not isinstance(c, list):
            raise PathFileError(f"{source}: feature {name!r}: {kind} without coordinates")
        sub = kind.removeprefix("Multi")
        for i, part in enumerate(c):
            pname = f"{name}[{i}]" if name and len(c) > 1 else name
            _geometry(source, pname, {"type": sub, "coordinates": part}, out)


def _name(props: Any) -> str | None:
    if isinstance(props, Mapping):
        v = props.get("name")
        if isinstance(v, str | int) and not isinstance(v, bool) and str(v):
            return str(v)
    return None


def read(doc: Any, source: str) -> list[Feature]:
    """Features of a decoded GeoJSON document, in file order."""
    out: list[Feature] = []
    kind = doc.get("type")
    if kind == "FeatureCollection":
        feats = doc.get("features")
        if not isinstance(feats, list):
            raise PathFileError(f"{source}: FeatureCollection without a 'features' list")
        for f in feats:
            if not isinstance(f, Mapping) or f.get("type") != "Feature":
                raise PathFileError(f"{source}: FeatureCollection member is not a Feature")
            _geometry(source, _name(f.get("properties")), f.get("geometry"), out)
    elif kind == "Feature":
        _geometry(source, _name(doc.get("properties")), doc.get("geometry"), out)
    else:
        _geometry(source, None, doc, out)
    return out
