"""AgOpenGPS field folders: `Field.txt` (the field's origin, `StartFix`), `TrackLines.txt`
(AB lines and curves) and `Boundary.txt` (the outer boundary, then inner ones), positions in
the field's local plane in metres (easting, northing from StartFix).

Local metres become WGS84 as AgOpenGPS itself converts them (ConvertLocalToWGS84): metres per
degree of latitude at StartFix's latitude, metres per degree of longitude at the point's own
latitude. An AB line (mode 2) is the infinite line through A and B (trial kind "line"); a
curve is its points in order. Numbers written under a decimal-comma locale (StartFix
"40,7128,-74,006") are read too."""

from __future__ import annotations

import math
from pathlib import Path

from navtest.pathio.base import Feature, PathFileError, make_feature, parse_float

FIELD_FILE = "Field.txt"
TRACK_MODE_AB = 2


def folder_of(path: Path) -> Path | None:
    """The field folder for a path (the folder itself or one of its files), else None."""
    d = path if path.is_dir() else path.parent
    return d if (d / FIELD_FILE).is_file() else None


def _m_per_deg_lat(lat0: float) -> float:
    r = math.radians(lat0)
    return 111132.92 - 559.82 * math.cos(2 * r) + 1.175 * math.cos(4 * r) - 0.0023 * math.cos(6 * r)


def _m_per_deg_lon(lat: float) -> float:
    r = math.radians(lat)
    return 111412.84 * math.cos(r) - 93.5 * math.cos(3 * r) + 0.118 * math.cos(5 * r)


def _read(path: Path) -> list[str]:
    try:
        return path.read_text("utf-8-sig", errors="replace").splitlines()
    except OSError as e:
        raise PathFileError(f"{path}: cannot read: {e.strerror or e}") from None


def start_fix(folder: Path) -> tuple[float, float]:
    """(lat_deg, lon_deg) of the field's origin from Field.txt's StartFix."""
    src = folder / FIELD_FILE
    lines = [ln.strip() for ln in _read(src)]
    try:
        text = lines[lines.index("StartFix") + 1]
    except (ValueError, IndexError):
        raise PathFileError(f"{src}: no 'StartFix' line followed by lat,lon") from None
    parts = [p.strip() for p in text.replace(";", ",").split(",")]
    if len(parts) == 4:  # decimal commas: "40,71280000,-74,00600000"
        parts = [f"{parts[0]}.{parts[1]}", f"{parts[2]}.{parts[3]}"]
    if len(parts) != 2:
        raise PathFileError(f"{src}: StartFix {text!r}: expected 'lat,lon'")
    return parse_float(parts[0], str(src), "StartFix"), parse_float(parts[1], str(src), "StartFix")


def _pair(text: str, src: str, no: int) -> tuple[float, float]:
    """(easting, northing) from 'e,n[,heading]' (spaces allowed around the commas)."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) < 2:
        raise PathFileError(f"{src}:{no}: expected 'easting,northing', got {text!r}")
    return parse_float(parts[0], src, f"line {no}"), parse_float(parts[1], src, f"line {no}")


def _int(text: str, src: str, no: int) -> int:
    v = parse_float(text.strip(), src, f"line {no}")
    if not (0 <= v < 2**62 and v == int(v)):
        raise PathFileError(f"{src}:{no}: expected a count, got {text!r:.40}")
    return int(v)


def read(folder: Path) -> list[Feature]:
    """Features of a field folder: each track of TrackLines.txt, then "boundary" (the outer
    boundary) and "boundary[i]" (inner boundaries) of Boundary.txt."""
    lat0, lon0 = start_fix(folder)
    mlat = _m_per_deg_lat(lat0)

    def to_wgs(en: list[tuple[float, float]]) -> tuple[list[float], list[float]]:
        lat = [n / mlat + lat0 for _e, n in en]
        lon = [e / _m_per_deg_lon(la) + lon0 for (e, _n), la in zip(en, lat, strict=True)]
        return lat, lon

    out: list[Feature] = []
    tl = folder / "TrackLines.txt"
    if tl.is_file():
        src = str(tl)
        lines = _read(tl)
        i = 1 if lines and lines[0].strip() == "$TrackLines" else 0
        while i < len(lines):
            if not lines[i].strip():
                i += 1
                continue
            if i + 7 >= len(lines):
                raise PathFileError(f"{src}:{i + 1}: truncated track (name, heading, A, B, ...)")
            name = lines[i].strip()
            a = _pair(lines[i + 2], src, i + 3)
            b = _pair(lines[i + 3], src, i + 4)
            mode = _int(lines[i + 5], src, i + 6)
            n = _int(lines[i + 7], src, i + 8)
            if i + 8 + n > len(lines):
                raise PathFileError(f"{src}:{i + 8}: track {name!r} declares {n} points, file ends")
            pts = [_pair(lines[i + 8 + k], src, i + 9 + k) for k in range(n)]
            i += 8 + n
            ab = mode == TRACK_MODE_AB or n < 2
            lat, lon = to_wgs([a, b] if ab else pts)
            out.append(make_feature(src, name, "line", lat, lon, ab_line=ab))
    bd = folder / "Boundary.txt"
    if bd.is_file():
        src = str(bd)
        lines = _read(bd)
        i = 1 if lines and lines[0].strip() == "$Boundary" else 0
        k = 0
        while i < len(lines):
            if not lines[i].strip():
                i += 1
                continue
            # "isDriveThru" (True/False), then the count, then easting,northing,heading rows
            if i + 1 >= len(lines):
                raise PathFileError(f"{src}:{i + 1}: truncated boundary")
            n = _int(lines[i + 1], src, i + 2)
            if i + 2 + n > len(lines):
                raise PathFileError(f"{src}:{i + 2}: boundary declares {n} points, file ends")
            pts = [_pair(lines[i + 2 + j], src, i + 3 + j) for j in range(n)]
            i += 2 + n
            if pts:
                lat, lon = to_wgs(pts)
                out.append(
                    make_feature(
                        src, "boundary" if k == 0 else f"boundary[{k}]", "polygon", lat, lon
                    )
                )
            k += 1
    return out
