"""QGroundControl `.plan` files (JSON, fileType "Plan"): the mission's navigation items in
order make one line feature named "mission". Simple items give their coordinate (params 5
and 6, or the older `coordinate`); a survey or corridor scan gives its generated items
(TransectStyleComplexItem.Items); a structure scan gives its polygon, once around. Items
without a position (speed changes, camera, return to launch) and items in MAV_FRAME_MISSION
are not vertices, nor is the planned home position. The geofence polygons are features
"fence[i]" and the rally points "rally[i]"."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from navtest.pathio.base import Feature, PathFileError, as_float, make_feature

#: MAV_CMD_NAV_* commands that carry a position the vehicle goes to
NAV_COMMANDS = frozenset({16, 17, 18, 19, 21, 22, 31, 82, 84, 85})
#: MAV_FRAME_MISSION: the item's x/y are not a position
FRAME_MISSION = 2


def looks_like(doc: Any) -> bool:
    """True for a decoded JSON document that is a QGC plan."""
    return isinstance(doc, Mapping) and (
        doc.get("fileType") == "Plan" or isinstance(doc.get("mission"), Mapping)
    )


def _list(v: Any) -> list[Any]:
    return v if isinstance(v, list) else []


def _latlon(pair: Any) -> tuple[float, float] | None:
    if isinstance(pair, list) and len(pair) >= 2:
        a, b = as_float(pair[0]), as_float(pair[1])
        if a is not None and b is not None:
            return a, b
    return None


def _items(items: Any, source: str, out: list[tuple[float, float]]) -> None:
    if not isinstance(items, list):
        raise PathFileError(f"{source}: mission 'items': expected a list")
    for i, it in enumerate(items):
        if not isinstance(it, Mapping):
            raise PathFileError(f"{source}: mission item {i}: expected an object")
        if it.get("type") == "ComplexItem":
            kind = it.get("complexItemType")
            tsc = it.get("TransectStyleComplexItem")
            if isinstance(tsc, Mapping) and "Items" in tsc:
                _items(tsc["Items"], source, out)
            elif kind == "StructureScan":
                poly = [p for p in map(_latlon, _list(it.get("polygon"))) if p is not None]
                out.extend(poly + poly[:1])
            continue
        cmd = it.get("command")
        if not isinstance(cmd, int) or cmd not in NAV_COMMANDS or it.get("frame") == FRAME_MISSION:
            continue
        params = it.get("params")
        pos = None
        if isinstance(params, list) and len(params) >= 6:
            pos = _latlon(params[4:6])
        if pos is None:
            pos = _latlon(it.get("coordinate"))
        # (0, 0) means "here" (e.g. a takeoff at the current position), not a place
        if pos is not None and pos != (0.0, 0.0):
            out.append(pos)


def read(doc: Any, source: str) -> list[Feature]:
    """Features of a decoded QGC plan: "mission", then "fence[i]", then "rally[i]"."""
    out: list[Feature] = []
    mission = doc.get("mission")
    pts: list[tuple[float, float]] = []
    if isinstance(mission, Mapping):
        _items(mission.get("items", []), source, pts)
    if pts:
        out.append(
            make_feature(source, "mission", "line", [p[0] for p in pts], [p[1] for p in pts])
        )
    fence = doc.get("geoFence")
    if isinstance(fence, Mapping):
        for i, poly in enumerate(_list(fence.get("polygons"))):
            ring = poly.get("polygon") if isinstance(poly, Mapping) else None
            vs = [p for p in map(_latlon, _list(ring)) if p is not None]
            if vs:
                out.append(
                    make_feature(
                        source, f"fence[{i}]", "polygon", [p[0] for p in vs], [p[1] for p in vs]
                    )
                )
    rally = doc.get("rallyPoints")
    if isinstance(rally, Mapping):
        for i, p in enumerate(_list(rally.get("points"))):
            q = _latlon(p)
            if q is not None:
                out.append(make_feature(source, f"rally[{i}]", "point", [q[0]], [q[1]]))
    return out
