"""Planned-path geometry for the simulated robot: every trial path kind densified to a polyline
in the trial's ENU frame (metres), plus the routes a robot drives (laps of a closed path, out
and back on an open one, approach-dwell-leave for a static target).

Written here on purpose (rover_agent must not import the evaluator); pure numpy, no I/O.
"""

from __future__ import annotations

import bisect
import functools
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
    StaticSpec,
)

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Polyline:
    """Densified path: points (N, 2) east/north metres, cumulative arc length s_m (N,)."""

    xy_m: F64
    s_m: F64
    closed: bool

    @property
    def length_m(self) -> float:
        """Total arc length (m)."""
        return float(self.s_m[-1])

    @staticmethod
    def of(points: F64, closed: bool) -> Polyline:
        """Build from (N, 2) points (a closed path repeats its first point at the end)."""
        pts = np.asarray(points, dtype=np.float64)
        if closed and not np.allclose(pts[0], pts[-1]):
            pts = np.vstack([pts, pts[:1]])
        seg = np.hypot(*np.diff(pts, axis=0).T)
        keep = np.concatenate([[True], seg > 1e-9])
        pts = pts[keep]
        seg = np.hypot(*np.diff(pts, axis=0).T)
        return Polyline(pts, np.concatenate([[0.0], np.cumsum(seg)]), closed)

    @functools.cached_property
    def _lists(self) -> tuple[list[float], list[float], list[float]]:
        # plain floats: scalar lookups on numpy arrays cost ~10x more in the control loop
        return self.s_m.tolist(), self.xy_m[:, 0].tolist(), self.xy_m[:, 1].tolist()

    def at(self, s: float) -> tuple[float, float]:
        """Point at arc length s (wrapped on closed paths, clamped on open ones)."""
        sl, xl, yl = self._lists
        L = sl[-1]
        s = s % L if self.closed else min(max(s, 0.0), L)
        i = bisect.bisect_right(sl, s) - 1
        i = min(max(i, 0), len(sl) - 2)
        ds = sl[i + 1] - sl[i]
        f = 0.0 if ds <= 0 else (s - sl[i]) / ds
        return xl[i] + f * (xl[i + 1] - xl[i]), yl[i] + f * (yl[i + 1] - yl[i])

    def tangent(self, s: float) -> tuple[float, float]:
        """Unit tangent (east, north) at arc length s."""
        a = self.at(s - 0.05)
        b = self.at(s + 0.05)
        d = math.hypot(b[0] - a[0], b[1] - a[1]) or 1.0
        return (b[0] - a[0]) / d, (b[1] - a[1]) / d

    def curvature(self, s: float, h: float = 0.5) -> float:
        """Unsigned curvature (1/m) at s from three points h metres apart."""
        p0, p1, p2 = self.at(s - h), self.at(s), self.at(s + h)
        a = math.dist(p0, p1)
        b = math.dist(p1, p2)
        c = math.dist(p0, p2)
        area2 = abs((p1[0] - p0[0]) * (p2[1] - p0[1]) - (p1[1] - p0[1]) * (p2[0] - p0[0]))
        den = a * b * c
        return 0.0 if den < 1e-12 else 2.0 * area2 / den

    def reversed(self) -> Polyline:
        """The same path driven the other way."""
        return Polyline.of(self.xy_m[::-1].copy(), self.closed)


def _bearing_unit(bearing_deg: float) -> tuple[float, float]:
    """Unit vector (east, north) of a compass bearing (0 = north, 90 = east)."""
    b = math.radians(bearing_deg)
    return math.sin(b), math.cos(b)


def densify(spec: PathSpec, step_m: float = 0.1) -> Polyline:
    """The planned path as a polyline with points at most `step_m` apart (driving order)."""
    if isinstance(spec, CirclePath):
        n = max(16, math.ceil(2 * math.pi * spec.radius_m / step_m))
        ue, un = _bearing_unit(spec.start_bearing_deg)
        a0 = math.atan2(un, ue)  # math angle of the start point seen from the centre
        sign = 1.0 if spec.direction == "ccw" else -1.0
        a = a0 + sign * np.linspace(0.0, 2 * math.pi, n + 1)
        pts = np.column_stack(
            [
                spec.center_m[0] + spec.radius_m * np.cos(a),
                spec.center_m[1] + spec.radius_m * np.sin(a),
            ]
        )
        return Polyline.of(pts, closed=True)
    if isinstance(spec, LinePath):
        return Polyline.of(_dense_segments(np.array([spec.from_m, spec.to_m]), step_m), False)
    if isinstance(spec, PolygonPath):
        v = np.array((*spec.vertices_m, spec.vertices_m[0]), dtype=np.float64)
        return Polyline.of(_dense_segments(v, step_m), closed=True)
    if isinstance(spec, PolylinePath):
        verts = spec.vertices_m + ((spec.vertices_m[0],) if spec.closed else ())
        return Polyline.of(_dense_segments(np.array(verts, dtype=np.float64), step_m), spec.closed)
    if isinstance(spec, SinePath):
        ue, un = _bearing_unit(spec.heading_deg)
        le, ln = -un, ue  # left normal of the baseline direction
        # sample finely enough along the baseline for the steepest part of the wave
        slope = spec.amplitude_m * math.pi / spec.half_period_m
        n = max(16, math.ceil(spec.length_m * math.sqrt(1 + slope * slope) / step_m))
        x = np.linspace(0.0, spec.length_m, n + 1)
        y = spec.amplitude_m * np.sin(math.pi * x / spec.half_period_m)
        pts = np.column_stack(
            [spec.start_m[0] + x * ue + y * le, spec.start_m[1] + x * un + y * ln]
        )
        return Polyline.of(pts, closed=False)
    raise TypeError(f"unknown path spec {spec!r}")


def _dense_segments(v: F64, step_m: float) -> F64:
    out = [v[:1]]
    for a, b in itertools.pairwise(v):
        n = max(1, math.ceil(float(np.hypot(*(b - a))) / step_m))
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        out.append(a + t * (b - a))
    return np.vstack(out)


@dataclass(frozen=True)
class Leg:
    """One thing the robot does: drive `path` (stopping at its end), or wait `dwell_s` s."""

    path: Polyline | None
    dwell_s: float = 0.0
    #: reach this speed cap on the leg (m/s); None = the robot's cruise speed
    speed_mps: float | None = None


def mission(
    path: PathSpec | None,
    static: StaticSpec | None,
    *,
    loops: int = 1,
    visits: int = 5,
    dwell_s: float = 6.0,
    pause_s: float = 5.0,
) -> tuple[tuple[float, float], float, list[Leg]]:
    """(start point, start heading in math radians, legs of one mission cycle).

    Closed path: `loops` laps in one leg, then a pause at the start. Open path: drive it, pause
    at the end, drive back the same way (a return leg), pause. Static target: from a point
    8 m away (a different direction each visit) approach the target, stop and dwell, leave;
    `visits` times. The caller repeats the cycle until stopped."""
    if path is not None:
        pl = densify(path)
        if pl.closed and loops > 1:
            pts = np.vstack([pl.xy_m] + [pl.xy_m[1:]] * (loops - 1))
            drive = Polyline.of(pts, closed=False)
        else:
            drive = Polyline.of(pl.xy_m, closed=False)
        t = pl.tangent(0.0)
        start = pl.at(0.0)
        legs = [Leg(drive), Leg(None, pause_s)]
        if not pl.closed:
            legs += [Leg(drive.reversed()), Leg(None, pause_s)]
        return start, math.atan2(t[1], t[0]), legs
    if static is None:
        raise ValueError("a rover needs a path or a static target")
    tx, ty = static.target_m
    legs = []
    first: tuple[float, float] | None = None
    for k in range(visits):
        ang = math.radians(90.0 - 72.0 * k)
        home = (tx + 8.0 * math.cos(ang), ty + 8.0 * math.sin(ang))
        first = first or home
        approach = Polyline.of(_dense_segments(np.array([home, (tx, ty)]), 0.1), False)
        nxt = (
            tx + 8.0 * math.cos(ang - math.radians(72)),
            ty + 8.0 * math.sin(ang - math.radians(72)),
        )
        leave = Polyline.of(_dense_segments(np.array([(tx, ty), nxt]), 0.1), False)
        legs += [Leg(approach), Leg(None, dwell_s), Leg(leave), Leg(None, 2.0)]
    assert first is not None
    return first, math.atan2(ty - first[1], tx - first[0]), legs
