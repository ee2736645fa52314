"""CSV of lat/lon vertices: a header row naming a latitude column (lat, latitude, lat_deg)
and a longitude column (lon, lng, long, longitude, lon_deg), delimiter ',', ';' or tab, '#'
comment lines skipped. An optional `name` column splits the rows into features (consecutive
rows of one name); without it the rows are one feature. One row is a point, more a line."""

from __future__ import annotations

import csv
import io

from navtest.pathio.base import Feature, PathFileError, make_feature, parse_float

LAT_NAMES = ("lat", "latitude", "lat_deg")
LON_NAMES = ("lon", "lng", "long", "longitude", "lon_deg")


def _rows(text: str) -> list[tuple[int, str]]:
    return [
        (no, ln)
        for no, ln in enumerate(text.lstrip("\ufeff").splitlines(), start=1)
        if ln.strip() and not ln.lstrip().startswith("#")
    ]


def _delim(header: str) -> str:
    return max((",", ";", "\t"), key=header.count)


def looks_like(text: str) -> bool:
    """True when the first data line is a header with latitude and longitude columns."""
    rows = _rows(text[:65536])
    if not rows:
        return False
    names = {c.strip().lower() for c in rows[0][1].split(_delim(rows[0][1]))}
    return bool(names & set(LAT_NAMES)) and bool(names & set(LON_NAMES))


def read(text: str, source: str) -> list[Feature]:
    """Features of a lat/lon CSV (see the module doc)."""
    rows = _rows(text)
    if not rows:
        return []
    d = _delim(rows[0][1])
    header = [c.strip().lower() for c in next(csv.reader([rows[0][1]], delimiter=d))]
    ilat = next((i for i, c in enumerate(header) if c in LAT_NAMES), None)
    ilon = next((i for i, c in enumerate(header) if c in LON_NAMES), None)
    if ilat is None or ilon is None:
        raise PathFileError(f"{source}:{rows[0][0]}: header without lat and lon columns")
    iname = header.index("name") if "name" in header else None
    groups: list[tuple[str | None, list[float], list[float]]] = []
    body = "\n".join(ln for _no, ln in rows[1:])
    try:
        recs = list(csv.reader(io.StringIO(body), delimiter=d))
    except csv.Error as e:
        raise PathFileError(f"{source}: malformed CSV: {e}") from None
    for (no, _ln), rec in zip(rows[1:], recs, strict=False):
        if len(rec) <= max(ilat, ilon):
            raise PathFileError(f"{source}:{no}: expected {len(header)} columns, got {len(rec)}")
        name = rec[iname].strip() if iname is not None and iname < len(rec) else None
        if not groups or groups[-1][0] != name:
            groups.append((name, [], []))
        groups[-1][1].append(parse_float(rec[ilat].strip(), source, f"line {no} latitude"))
        groups[-1][2].append(parse_float(rec[ilon].strip(), source, f"line {no} longitude"))
    return [
        make_feature(source, n, "point" if len(la) == 1 else "line", la, lo) for n, la, lo in groups
    ]
