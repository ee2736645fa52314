"""Planned-path models (pure numpy): signed error, tangent and arc-length position of points.

Every model works in the trial's ENU frame (metres, x east, y north) and is vectorised over
points. Sign conventions (METRICS.md):

- circle: e = |p - c| - r, positive outside;
- line: the paper's formula (8), positive left of the driving direction P1 -> P2 (the infinite
  line through P1 and P2, exactly as the paper; the arc position is clamped to the segment);
- polygon and closed polyline: signed distance to the boundary, positive outside whatever the
  driving direction;
- open polyline: distance to the nearest segment, positive left of the driving direction;
- sine: true perpendicular (closest-point) distance, positive left of the driving direction
  (default), or the paper's vertical offset (`error = "vertical"`), any baseline heading.

Tangents are compass bearings (degrees clockwise from north, [0, 360)) of the path's own
driving direction at the matched point; arc positions `s_m` run from the path start in the
driving direction, in [0, length_m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from evaluator.path_index import (
    PAIRS,
    Bands,
    SegmentGrid,
    Segments,
    crosses,
    crossings_in,
    nearest_in,
    project,
)
from navtest.trial import CirclePath, LinePath, PathSpec, PolygonPath, PolylinePath, SinePath

F64 = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi

# Points are matched against polyline segments in blocks of this many, so the
# (points x segments) temporaries stay a few MB however long the log is.
_BLOCK = 1 << 16
# A polyline of up to _BRUTE_SEGMENTS segments, or up to _BRUTE_PAIRS (point, segment) pairs,
# is matched by brute force; beyond, through its segment grids (PolylineModel._match_indexed),
# which cost more per point than a few segments do. Both give the same values.
_BRUTE_SEGMENTS = 32
_BRUTE_PAIRS = 1 << 20


@dataclass(frozen=True)
class Match:
    """Points matched to a path: signed error (m), tangent bearing (deg), arc position (m)."""

    error_m: F64
    tangent_deg: F64
    s_m: F64


def _clip(x: npt.ArrayLike, lo: npt.ArrayLike, hi: npt.ArrayLike) -> F64:
    """np.clip without its Python-level overhead (which dominates on a few points)."""
    return np.asarray(np.minimum(np.maximum(x, lo), hi), dtype=np.float64)


def bearing_deg(d_east: F64 | float, d_north: F64 | float) -> F64:
    """Compass bearing (deg in [0, 360), 0 north, 90 east) of ENU direction vectors."""
    b = np.degrees(np.arctan2(d_east, d_north))
    return np.asarray(np.where(b < 0.0, b + 360.0, b), dtype=np.float64)


def wrap_deg(x: F64) -> F64:
    """Angles wrapped to (-180, 180] degrees."""
    return np.asarray(x - 360.0 * np.ceil((x - 180.0) / 360.0), dtype=np.float64)


class PathModel:
    """Base class: a planned path in ENU metres. Subclasses implement the geometry."""

    kind: str = "path"
    closed: bool = False
    length_m: float = 0.0
    #: multiply a signed offset along the LEFT normal by this to get the signed error
    left_sign: float = 1.0

    def match(self, east_m: F64, north_m: F64) -> Match:
        """Signed error, tangent bearing and arc position of each point."""
        raise NotImplementedError

    def match_params(self) -> tuple[float, ...] | None:
        """For a path matched in closed form: the parameters its class's `match_with`
        takes (each a number, or one array entry per point), else None. `match_many`
        matches many such paths of one class in one call, giving each path's points its
        parameters."""
        return None

    @staticmethod
    def match_with(x: F64, y: F64, *params: Any) -> Match:
        """The closed-form match of points (x, y) for `match_params()` (see there)."""
        raise NotImplementedError

    def point_at(self, s_m: F64) -> tuple[F64, F64]:
        """ENU (east_m, north_m) of the path points at arc positions `s_m` (m)."""
        raise NotImplementedError

    def tangent_at(self, s_m: F64) -> F64:
        """Tangent compass bearing (deg) at arc positions `s_m`."""
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        """JSON-ready description of the path (kind, parameters, length_m)."""
        raise NotImplementedError

    @property
    def start_m(self) -> tuple[float, float]:
        """ENU start point of the path."""
        e, n = self.point_at(np.zeros(1))
        return (float(e[0]), float(n[0]))

    @property
    def end_m(self) -> tuple[float, float]:
        """ENU end point (the start again for a closed path)."""
        e, n = self.point_at(np.full(1, self.length_m))
        return (float(e[0]), float(n[0]))

    def offset_points(self, s_m: F64, left_m: F64) -> tuple[F64, F64]:
        """Points placed `left_m` metres left of the path at arc positions `s_m`."""
        e, n = self.point_at(s_m)
        b = np.radians(self.tangent_at(s_m))
        # left normal of a compass direction (sin b, cos b) is (-cos b, sin b)
        return e - left_m * np.cos(b), n + left_m * np.sin(b)

    def sample(self, spacing_m: float = 0.1) -> tuple[F64, F64]:
        """The path drawn as points every `spacing_m` metres (for figures and viewers)."""
        k = max(2, math.ceil(self.length_m / spacing_m) + 1)
        return self.point_at(np.linspace(0.0, self.length_m, k))


def _pts(a: tuple[float, float]) -> list[float]:
    return [float(a[0]), float(a[1])]


class CircleModel(PathModel):
    """Circle of centre c and radius r, driven ccw or cw from `start_bearing_deg`."""

    kind = "circle"
    closed = True

    def __init__(self, spec: CirclePath) -> None:
        self.spec = spec
        self.cx, self.cy = float(spec.center_m[0]), float(spec.center_m[1])
        self.r = float(spec.radius_m)
        self.dir = 1.0 if spec.direction == "ccw" else -1.0
        # maths angle (rad, from east, ccw) of the start point
        self.theta0 = math.radians(90.0 - spec.start_bearing_deg)
        self.length_m = TWO_PI * self.r
        # left of a ccw circle is its inside, where the error is negative
        self.left_sign = -self.dir

    def match(self, east_m: F64, north_m: F64) -> Match:
        x = np.asarray(east_m, dtype=np.float64)
        y = np.asarray(north_m, dtype=np.float64)
        return self.match_with(x, y, self.cx, self.cy, self.r, self.dir, self.theta0)

    def match_params(self) -> tuple[float, ...]:
        return (self.cx, self.cy, self.r, self.dir, self.theta0)

    @staticmethod
    def match_with(x: F64, y: F64, *params: Any) -> Match:
        cx, cy, r, dr, theta0 = params
        dx = x - cx
        dy = y - cy
        err = np.hypot(dx, dy) - r
        theta = np.arctan2(dy, dx)
        s = r * np.mod(dr * (theta - theta0), TWO_PI)
        # motion direction: dir * (-sin t, cos t)
        tan = bearing_deg(-dr * np.sin(theta), dr * np.cos(theta))
        return Match(err, tan, s)

    def point_at(self, s_m: F64) -> tuple[F64, F64]:
        t = self.theta0 + self.dir * np.asarray(s_m, dtype=np.float64) / self.r
        return self.cx + self.r * np.cos(t), self.cy + self.r * np.sin(t)

    def tangent_at(self, s_m: F64) -> F64:
        t = self.theta0 + self.dir * np.asarray(s_m, dtype=np.float64) / self.r
        return bearing_deg(-self.dir * np.sin(t), self.dir * np.cos(t))

    def describe(self) -> dict[str, Any]:
        return {
            "kind": "circle",
            "center_m": [self.cx, self.cy],
            "radius_m": self.r,
            "direction": self.spec.direction,
            "start_bearing_deg": self.spec.start_bearing_deg,
            "length_m": self.length_m,
        }


class LineModel(PathModel):
    """Straight line P1 -> P2 with the paper's signed distance (formula 8)."""

    kind = "line"

    def __init__(self, spec: LinePath) -> None:
        self.spec = spec
        self.x1, self.y1 = float(spec.from_m[0]), float(spec.from_m[1])
        self.x2, self.y2 = float(spec.to_m[0]), float(spec.to_m[1])
        self.length_m = math.hypot(self.x2 - self.x1, self.y2 - self.y1)
        self.ux = (self.x2 - self.x1) / self.length_m
        self.uy = (self.y2 - self.y1) / self.length_m
        self.tangent = float(bearing_deg(self.ux, self.uy))
        x1, y1, x2, y2 = self.x1, self.y1, self.x2, self.y2
        # the coefficients of formula (8): d = -(a x + b y + c) / h
        self.coef = (y2 - y1, x1 - x2, x2 * y1 - x1 * y2, math.hypot(y2 - y1, x1 - x2))

    def match(self, east_m: F64, north_m: F64) -> Match:
        x = np.asarray(east_m, dtype=np.float64)
        y = np.asarray(north_m, dtype=np.float64)
        return self.match_with(x, y, *self.match_params())

    def match_params(self) -> tuple[float, ...]:
        return (*self.coef, self.x1, self.y1, self.ux, self.uy, self.length_m, self.tangent)

    @staticmethod
    def match_with(x: F64, y: F64, *params: Any) -> Match:
        a, b, c, h, x1, y1, ux, uy, length_m, tangent = params
        # formula (8) of the paper: positive left of P1 -> P2
        d = -(a * x + b * y + c) / h
        s = _clip((x - x1) * ux + (y - y1) * uy, 0.0, length_m)
        # (a copy: the caller's parameter column, or the one bearing for every point)
        tan = np.full(x.shape, tangent) if np.ndim(tangent) == 0 else np.array(tangent, np.float64)
        return Match(d, tan, s)

    def point_at(self, s_m: F64) -> tuple[F64, F64]:
        s = np.asarray(s_m, dtype=np.float64)
        return self.x1 + s * self.ux, self.y1 + s * self.uy

    def tangent_at(self, s_m: F64) -> F64:
        return np.full_like(np.asarray(s_m, dtype=np.float64), self.tangent)

    def describe(self) -> dict[str, Any]:
        return {
            "kind": "line",
            "from_m": _pts(self.spec.from_m),
            "to_m": _pts(self.spec.to_m),
            "length_m": self.length_m,
        }


class PolylineModel(PathModel):
    """Polyline of waypoints (vertex order = driving direction), open or closed.

    Each point is given to its nearest segment (the edge it lies along); the error is the
    distance to that segment, signed positive left of the driving direction for an open
    polyline and positive outside (point-in-polygon, even-odd) for a closed one.
    """

    def __init__(self, vertices: tuple[tuple[float, float], ...], closed: bool, kind: str) -> None:
        v = np.asarray(vertices, dtype=np.float64)
        if closed:
            v = np.vstack([v, v[:1]])
        self.kind = kind
        self.closed = closed
        self.vertices = v[:-1] if closed else v
        self.ax, self.ay = v[:-1, 0].copy(), v[:-1, 1].copy()
        self.dx, self.dy = np.diff(v[:, 0]), np.diff(v[:, 1])
        self.seg_len = np.hypot(self.dx, self.dy)
        self.len2 = self.seg_len**2
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length_m = float(self.cum[-1])
        self.seg_bearing = bearing_deg(self.dx, self.dy)
        self.segments = Segments(self.ax, self.ay, self.dx, self.dy, self.len2)
        self._grid_cache: list[SegmentGrid] | None = None
        self._band_cache: Bands | None = None
        if closed:
            # signed area > 0: vertices counter-clockwise, so left is inside (error < 0)
            area = 0.5 * float(
                np.sum(self.ax * (self.ay + self.dy) - (self.ax + self.dx) * self.ay)
            )
            self.left_sign = -1.0 if area > 0 else 1.0
        else:
            self.left_sign = 1.0

    def _match_block(self, x: F64, y: F64) -> tuple[F64, F64, F64]:
        # (segments x points): each reduction over the segments runs along whole rows of
        # points (3x faster than points x segments for a 4-edge polygon)
        px = x[None, :] - self.ax[:, None]
        py = y[None, :] - self.ay[:, None]
        sg = self.segments
        t, d2 = project(px, py, sg.dx[:, None], sg.dy[:, None], sg.len2[:, None])
        k = np.argmin(d2, axis=0)
        cols = np.arange(x.shape[0])
        dist = np.sqrt(d2[k, cols])
        s = self.cum[k] + t[k, cols] * self.seg_len[k]
        if self.closed:
            # even-odd crossing test: robust for any simple (also non-convex) polygon
            by = (self.ay + self.dy)[:, None]
            hit = crosses(
                x[None, :], y[None, :], sg.ax[:, None], sg.ay[:, None], by, sg.dx[:, None]
            )
            inside = (np.count_nonzero(hit, axis=0) % 2) == 1
            err = np.where(inside, -dist, dist)
        else:
            cross = self.dx[k] * py[k, cols] - self.dy[k] * px[k, cols]
            err = np.sign(cross) * dist
        return err, self.seg_bearing[k], s

    def match(self, east_m: F64, north_m: F64) -> Match:
        x = np.asarray(east_m, dtype=np.float64)
        y = np.asarray(north_m, dtype=np.float64)
        nseg = self.dx.shape[0]
        if nseg <= _BRUTE_SEGMENTS or x.shape[0] * nseg <= _BRUTE_PAIRS:
            return self.match_brute(x, y)
        return self._match_indexed(x, y)

    def match_brute(self, east_m: F64, north_m: F64) -> Match:
        """`match` by comparing every point with every segment (blocks of points): the
        reference the indexed matcher equals bit for bit (tests check it)."""
        x = np.asarray(east_m, dtype=np.float64)
        y = np.asarray(north_m, dtype=np.float64)
        n = x.shape[0]
        err = np.empty(n)
        tan = np.empty(n)
        s = np.empty(n)
        # points per block: (points x segments) temporaries of at most ~_PAIRS entries
        block = max(1, min(_BLOCK, PAIRS // self.dx.shape[0]))
        for i in range(0, n, block):
            j = min(n, i + block)
            err[i:j], tan[i:j], s[i:j] = self._match_block(x[i:j], y[i:j])
        return Match(err, tan, s)

    # -- indexed matching (long polylines, many points)
    def _grids(self, x: F64, y: F64) -> list[SegmentGrid]:
        """The segment grids, finest first (built on first use, then kept).

        The finest cell is about the larger of the median segment and 2.5x the 90th
        percentile distance of a sample of the points (so most points are settled in the
        first grid); each next grid has 4x the cell, up to one covering the whole path."""
        if self._grid_cache is not None:
            return self._grid_cache
        bx = np.concatenate([self.ax, self.ax + self.dx])
        by = np.concatenate([self.ay, self.ay + self.dy])
        extent = max(float(bx.max() - bx.min()), float(by.max() - by.min()), 1e-9)
        pick = np.linspace(0, x.shape[0] - 1, min(x.shape[0], 128)).astype(np.intp)
        far = np.abs(self.match_brute(x[pick], y[pick]).error_m)
        far = far[np.isfinite(far)]
        q90 = float(np.quantile(far, 0.9)) if far.size else 0.0
        # (at most 65536 cells a side: cell keys stay far inside int64)
        cell = max(float(np.median(self.seg_len)), 2.5 * q90, extent / 65536.0)
        grids = []
        while True:
            grids.append(SegmentGrid(self.ax, self.ay, self.dx, self.dy, cell))
            if cell >= 2.0 * extent:
                break
            cell *= 4.0
        self._grid_cache = grids
        return grids

    def _bands(self) -> Bands:
        if self._band_cache is None:
            self._band_cache = Bands(self.ay, self.ay + self.dy)
        return self._band_cache

    def _match_indexed(self, x: F64, y: F64) -> Match:
        """Nearest segment through the grids: each point's candidates are the segments of
        the 2x2 cells around it; the nearest is exact once it is nearer than the edge of
        those cells (every segment nearer lies in them), else the point goes to the next, coarser
        grid, and points beyond the coarsest one to the brute-force matcher. Distances are
        computed by the same expressions as `_match_block`, ties go to the lowest segment
        index as np.argmin does: the result equals `match_brute` bit for bit."""
        n = x.shape[0]
        k = np.full(n, -1, dtype=np.intp)
        todo = np.arange(n)
        for grid in self._grids(x, y):
            if not todo.size:
                break
            kk, d2, margin = nearest_in(self.segments, grid, x[todo], y[todo])
            # exact when nearer than the edge of the queried cells (every segment nearer
            # passes through them), less a hair for rounding
            ok = (kk >= 0) & (np.sqrt(d2) < margin * (1.0 - 1e-9) - 1e-9 * grid.cell_m)
            k[todo[ok]] = kk[ok]
            todo = todo[~ok]
        out_err = np.empty(n)
        out_tan = np.empty(n)
        out_s = np.empty(n)
        if todo.size:
            m = self.match_brute(x[todo], y[todo])
            out_err[todo], out_tan[todo], out_s[todo] = m.error_m, m.tangent_deg, m.s_m
        done = np.flatnonzero(k >= 0)
        kd = k[done]
        xd, yd = x[done], y[done]
        px = xd - self.ax[kd]
        py = yd - self.ay[kd]
        t, d2k = project(px, py, self.dx[kd], self.dy[kd], self.len2[kd])
        dist = np.sqrt(d2k)
        out_s[done] = self.cum[kd] + t * self.seg_len[kd]
        out_tan[done] = self.seg_bearing[kd]
        if self.closed:
            inside = (crossings_in(self.segments, self._bands(), xd, yd) % 2) == 1
            out_err[done] = np.where(inside, -dist, dist)
        else:
            cross = self.dx[kd] * py - self.dy[kd] * px
            out_err[done] = np.sign(cross) * dist
        return Match(out_err, out_tan, out_s)

    def _seg_of(self, s_m: F64) -> tuple[npt.NDArray[np.intp], F64]:
        s = _clip(np.asarray(s_m, dtype=np.float64), 0.0, self.length_m)
        k = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, self.dx.shape[0] - 1)
        return k, (s - self.cum[k]) / self.seg_len[k]

    def point_at(self, s_m: F64) -> tuple[F64, F64]:
        k, t = self._seg_of(s_m)
        return self.ax[k] + t * self.dx[k], self.ay[k] + t * self.dy[k]

    def tangent_at(self, s_m: F64) -> F64:
        k, _t = self._seg_of(s_m)
        return np.asarray(self.seg_bearing[k], dtype=np.float64)

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "kind": self.kind,
            "vertices_m": [[float(a), float(b)] for a, b in self.vertices],
            "length_m": self.length_m,
        }
        if self.kind == "polyline":
            out["closed"] = self.closed
        return out


class SineModel(PathModel):
    """v = a*sin(pi*u/b) along a baseline from `start_m` at compass `heading_deg`, 0 <= u <= L.

    (u, v) are baseline coordinates: u along the heading, v to its left. The default error is
    the perpendicular (closest-point) distance, positive left of the driving direction; the
    paper's mode (`error = "vertical"`) is v - a*sin(pi*u/b) at the point's own u.
    """

    kind = "sine"
    _TABLE = 4097
    #: local minima of the global search's grid refined per point (see `_global`)
    _GLOBAL_CANDIDATES = 8

    def __init__(self, spec: SinePath) -> None:
        self.spec = spec
        self.x0, self.y0 = float(spec.start_m[0]), float(spec.start_m[1])
        self.a = float(spec.amplitude_m)
        self.b = float(spec.half_period_m)
        self.k = math.pi / self.b
        self.base_len = float(spec.length_m)
        h = math.radians(spec.heading_deg)
        self.ux, self.uy = math.sin(h), math.cos(h)
        self.nx, self.ny = -math.cos(h), math.sin(h)
        self.vertical = spec.error == "vertical"
        # Arc length: the integrand sqrt(1 + (a k cos ku)^2) has period b, so one table over a
        # half period (cumulative trapezoid, 4096 steps) gives arc(u) for any u.
        u = np.linspace(0.0, self.b, self._TABLE)
        f = np.sqrt(1.0 + (self.a * self.k * np.cos(self.k * u)) ** 2)
        arc = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(u))])
        self._u_tab, self._arc_tab = u, arc
        self._arc_b = float(arc[-1])
        self.length_m = float(self.arc(np.array([self.base_len]))[0])
        # Within this distance of the curve the closest point is unique (below the reach:
        # min radius of curvature 1/(a k^2), and half of the ~b spacing of opposite lobes), so
        # Newton from the linearised foot point finds it; farther points get a global search.
        den = abs(self.a) * self.k**2
        rmin = math.inf if den < 1e-300 else 1.0 / den
        self._safe_m = 0.45 * min(rmin, 0.5 * self.b)

    # -- baseline <-> ENU
    def _to_uv(self, x: F64, y: F64) -> tuple[F64, F64]:
        dx, dy = x - self.x0, y - self.y0
        return dx * self.ux + dy * self.uy, dx * self.nx + dy * self.ny

    def _to_en(self, u: F64, v: F64) -> tuple[F64, F64]:
        return self.x0 + u * self.ux + v * self.nx, self.y0 + u * self.uy + v * self.ny

    def arc(self, u: F64) -> F64:
        """Arc length (m) of the curve from u = 0 to u (clamped to [0, L])."""
        uc = _clip(u, 0.0, self.base_len)
        q = np.floor(uc / self.b)
        # the table is uniform in u: index arithmetic instead of a binary search (np.interp)
        x = (uc - q * self.b) * ((self._TABLE - 1) / self.b)
        i = np.clip(x.astype(np.int64), 0, self._TABLE - 2)
        f = x - i
        tab = self._arc_tab
        return np.asarray(q * self._arc_b + tab[i] + f * (tab[i + 1] - tab[i]), dtype=np.float64)

    def u_of_arc(self, s: F64) -> F64:
        """Baseline coordinate u of the curve point at arc length s (inverse of `arc`)."""
        sc = _clip(np.asarray(s, dtype=np.float64), 0.0, self.length_m)
        q = np.floor(sc / self._arc_b)
        return np.asarray(
            q * self.b + np.interp(sc - q * self._arc_b, self._arc_tab, self._u_tab),
            dtype=np.float64,
        )

    def _tangent_u(self, w: F64) -> F64:
        slope = self.a * self.k * np.cos(self.k * w)
        return bearing_deg(self.ux + slope * self.nx, self.uy + slope * self.ny)

    def _newton(self, u: F64, v: F64, w: F64, lo: F64, hi: F64, iters: int) -> F64:
        a, k = self.a, self.k
        for _ in range(iters):
            sk, ck = np.sin(k * w), np.cos(k * w)
            r = a * sk - v
            g1 = (w - u) + r * a * k * ck
            g2 = 1.0 + (a * k * ck) ** 2 - r * a * k * k * sk
            # Gauss-Newton denominator where the Hessian is not positive: still a descent step
            g2 = np.where(g2 > 1e-12, g2, 1.0 + (a * k * ck) ** 2)
            w = _clip(w - g1 / g2, lo, hi)
        return w

    def _closest(self, u: F64, v: F64) -> tuple[F64, F64]:
        """Closest curve parameter w and distance for points (u, v) in baseline coordinates."""
        a, k, L = self.a, self.k, self.base_len
        uc = _clip(u, 0.0, L)
        dv = v - a * np.sin(k * uc)
        # The closest point is no farther than the vertical foot point (uc, f(uc)), so its
        # parameter lies within that distance of u.
        r0 = np.hypot(u - uc, dv)
        lo = _clip(u - r0, 0.0, L)
        hi = _clip(u + r0, 0.0, L)
        slope = a * k * np.cos(k * uc)
        w0 = _clip(uc + dv * slope / (1.0 + slope * slope), lo, hi)
        w = self._newton(u, v, w0, lo, hi, 2)
        # Newton converges quadratically from the linearised foot point: two steps are
        # enough near the curve; the few points still off get more
        sk, ck = np.sin(k * w), np.cos(k * w)
        r = a * sk - v
        res = np.abs((w - u) + r * (a * k) * ck)
        slow = np.flatnonzero(res > 1e-12 * (1.0 + np.abs(u)))
        if slow.size:
            w[slow] = self._newton(u[slow], v[slow], w[slow], lo[slow], hi[slow], 8)
            r[slow] = a * np.sin(k * w[slow]) - v[slow]
        d = np.hypot(w - u, r)
        # the path's ends are candidates too, for points whose window reaches an end
        near = np.flatnonzero((lo <= 0.0) | (hi >= L))
        if near.size:
            wn, dn, un, vn = w[near], d[near], u[near], v[near]
            for end in (0.0, L):
                de = np.hypot(end - un, a * math.sin(k * end) - vn)
                better = de < dn
                wn = np.where(better, end, wn)
                dn = np.where(better, de, dn)
            w[near], d[near] = wn, dn
        bad = np.flatnonzero(d > self._safe_m)
        if bad.size:
            wb, db = self._global(u[bad], v[bad], lo[bad], hi[bad])
            better = db < d[bad]
            w[bad] = np.where(better, wb, w[bad])
            d[bad] = np.where(better, db, d[bad])
        return w, d

    def _global(self, u: F64, v: F64, lo: F64, hi: F64) -> tuple[F64, F64]:
        """Closest point by a dense search over the whole admissible window, then Newton."""
        a, k = self.a, self.k
        step = self.b / 32.0
        w_best = np.empty_like(u)
        d_best = np.empty_like(u)
        # group by the number of grid points needed, so each group is one vectorised search
        m = np.maximum(3, np.ceil((hi - lo) / step).astype(np.int64) + 1)
        for count in np.unique(m):
            idx = np.flatnonzero(m == count)
            for j in range(0, idx.size, max(1, 4_000_000 // int(count))):
                sel = idx[j : j + max(1, 4_000_000 // int(count))]
                grid = lo[sel, None] + (hi[sel] - lo[sel])[:, None] * np.linspace(0.0, 1.0, count)
                dg = np.hypot(grid - u[sel, None], a * np.sin(k * grid) - v[sel, None])
                # Far from the curve the lobes' minima differ by less than the grid's error
                # (the distance bends by ~d x curvature between grid points), so the grid's
                # best point may lie in the wrong lobe: every local minimum of the grid, up
                # to `_GLOBAL_CANDIDATES` of the lowest, is refined and the closest kept
                is_min = np.ones(dg.shape, dtype=bool)
                is_min[:, 1:] &= dg[:, 1:] <= dg[:, :-1]
                is_min[:, :-1] &= dg[:, :-1] <= dg[:, 1:]
                n_c = min(self._GLOBAL_CANDIDATES, int(count))
                cand = np.argpartition(np.where(is_min, dg, np.inf), n_c - 1, axis=1)[:, :n_c]
                rows = np.arange(sel.size)[:, None]
                w0 = grid[rows, cand]  # (points, candidates)
                spacing = ((hi[sel] - lo[sel]) / (count - 1))[:, None]
                uu = np.broadcast_to(u[sel, None], w0.shape).ravel()
                vv = np.broadcast_to(v[sel, None], w0.shape).ravel()
                wl = np.maximum(lo[sel, None], w0 - spacing).ravel()
                wh = np.minimum(hi[sel, None], w0 + spacing).ravel()
                w = self._newton(uu, vv, w0.ravel(), wl, wh, 8)
                d = np.hypot(w - uu, a * np.sin(k * w) - vv).reshape(w0.shape)
                w = w.reshape(w0.shape)
                d_grid = dg[rows, cand]
                # (Newton stays within a grid step of its start; a grid point closer than
                # where it went is kept)
                w = np.where(d_grid < d, w0, w)
                d = np.minimum(d_grid, d)
                pick = np.argmin(d, axis=1)
                w_best[sel] = w[np.arange(sel.size), pick]
                d_best[sel] = d[np.arange(sel.size), pick]
        return w_best, d_best

    def match(self, east_m: F64, north_m: F64) -> Match:
        x = np.asarray(east_m, dtype=np.float64)
        y = np.asarray(north_m, dtype=np.float64)
        u, v = self._to_uv(x, y)
        if self.vertical:
            uc = _clip(u, 0.0, self.base_len)
            err = v - self.a * np.sin(self.k * u)
            return Match(err, self._tangent_u(uc), self.arc(uc))
        w, d = self._closest(u, v)
        # side: cross product of the curve tangent (1, f'(w)) with the offset (u - w, v - f(w))
        slope = self.a * self.k * np.cos(self.k * w)
        cross = (v - self.a * np.sin(self.k * w)) - slope * (u - w)
        return Match(np.sign(cross) * d, self._tangent_u(w), self.arc(w))

    def point_at(self, s_m: F64) -> tuple[F64, F64]:
        w = self.u_of_arc(s_m)
        return self._to_en(w, self.a * np.sin(self.k * w))

    def tangent_at(self, s_m: F64) -> F64:
        return self._tangent_u(self.u_of_arc(s_m))

    def describe(self) -> dict[str, Any]:
        return {
            "kind": "sine",
            "start_m": _pts(self.spec.start_m),
            "amplitude_m": self.a,
            "half_period_m": self.b,
            "baseline_length_m": self.base_len,
            "heading_deg": self.spec.heading_deg,
            "error": self.spec.error,
            "length_m": self.length_m,
        }


def match_many(
    models: list[PathModel | None], east_m: F64, north_m: F64, counts: list[int]
) -> list[Match | None]:
    """Each model's match of its own points: model i takes the next `counts[i]` points of
    `east_m`/`north_m` (None: no path, no match). Models matched in closed form (lines,
    circles: `match_params`) are matched in one call of their class's `match_with` per
    class, each point with its own model's parameters: the arithmetic of their `match`, so
    bitwise the same result; other kinds one by one. A live evaluator matches every due
    rover's new fixes at once this way: numpy costs per call, and each rover has ~4 fixes."""
    out: list[Match | None] = [None] * len(models)
    # (plain Python for the bookkeeping: a call has a handful of models of ~4 points each,
    # where each numpy call on tiny arrays costs more than the arithmetic)
    starts = [0]
    for c in counts:
        starts.append(starts[-1] + c)
    # class -> (indices of its models, their parameters)
    groups: dict[type[PathModel], tuple[list[int], list[tuple[float, ...]]]] = {}
    for i, m in enumerate(models):
        if m is None:
            continue
        params = m.match_params() if counts[i] else None
        if params is None:
            out[i] = m.match(east_m[starts[i] : starts[i + 1]], north_m[starts[i] : starts[i + 1]])
        else:
            g = groups.setdefault(type(m), ([], []))
            g[0].append(i)
            g[1].append(params)
    for cls, (group, params_of) in groups.items():
        k = [counts[i] for i in group]
        # the group's points, in group order, and each point's model parameters: one row of
        # parameters per model, repeated for its points (one table, not one array per column)
        idx = np.array([j for i in group for j in range(starts[i], starts[i + 1])], dtype=np.intp)
        table = np.repeat(np.array(params_of, dtype=np.float64), k, axis=0)
        mt = cls.match_with(east_m[idx], north_m[idx], *table.T)
        pos = 0
        for i, ki in zip(group, k, strict=True):
            sl = slice(pos, pos + ki)
            pos += ki
            out[i] = Match(mt.error_m[sl], mt.tangent_deg[sl], mt.s_m[sl])
    return out


def path_model(spec: PathSpec) -> PathModel:
    """The model of a trial path spec (circle, line, polygon, polyline or sine)."""
    if isinstance(spec, CirclePath):
        return CircleModel(spec)
    if isinstance(spec, LinePath):
        return LineModel(spec)
    if isinstance(spec, PolygonPath):
        return PolylineModel(spec.vertices_m, True, "polygon")
    if isinstance(spec, PolylinePath):
        return PolylineModel(spec.vertices_m, spec.closed, "polyline")
    if isinstance(spec, SinePath):
        return SineModel(spec)
    raise TypeError(f"unknown path spec {spec!r}")
