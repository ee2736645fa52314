"""`QGC WPL 110` waypoint lists (ArduPilot, PX4, Mission Planner): one tab-separated row per
mission item, `seq current frame command p1 p2 p3 p4 lat lon alt autocontinue`. Row 0 is the
home position, not a vertex; the navigation commands with a position, in order, make one line
feature named "mission" (see qgc_plan.NAV_COMMANDS)."""

from __future__ import annotations

from navtest.pathio.base import Feature, PathFileError, make_feature, parse_float, parse_int
from navtest.pathio.qgc_plan import FRAME_MISSION, NAV_COMMANDS

MAGIC = "QGC WPL"


def looks_like(text: str) -> bool:
    """True when the first line is the `QGC WPL <version>` header."""
    return text.lstrip("\ufeff").startswith(MAGIC)


def read(text: str, source: str) -> list[Feature]:
    """The "mission" feature of a QGC WPL file (empty list: no navigation item)."""
    lat: list[float] = []
    lon: list[float] = []
    lines = text.lstrip("\ufeff").splitlines()
    for no, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        f = line.split("\t") if "\t" in line else line.split()
        if len(f) < 12:
            raise PathFileError(
                f"{source}:{no}: expected 12 tab-separated fields "
                f"(seq current frame command p1-p4 lat lon alt autocontinue), got {len(f)}"
            )
        seq = parse_int(f[0], source, f"line {no} seq")
        if seq == 0:
            continue  # home
        cmd = parse_int(f[3], source, f"line {no} command")
        frame = parse_int(f[2], source, f"line {no} frame")
        if cmd not in NAV_COMMANDS or frame == FRAME_MISSION:
            continue
        la = parse_float(f[8], source, f"line {no} latitude")
        lo = parse_float(f[9], source, f"line {no} longitude")
        if la == 0.0 and lo == 0.0:
            continue  # "here", not a place
        lat.append(la)
        lon.append(lo)
    return [make_feature(source, "mission", "line", lat, lon)] if lat else []
