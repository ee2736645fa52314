"""What every path-file reader returns: named features with WGS84 vertices in file order."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from navtest.errors import TrialError

F64 = npt.NDArray[np.float64]

#: geometry of a feature: "point" (one vertex), "line" (vertices in driving order) or
#: "polygon" (the outer ring, no closing repeat)
GEOMETRIES = ("point", "line", "polygon")


class PathFileError(TrialError):
    """A path file is unreadable, has no usable geometry, or lacks the requested feature.
    The message names the file, the feature (when one was asked for) and what is wrong."""


@dataclass(frozen=True)
class Feature:
    """One geometry of a path file.

    name: the file's name for it (None when it has none); geometry: see GEOMETRIES;
    lat_deg/lon_deg: WGS84 vertices in the file's order (driving order for lines);
    ab_line: an AgOpenGPS AB line (an infinite line through A and B: the trial kind "line").
    """

    name: str | None
    geometry: str
    lat_deg: F64
    lon_deg: F64
    ab_line: bool = False

    def label(self, index: int) -> str:
        """How error messages and `navtest trial new` name it: its name, else #index."""
        return repr(self.name) if self.name else f"#{index}"


def make_feature(
    source: str,
    name: str | None,
    geometry: str,
    lat: list[float] | F64,
    lon: list[float] | F64,
    *,
    ab_line: bool = False,
) -> Feature:
    """A Feature with validated vertices: finite, latitude within +-90, longitude within
    -180..360 (raises PathFileError naming the file, the feature and the vertex)."""
    la = np.asarray(lat, dtype=np.float64).reshape(-1)
    lo = np.asarray(lon, dtype=np.float64).reshape(-1)
    what = f"{source}: feature {name!r}" if name else f"{source}"
    if la.shape != lo.shape:
        raise PathFileError(f"{what}: {la.size} latitudes but {lo.size} longitudes")
    bad = np.flatnonzero(
        ~(np.isfinite(la) & np.isfinite(lo) & (np.abs(la) <= 90.0) & (lo >= -180.0) & (lo <= 360.0))
    )
    if bad.size:
        i = int(bad[0])
        raise PathFileError(
            f"{what}: vertex {i} has latitude {la[i]!r}, longitude {lo[i]!r}: expected "
            "-90..90 and -180..360 degrees"
        )
    return Feature(name or None, geometry, la, lo, ab_line)


def parse_float(text: str, source: str, where: str) -> float:
    """A decimal number from a text file, or PathFileError naming the place."""
    try:
        return float(text)
    except ValueError:
        raise PathFileError(f"{source}: {where}: expected a number, got {text!r:.40}") from None


def parse_int(text: str, source: str, where: str) -> int:
    """A whole number (written as an integer or a float such as "16.0"), or PathFileError."""
    v = parse_float(text, source, where)
    if not (abs(v) < 2**62 and v == int(v)):
        raise PathFileError(f"{source}: {where}: expected a whole number, got {text!r:.40}")
    return int(v)


def as_float(v: object) -> float | None:
    """A JSON number as a float (None for anything else, or one beyond float range)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        return float(v)
    except OverflowError:
        return None
