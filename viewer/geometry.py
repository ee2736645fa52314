"""Pure drawing geometry for the viewer: planned paths as exact polylines in the trial's ENU
frame, the ground grid's extent, the diverging error colour scale, and track decimation.

No viser, no Zenoh: numpy arrays in, numpy arrays out. Every coordinate is ENU metres
(east_m, north_m[, up_m]) about the trial origin.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from navtest.trial import (
    CirclePath,
    LinePath,
    PathSpec,
    PolygonPath,
    PolylinePath,
    SinePath,
    Trial,
)

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]
BOOL = npt.NDArray[np.bool_]

#: drawing colours (RGB 0-255)
PLANNED_RGB = (235, 235, 235)
GREY_RGB = (100, 100, 100)
#: a fix whose error the evaluator has not published (evaluator not running yet)
UNKNOWN_RGB = (185, 140, 235)
GROUND_RGB = (38, 44, 54)

# Diverging scale, negative (inside / right of the path) -> blue, zero -> pale yellow,
# positive (outside / left) -> red (RdYlBu-like). Light enough to read on the dark ground, and
# its centre differs from the white dashed planned path drawn under the track.
_STOPS_X = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
_STOPS_RGB = np.array(
    [
        [40, 110, 255],
        [90, 200, 255],
        [255, 235, 90],
        [255, 140, 40],
        [235, 30, 30],
    ],
    dtype=np.float64,
)


def diverging_rgb(error_m: npt.ArrayLike, limit_m: float) -> U8:
    """(N, 3) uint8 colours of signed errors (m) on the diverging scale clamped at ±limit_m."""
    e = np.asarray(error_m, dtype=np.float64)
    x = np.clip(e / max(limit_m, 1e-9), -1.0, 1.0)
    x = np.where(np.isfinite(x), x, 0.0)
    out = np.empty((*x.shape, 3), dtype=np.float64)
    for c in range(3):
        out[..., c] = np.interp(x, _STOPS_X, _STOPS_RGB[:, c])
    return np.round(out).astype(np.uint8)


def legend_css_gradient() -> str:
    """The diverging scale as a CSS linear-gradient (left = -limit, right = +limit)."""
    parts = []
    for x, rgb in zip(_STOPS_X, _STOPS_RGB, strict=True):
        pct = (x + 1.0) * 50.0
        parts.append(f"rgb({int(rgb[0])},{int(rgb[1])},{int(rgb[2])}) {pct:.0f}%")
    return "linear-gradient(to right, " + ", ".join(parts) + ")"


def track_colors(error_m: F64, evaluated: BOOL, limit_m: float) -> U8:
    """(N, 3) colours of track points: the error scale where the fix meets the trial's quality
    and its error is known, UNKNOWN_RGB where the error is not (yet) known, GREY_RGB where the
    fix is below the trial's quality (shown, not hidden)."""
    rgb = diverging_rgb(error_m, limit_m)
    rgb[~np.isfinite(error_m)] = UNKNOWN_RGB
    rgb[~evaluated] = GREY_RGB
    return rgb


# ------------------------------------------------------------------------ planned paths


def _circle_points(center: tuple[float, float], radius_m: float, max_chord_err_m: float) -> F64:
    # chord sagitta r(1-cos(dθ/2)) <= tol  =>  dθ <= 2 acos(1 - tol/r)
    tol = min(max_chord_err_m, radius_m * 0.5)
    dtheta = 2.0 * math.acos(1.0 - tol / radius_m)
    n = max(64, min(4096, math.ceil(2 * math.pi / dtheta)))
    th = np.linspace(0.0, 2 * math.pi, n + 1)
    return np.column_stack([center[0] + radius_m * np.cos(th), center[1] + radius_m * np.sin(th)])


def circle_points(
    center: tuple[float, float], radius_m: float, max_chord_err_m: float = 0.002
) -> F64:
    """Closed (N, 2) polyline of a circle whose chords deviate from it by <= max_chord_err_m."""
    return _circle_points(center, radius_m, max_chord_err_m)


def sine_points(p: SinePath, max_step_m: float | None = None) -> F64:
    """(N, 2) samples of a sine path: lateral offset a*sin(pi*s/b) to the left of the baseline
    driven from `start_m` at compass bearing `heading_deg`, s in [0, length_m]."""
    step = max_step_m if max_step_m is not None else p.half_period_m / 64.0
    n = max(2, math.ceil(p.length_m / step) + 1)
    s = np.linspace(0.0, p.length_m, n)
    h = math.radians(p.heading_deg)
    d = np.array([math.sin(h), math.cos(h)])  # along-track unit vector (east, north)
    left = np.array([-d[1], d[0]])
    lat = p.amplitude_m * np.sin(math.pi * s / p.half_period_m)
    return np.asarray(
        np.asarray(p.start_m) + s[:, None] * d + lat[:, None] * left, dtype=np.float64
    )


def planned_points(path: PathSpec) -> F64:
    """(N, 2) ENU polyline that draws a planned path exactly (closed paths repeat the first
    point at the end), in its driving order."""
    if isinstance(path, CirclePath):
        pts = circle_points(path.center_m, path.radius_m)
        return pts if path.direction == "ccw" else pts[::-1].copy()
    if isinstance(path, LinePath):
        return np.array([path.from_m, path.to_m], dtype=np.float64)
    if isinstance(path, PolygonPath):
        v = np.array(path.vertices_m, dtype=np.float64)
        return np.vstack([v, v[:1]])
    if isinstance(path, PolylinePath):
        v = np.array(path.vertices_m, dtype=np.float64)
        return np.vstack([v, v[:1]]) if path.closed else v
    if isinstance(path, SinePath):
        return sine_points(path)
    raise TypeError(f"unknown path type {type(path).__name__}")


def path_start_and_heading(path: PathSpec) -> tuple[tuple[float, float], float]:
    """(start point (E, N) in m, driving direction at the start as a math angle in rad from east)."""
    if isinstance(path, CirclePath):
        b = math.radians(path.start_bearing_deg)
        sx = path.center_m[0] + path.radius_m * math.sin(b)
        sy = path.center_m[1] + path.radius_m * math.cos(b)
        radial = math.atan2(sy - path.center_m[1], sx - path.center_m[0])
        return (sx, sy), radial + (math.pi / 2 if path.direction == "ccw" else -math.pi / 2)
    pts = planned_points(path)
    d = pts[1] - pts[0]
    return (float(pts[0, 0]), float(pts[0, 1])), math.atan2(float(d[1]), float(d[0]))


def dashed_segments(pts: F64, dash_m: float, z_m: float = 0.0) -> npt.NDArray[np.float32]:
    """(M, 2, 3) float32 segments drawing an (N, 2) polyline as dashes of length dash_m with
    equal gaps (the conventional look of a plan), following the polyline exactly."""
    p = np.asarray(pts, dtype=np.float64)
    seg = np.hypot(*np.diff(p, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    if total <= 0 or dash_m <= 0:
        return polyline_segments(p, z_m)
    # sample densely enough that each dash follows curves, then keep every other piece
    n = max(2, math.ceil(total / (dash_m / 4.0)) + 1)
    s = np.linspace(0.0, total, n)
    xy = np.column_stack([np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])])
    on = (np.floor(s[:-1] / dash_m).astype(np.int64) % 2) == 0
    out = polyline_segments(xy, z_m)
    return np.asarray(out[on], dtype=np.float32)


def polyline_segments(pts: F64, z_m: float = 0.0) -> npt.NDArray[np.float32]:
    """(N-1, 2, 3) float32 segments joining consecutive (N, 2) points at height z_m."""
    p = np.asarray(pts, dtype=np.float64)
    if p.shape[0] < 2:
        return np.zeros((0, 2, 3), dtype=np.float32)
    seg = np.empty((p.shape[0] - 1, 2, 3), dtype=np.float32)
    seg[:, 0, :2] = p[:-1]
    seg[:, 1, :2] = p[1:]
    seg[:, :, 2] = z_m
    return seg


# --------------------------------------------------------------------------- the trial area


@dataclass(frozen=True)
class Area:
    """Axis-aligned box around everything planned (ENU m) and a grid cell size that suits it."""

    min_e: float
    min_n: float
    max_e: float
    max_n: float
    cell_m: float

    @property
    def center(self) -> tuple[float, float]:
        """Centre (E, N) in m."""
        return ((self.min_e + self.max_e) / 2.0, (self.min_n + self.max_n) / 2.0)

    @property
    def size(self) -> tuple[float, float]:
        """(width east, height north) in m."""
        return (self.max_e - self.min_e, self.max_n - self.min_n)


def nice_step(span_m: float, cells: int = 20) -> float:
    """A 1-2-5 x 10^k step (m) giving about `cells` grid cells over span_m."""
    raw = max(span_m, 1e-3) / cells
    k = math.floor(math.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10.0**k >= raw:
            return m * 10.0**k
    return 10.0 ** (k + 1)


def trial_area(trial: Trial, extra_points: F64 | None = None, margin: float = 0.15) -> Area:
    """The area to show: every planned path, static target (with its capture radius), the
    origin and any extra points (e.g. the base antenna), with a margin, snapped to the grid."""
    pts: list[F64] = [np.zeros((1, 2))]
    for r in trial.rovers:
        if r.path is not None:
            pts.append(planned_points(r.path))
        if r.static is not None:
            t = np.asarray(r.static.target_m, dtype=np.float64)
            c = r.static.capture_radius_m
            pts.append(np.array([t - c, t + c]))
    if extra_points is not None and extra_points.size:
        pts.append(np.asarray(extra_points, dtype=np.float64).reshape(-1, 2))
    allp = np.vstack(pts)
    lo = allp.min(axis=0)
    hi = allp.max(axis=0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 4.0))
    pad = span * margin
    cell = nice_step(span + 2 * pad)
    lo = np.floor((lo - pad) / cell) * cell
    hi = np.ceil((hi + pad) / cell) * cell
    return Area(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), cell)


# ----------------------------------------------------------------------------- decimation


def simplify(
    east_m: F64,
    north_m: F64,
    tol_m: float,
    keep: BOOL | None = None,
    value: F64 | None = None,
    value_tol: float | None = None,
) -> npt.NDArray[np.intp]:
    """Indices of the points to draw so that the drawn polyline stays within tol_m of every
    dropped point (Ramer-Douglas-Peucker, distance to the chord segment): straight stretches
    shrink to their ends, curves keep what their curvature needs. The first and last point and
    every point where `keep` is true (a change of colour class, a gap) are always kept. With
    `value` (e.g. the signed error a track is coloured by) a point is also kept where the value
    linearly interpolated along the chord is more than `value_tol` off, so the colours drawn
    stay within `value_tol` of the data too. Returns sorted int indices."""
    n = int(east_m.shape[0])
    if n <= 2 or tol_m <= 0:
        return np.arange(n)
    cols = [np.asarray(east_m, dtype=np.float64), np.asarray(north_m, dtype=np.float64)]
    if value is not None and value_tol is not None and value_tol > 0:
        # the value as a third coordinate, scaled so that value_tol weighs as much as tol_m
        cols.append(
            np.nan_to_num(np.asarray(value, dtype=np.float64), nan=0.0) * (tol_m / value_tol)
        )
    pts = np.stack(cols, axis=1)
    forced = np.zeros(n, dtype=bool)
    forced[0] = forced[-1] = True
    if keep is not None:
        forced |= keep
    anchors = np.flatnonzero(forced)
    out = [anchors]
    tol2 = tol_m * tol_m
    stack = [(int(a), int(b)) for a, b in itertools.pairwise(anchors) if b - a > 1]
    while stack:
        a, b = stack.pop()
        chord = pts[b] - pts[a]
        rel = pts[a + 1 : b] - pts[a]
        L2 = float(chord @ chord)
        # distance to the chord segment (a closed loop's chord is a point: distance to it)
        t = np.clip(rel @ chord / L2, 0.0, 1.0) if L2 > 0.0 else np.zeros(b - a - 1)
        r = rel - t[:, None] * chord
        d2 = (r * r).sum(axis=1)
        i = int(np.argmax(d2))
        if d2[i] > tol2:
            m = a + 1 + i
            out.append(np.array([m]))
            if m - a > 1:
                stack.append((a, m))
            if b - m > 1:
                stack.append((m, b))
    return np.unique(np.concatenate(out)).astype(np.intp)


def track_tolerances(span_m: float, many_rovers: bool) -> tuple[float, ...]:
    """Display tolerances (m) of the track levels (viewer.model.TrackLayers) for a trial area
    span_m across: a quarter of a pixel's worth to two pixels' worth of ground when the whole
    area fills a ~1500 px view. Level 0 (the newest second or so) is drawn raw with few
    rovers; with many it is simplified too (each drawn segment costs the browser a share of
    every frame)."""
    px = max(span_m, 1.0) / 1500.0
    return (px / 4.0 if many_rovers else 0.0, px / 2.0, px, 2.0 * px)


def heading_wxyz(course_deg: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) turning +x (east) to a compass course (0 north, 90 east) about +z."""
    yaw = math.radians(90.0 - course_deg)
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
