"""Nearest segments of a long polyline without comparing every point with every segment
(pure numpy), and the two expressions every polyline match uses.

`project` (a point's projection onto a segment and its squared distance) and `crosses` (the
even-odd crossing test) are the only forms of these computations: the brute-force matcher
(evaluator.paths.PolylineModel) applies them to every (point, segment) pair, the indexed one
(`SegmentGrid`, `Bands`) to the candidate pairs, so the two give the same values bit for bit.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
#: candidate pairs handled per chunk of points (bounds the temporaries)
PAIRS = 1 << 22


class Segments(NamedTuple):
    """A polyline's segments: start (ax, ay), direction (dx, dy) and squared length (m)."""

    ax: F64
    ay: F64
    dx: F64
    dy: F64
    len2: F64


def project(px: F64, py: F64, dx: F64, dy: F64, len2: F64) -> tuple[F64, F64]:
    """(t, d2) of points (px, py) relative to a segment's start, for segments along (dx, dy)
    of squared length len2 (arrays that broadcast): the position of the nearest point of the
    segment (0..1) and the squared distance (m^2) to it."""
    t = np.minimum(np.maximum((px * dx + py * dy) / len2, 0.0), 1.0)
    qx = px - t * dx
    qy = py - t * dy
    return t, qx * qx + qy * qy


def crosses(x: F64, y: F64, ax: F64, ay: F64, by: F64, dx: F64) -> npt.NDArray[np.bool_]:
    """Whether the ray from (x, y) towards +east crosses the edge from (ax, ay) to
    (ax + dx, by) (half-open in y: the even-odd rule counts a vertex once)."""
    cond = (ay > y) != (by > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = ax + (y - ay) * dx / (by - ay)
    return np.asarray(cond & (x < xint))


class SegmentGrid:
    """Segments by uniform square cell (sparse: sorted cell keys, each with the ids of the
    segments passing through it, in increasing order). A segment is cut into pieces no
    longer than a cell and registered in every cell of each piece's bounding box (widened
    by a hair against rounding): a superset of the cells it passes through."""

    def __init__(self, ax: F64, ay: F64, dx: F64, dy: F64, cell_m: float) -> None:
        self.cell_m = c = float(cell_m)
        bx = ax + dx
        by = ay + dy
        self.x0 = float(min(ax.min(), bx.min()))
        self.y0 = float(min(ay.min(), by.min()))
        npc = np.maximum(1, np.ceil(np.hypot(dx, dy) / c)).astype(np.int64)
        seg = np.repeat(np.arange(dx.shape[0]), npc)
        piece = np.arange(seg.shape[0]) - np.repeat(np.cumsum(npc) - npc, npc)
        f0 = piece / npc[seg]
        f1 = (piece + 1) / npc[seg]
        xa, xb = ax[seg] + f0 * dx[seg], ax[seg] + f1 * dx[seg]
        ya, yb = ay[seg] + f0 * dy[seg], ay[seg] + f1 * dy[seg]
        m = 1e-6 * c
        ix_lo = np.floor((np.minimum(xa, xb) - m - self.x0) / c).astype(np.int64)
        ix_hi = np.floor((np.maximum(xa, xb) + m - self.x0) / c).astype(np.int64)
        iy_lo = np.floor((np.minimum(ya, yb) - m - self.y0) / c).astype(np.int64)
        iy_hi = np.floor((np.maximum(ya, yb) + m - self.y0) / c).astype(np.int64)
        # cell (ix, iy) -> key (ix + 2) * ny + (iy + 2): keys >= 0 for the cells around too
        self.nx = int(ix_hi.max()) + 4
        self.ny = int(iy_hi.max()) + 4
        keys: list[npt.NDArray[np.int64]] = []
        segs: list[npt.NDArray[np.int64]] = []
        span_x = int((ix_hi - ix_lo).max()) + 1
        span_y = int((iy_hi - iy_lo).max()) + 1
        for ox in range(span_x):
            for oy in range(span_y):
                sel = (ix_lo + ox <= ix_hi) & (iy_lo + oy <= iy_hi)
                keys.append((ix_lo[sel] + ox + 2) * self.ny + (iy_lo[sel] + oy + 2))
                segs.append(seg[sel])
        key = np.concatenate(keys)
        sg = np.concatenate(segs)
        order = np.lexsort((sg, key))
        key, sg = key[order], sg[order]
        keep = np.ones(key.shape, dtype=bool)
        keep[1:] = (key[1:] != key[:-1]) | (sg[1:] != sg[:-1])
        key, sg = key[keep], sg[keep]
        self.keys, first = np.unique(key, return_index=True)
        self.start = first.astype(np.int64)
        self.count = np.diff(np.append(self.start, key.shape[0])).astype(np.int64)
        self.segs = sg.astype(np.intp)

    def candidates(
        self, x: F64, y: F64
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], F64]:
        """(start into `segs`, count) of the 2x2 cells around each point, shape (n, 4) (the
        cells covering the square of half-width half a cell centred on the point), and the
        distance (m) from each point to the edge of those cells (0 off the grid)."""
        c = self.cell_m
        gx = (x - self.x0) / c - 0.5
        gy = (y - self.y0) / c - 0.5
        inside = (gx > -3.0) & (gx < self.nx) & (gy > -3.0) & (gy < self.ny)
        ix = np.where(inside, np.floor(gx), -10.0).astype(np.int64)
        iy = np.where(inside, np.floor(gy), -10.0).astype(np.int64)
        start = np.zeros((x.shape[0], 4), dtype=np.int64)
        count = np.zeros((x.shape[0], 4), dtype=np.int64)
        for j, (ox, oy) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            cx = ix + ox + 2
            cy = iy + oy + 2
            ok = inside & (cx >= 0) & (cx < self.nx) & (cy >= 0) & (cy < self.ny)
            key = np.where(ok, cx * self.ny + cy, -1)
            pos = np.minimum(np.searchsorted(self.keys, key), self.keys.shape[0] - 1)
            hit = ok & (self.keys[pos] == key)
            start[:, j] = np.where(hit, self.start[pos], 0)
            count[:, j] = np.where(hit, self.count[pos], 0)
        # the cells span [ix, ix + 2) in cell units, the point is at gx + 0.5
        fx = gx - ix
        fy = gy - iy
        margin = np.where(
            inside,
            np.minimum(np.minimum(fx + 0.5, 1.5 - fx), np.minimum(fy + 0.5, 1.5 - fy)) * c,
            0.0,
        )
        return start, count, margin


class Bands:
    """The non-horizontal edges of a closed polyline by horizontal band (as many bands as
    edges): an edge is in every band its y-range touches, so a point's band holds every
    edge whose crossing condition (one end above the point, one not) can hold."""

    def __init__(self, ay: F64, by: F64) -> None:
        ylo = np.minimum(ay, by)
        yhi = np.maximum(ay, by)
        self.y0 = float(ylo.min())
        span = float(yhi.max()) - self.y0
        self.nb = max(1, ay.shape[0])
        self.h = span / self.nb if span > 0 else 1.0
        edges = (ay != by).nonzero()[0]
        b_lo = np.floor((ylo[edges] - self.y0) / self.h).astype(np.int64)
        b_hi = np.floor((yhi[edges] - self.y0) / self.h).astype(np.int64)
        n = b_hi - b_lo + 1
        seg = np.repeat(edges, n)
        band = np.repeat(b_lo, n) + (np.arange(seg.shape[0]) - np.repeat(np.cumsum(n) - n, n))
        order = np.lexsort((seg, band))
        band, seg = band[order], seg[order]
        self.segs = seg.astype(np.intp)
        nbands = int(band.max()) + 1 if band.size else 1
        self.count = np.bincount(band, minlength=nbands).astype(np.int64)
        self.start = (np.cumsum(self.count) - self.count).astype(np.int64)

    def candidates(self, y: F64) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """(start into `segs`, count) of each point's band (count 0 outside every band)."""
        g = (y - self.y0) / self.h
        ok = (g >= 0.0) & (g < self.count.shape[0])
        b = np.where(ok, np.floor(g), 0.0).astype(np.int64)
        return np.where(ok, self.start[b], 0), np.where(ok, self.count[b], 0)


def nearest_in(
    sg: Segments, grid: SegmentGrid, x: F64, y: F64
) -> tuple[npt.NDArray[np.intp], F64, F64]:
    """(nearest candidate segment or -1, its squared distance, the distance from the
    point to the edge of its queried cells) of each point among the segments of its
    2x2 grid cells."""
    n = x.shape[0]
    k_out = np.full(n, -1, dtype=np.intp)
    d2_out = np.full(n, np.inf)
    start, count, margin = grid.candidates(x, y)  # (n, 4), (n, 4), (n,)
    per_point = count.sum(axis=1)
    cum = np.cumsum(per_point)
    lo = 0
    while lo < n:
        # a chunk of points with at most ~PAIRS candidate pairs (one point may exceed it)
        base = cum[lo - 1] if lo else 0
        hi = max(lo + 1, int(np.searchsorted(cum, base + PAIRS, side="right")))
        hi = min(hi, n)
        cnt = count[lo:hi].ravel()
        total = int(cnt.sum())
        if total:
            # position in the grid's lists of each (point, candidate) pair
            first = np.cumsum(cnt) - cnt
            at = np.repeat(start[lo:hi].ravel() - first, cnt) + np.arange(total)
            seg = grid.segs[at]
            pp = per_point[lo:hi]
            pt = np.repeat(np.arange(hi - lo), pp)
            px = np.repeat(x[lo:hi], pp) - sg.ax[seg]
            py = np.repeat(y[lo:hi], pp) - sg.ay[seg]
            _t, d2 = project(px, py, sg.dx[seg], sg.dy[seg], sg.len2[seg])
            has = (per_point[lo:hi] > 0).nonzero()[0]
            offs = (np.cumsum(per_point[lo:hi]) - per_point[lo:hi])[has]
            best = np.minimum.reduceat(d2, offs)
            full = np.full(hi - lo, np.inf)
            full[has] = best
            # lowest segment index among the exact minima (np.argmin's tie rule)
            kmin = np.minimum.reduceat(np.where(d2 == full[pt], seg, np.iinfo(np.intp).max), offs)
            k_out[lo + has] = kmin
            d2_out[lo + has] = best
        lo = hi
    return k_out, d2_out, margin


def crossings_in(sg: Segments, bands: Bands, x: F64, y: F64) -> npt.NDArray[np.int64]:
    """Even-odd crossings of the ray from each point towards +east with the edges
    (`crosses`), among the edges of the point's horizontal band (the only ones whose
    crossing condition can hold)."""
    n = x.shape[0]
    out = np.zeros(n, dtype=np.int64)
    start, count = bands.candidates(y)
    cum = np.cumsum(count)
    by_all = sg.ay + sg.dy
    lo = 0
    while lo < n:
        base = cum[lo - 1] if lo else 0
        hi = min(n, max(lo + 1, int(np.searchsorted(cum, base + PAIRS, side="right"))))
        cnt = count[lo:hi]
        total = int(cnt.sum())
        if total:
            pt = np.repeat(np.arange(hi - lo), cnt)
            first = np.cumsum(cnt) - cnt
            seg = bands.segs[np.repeat(start[lo:hi], cnt) + (np.arange(total) - first[pt])]
            yy = y[lo:hi][pt]
            hit = crosses(x[lo:hi][pt], yy, sg.ax[seg], sg.ay[seg], by_all[seg], sg.dx[seg])
            out[lo:hi] = np.bincount(pt, weights=hit, minlength=hi - lo).astype(np.int64)
        lo = hi
    return out
