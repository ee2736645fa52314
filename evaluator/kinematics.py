"""Streaming-friendly kinematic helpers shared by the run metrics, static test and segmenter.

Each class keeps only the few past points it needs, so feeding the data in any chunks gives the
same per-point results as feeding it at once.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

#: points closer than this (m) to the previous one are skipped for curvature and course
#: (about the precision of an RTK fix: closer points give curvature and bearing of pure noise)
MIN_STEP_M = 0.01
_EMPTY: F64 = np.empty(0)
_NAN1: F64 = np.array([math.nan])
#: the smallest positive double: a divisor that leaves every positive one as it is
_TINY = 5e-324
#: the resampler fills a step between two fixes with at most this many points; a longer step
#: is a gap in the data, not a driven curve (and filling it would cost without bound)
MAX_POINTS_PER_STEP = 256
#: tracks of more new vertices than this are resampled alone, not padded into a batch
PAD_ROW_MAX = 64


class WindowSpeed:
    """Speed (m/s) of each point from its displacement over at least `window_s` seconds.

    For point i: the latest earlier point j with t_j <= t_i - window; when there is none yet,
    the first point. NaN for the first point and for zero time differences. Averaging over a
    window keeps receiver noise (about 1 cm per fix) from looking like motion at 5-20 Hz.
    """

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_ns = round(window_s * 1e9)
        self._t = np.empty(0, dtype=np.int64)
        self._e = np.empty(0)
        self._n = np.empty(0)
        self._first: tuple[int, float, float] | None = None

    def update(self, t_ns: I64, east_m: F64, north_m: F64) -> F64:
        """Speeds (m/s) of the new points, which follow the previous ones in time."""
        if t_ns.size == 0:
            return np.empty(0)
        if self._first is None:
            self._first = (int(t_ns[0]), float(east_m[0]), float(north_m[0]))
        tt = np.concatenate([self._t, t_ns])
        ee = np.concatenate([self._e, east_m])
        nn = np.concatenate([self._n, north_m])
        j = np.searchsorted(tt, t_ns - self.window_ns, side="right") - 1
        has = j >= 0
        jc = np.where(has, j, 0)
        t0, e0, n0 = self._first
        jt = np.where(has, tt[jc], t0)
        je = np.where(has, ee[jc], e0)
        jn = np.where(has, nn[jc], n0)
        dt_s = (t_ns - jt).astype(np.float64) * 1e-9
        dist = np.hypot(east_m - je, north_m - jn)
        with np.errstate(divide="ignore", invalid="ignore"):
            v = np.where(dt_s > 0, dist / dt_s, np.nan)
        keep = max(0, int(np.searchsorted(tt, tt[-1] - self.window_ns, side="right")) - 1)
        self._t, self._e, self._n = tt[keep:], ee[keep:], nn[keep:]
        return np.asarray(v, dtype=np.float64)


class StretchWindow:
    """Displacement of each point over a window of at least `window_s` seconds, within a
    stretch of consecutive used fixes.

    For point i: the latest earlier point j of the same stretch with t_j <= t_i - window; a
    point with no such j (the first `window_s` of a stretch) has none. A stretch ends where a
    fix below the quality threshold lies between two used ones, or where GNSS time goes back
    (`brk`, the caller's), so a spell of float fixes is never spanned by a chord. Averaging
    over a second keeps receiver noise (about 1 cm per fix) from dominating speeds and
    headings of slow rovers logged at 5-20 Hz.
    """

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_ns = round(window_s * 1e9)
        self._t = np.empty(0, dtype=np.int64)
        self._e = np.empty(0)
        self._n = np.empty(0)

    def update(
        self, t_ns: I64, east_m: F64, north_m: F64, brk: npt.NDArray[np.bool_]
    ) -> tuple[F64, F64, F64, npt.NDArray[np.bool_]]:
        """(d_east_m, d_north_m, dt_s, ok) from each new point's window start to it; `brk[i]`
        says a stretch ends before point i. Where not ok the other values are meaningless."""
        return stretch_windows([self], t_ns, east_m, north_m, brk, [int(t_ns.size)])


def segments(counts: list[int]) -> tuple[I64, I64]:
    """(starts, ends) of consecutive segments (rows of several tracks) of these sizes."""
    cnt = np.asarray(counts, dtype=np.int64)
    ends = cnt.cumsum()
    return ends - cnt, ends


def stretch_windows(
    wins: list[StretchWindow],
    t_ns: I64,
    east_m: F64,
    north_m: F64,
    brk: npt.NDArray[np.bool_],
    counts: list[int],
) -> tuple[F64, F64, F64, npt.NDArray[np.bool_]]:
    """`StretchWindow.update` of several windows at once (one numpy pass for all): the new
    points of window i are the next `counts[i]` rows of the arrays (a count may be 0)."""
    m = int(t_ns.size)
    if m == 0:
        return _EMPTY, _EMPTY, _EMPTY, np.zeros(0, dtype=bool)
    w = wins[0].window_ns
    starts, ends = segments(counts)
    st, en = starts.tolist(), ends.tolist()
    # each window's history, then its new points
    pt: list[I64] = []
    pe: list[F64] = []
    pn: list[F64] = []
    hist = []
    for win, a, b in zip(wins, st, en, strict=True):
        pt += (win._t, t_ns[a:b])
        pe += (win._e, east_m[a:b])
        pn += (win._n, north_m[a:b])
        hist.append(win._t.size)
    tt = np.concatenate(pt)
    ee = np.concatenate(pe)
    nn = np.concatenate(pn)
    h = np.asarray(hist, dtype=np.int64)
    cnt = ends - starts
    base = (h + cnt).cumsum() - (h + cnt)  # where each window's rows begin
    new_pos = np.arange(m, dtype=np.int64) + (base + h - starts).repeat(cnt)
    # a search key that never decreases: time within a stretch, a step of more than a
    # window from one stretch (or window) to the next, so a window reaching back before its
    # stretch lands before the stretch's first point (`first`) and is refused
    key = np.empty(tt.size, dtype=np.int64)
    key[0] = 0
    np.subtract(tt[1:], tt[:-1], out=key[1:])
    starts_row = np.zeros(tt.size, dtype=bool)
    starts_row[new_pos[brk]] = True
    starts_row[base[(h + cnt) > 0]] = True  # (each history is one stretch)
    key[starts_row] = w + 1
    key.cumsum(out=key)
    first_all = np.maximum.accumulate(np.where(starts_row, np.arange(tt.size), 0))
    kn = key[new_pos]
    j = key.searchsorted(kn - w, side="right") - 1
    first = first_all[new_pos]
    # keep each window's last stretch's points a future window may start at
    last = (base + h + cnt - 1)[cnt > 0]
    keep = np.maximum(first_all[last], key.searchsorted(key[last] - w, side="right") - 1)
    for win, a, b in zip(
        [x for x, c in zip(wins, cnt.tolist(), strict=True) if c], keep.tolist(),
        (last + 1).tolist(), strict=True,
    ):  # fmt: skip
        win._t, win._e, win._n = tt[a:b], ee[a:b], nn[a:b]
    # (where j < first, j may be -1: its values are meaningless, as documented)
    return east_m - ee[j], north_m - nn[j], (t_ns - tt[j]) * 1e-9, j >= first


def thin_many(
    lasts: list[tuple[float, float] | None],
    x: F64,
    y: F64,
    counts: list[int],
    min_step_m: float,
) -> tuple[npt.NDArray[np.bool_], list[tuple[float, float] | None]]:
    """Mask of the points kept when each point must be at least `min_step_m` from the
    previously *kept* one of its track (dense slow logs keep every k-th point instead of
    losing all of them), for several tracks at once: track i's points are the next
    `counts[i]` rows, its last kept point `lasts[i]` (None before the first). Returns the
    mask and each track's new last kept point. Vectorised where every step is long enough
    (each point is then kept); a plain loop only over a track's points from its first short
    step on."""
    m = int(x.size)
    keep = np.ones(m, dtype=bool)
    if m == 0:
        return keep, list(lasts)
    starts, ends = segments(counts)
    st, en = starts.tolist(), ends.tolist()
    # each point after the one before it (a track's first after its last kept point, or
    # after itself)
    x0, y0 = x[np.minimum(starts, m - 1)].tolist(), y[np.minimum(starts, m - 1)].tolist()
    lx = [p[0] if p is not None else a for p, a in zip(lasts, x0, strict=True)]
    ly = [p[1] if p is not None else a for p, a in zip(lasts, y0, strict=True)]
    px = np.empty(m)
    py = np.empty(m)
    px[1:], py[1:] = x[:-1], y[:-1]
    nz = [i for i, c in enumerate(counts) if c]
    px[starts[nz]] = [lx[i] for i in nz]
    py[starts[nz]] = [ly[i] for i in nz]
    short = np.hypot(x - px, y - py) < min_step_m
    short[[st[i] for i in nz if lasts[i] is None]] = False
    out = list(lasts)
    sh = np.flatnonzero(short)
    if sh.size:
        xs, ys = x.tolist(), y.tolist()
        keep_l = keep.tolist()
        hyp = math.hypot
        k = 0
        sh_l = sh.tolist()
        for i in nz:
            a, b = st[i], en[i]
            while k < len(sh_l) and sh_l[k] < a:
                k += 1
            if k == len(sh_l) or sh_l[k] >= b:
                continue
            i0 = sh_l[k]
            kx, ky = (xs[i0 - 1], ys[i0 - 1]) if i0 > a else (lx[i], ly[i])
            for r in range(i0, b):
                if hyp(xs[r] - kx, ys[r] - ky) >= min_step_m:
                    kx, ky = xs[r], ys[r]
                else:
                    keep_l[r] = False
            out[i] = (kx, ky)
        keep = np.asarray(keep_l, dtype=bool)
    # a track whose last point was kept ends there
    last_kept = keep[ends[nz] - 1].tolist()
    xe, ye = x[ends[nz] - 1].tolist(), y[ends[nz] - 1].tolist()
    for i, kept, a, b in zip(nz, last_kept, xe, ye, strict=True):
        if kept:
            out[i] = (a, b)
    return keep, out


class Curvature:
    """Running sum of squared three-point curvature k = 1 / circumradius (signed, 1/m).

    Points closer than `min_step_m` to the previous raw point are skipped; a triple of
    consecutive kept points counts only when both of its chords are at least `min_step_m`.
    k = 2 * cross(b - a, c - b) / (|b - a| |c - b| |c - a|), positive for a left turn.
    """

    def __init__(self, min_step_m: float = MIN_STEP_M) -> None:
        self.min_step_m = min_step_m
        # the last two kept points (a triple may span the previous update's points)
        self._kx: F64 = _EMPTY
        self._ky: F64 = _EMPTY
        self.sum_k2 = 0.0
        self.n = 0

    def update(self, x: F64, y: F64) -> None:
        """Add kept points (already thinned by the caller, or resampled ones)."""
        curvatures([self], x, y, [int(x.size)])

    def energy(self) -> float | None:
        """B_E = mean(k^2) (1/m^2), None without any valid triple."""
        return self.sum_k2 / self.n if self.n else None


def curvatures(curvs: list[Curvature], x: F64, y: F64, counts: list[int]) -> None:
    """`Curvature.update` of several tracks at once (one numpy pass for all): track i's new
    points are the next `counts[i]` rows (a count may be 0)."""
    if x.size == 0:
        return
    min_step = curvs[0].min_step_m
    starts, ends = segments(counts)
    px: list[F64] = []
    py: list[F64] = []
    rows = []
    for c, a, b in zip(curvs, starts.tolist(), ends.tolist(), strict=True):
        px += (c._kx, x[a:b])
        py += (c._ky, y[a:b])
        rows.append(c._kx.size + b - a)
    kx = np.concatenate(px)
    ky = np.concatenate(py)
    nrow = np.asarray(rows, dtype=np.int64)
    seg = np.arange(len(curvs)).repeat(nrow)
    if kx.size >= 3:
        ux, uy = kx[1:] - kx[:-1], ky[1:] - ky[:-1]  # chords a->b, then b->c
        chord = np.hypot(ux, uy)
        long = chord >= min_step
        ac = np.hypot(kx[2:] - kx[:-2], ky[2:] - ky[:-2])
        # a triple of one track whose chords are both long enough
        ok = long[:-1] & long[1:] & (ac > 0) & (seg[2:] == seg[:-2])
        # k / 2 = cross / (|ab| |bc| |ac|); a triple that does not count adds nothing,
        # also where it spans the resampler's NaN break (its cross product is NaN)
        den = np.where(ok, chord[:-1] * chord[1:] * ac, np.inf)
        half_k = (ux[:-1] * uy[1:] - uy[:-1] * ux[1:]) / den
        k2 = np.where(ok, half_k * half_k, 0.0)
        sums = np.bincount(seg[2:], weights=k2, minlength=len(curvs)).tolist()
        ns = np.bincount(seg[2:][ok], minlength=len(curvs)).tolist()
        for c, s2, n in zip(curvs, sums, ns, strict=True):
            c.sum_k2 += 4.0 * s2
            c.n += n
    # each track's last two kept points (a triple may span this update's points)
    end = nrow.cumsum()
    for c, e, r in zip(curvs, end.tolist(), rows, strict=True):
        if r:
            c._kx, c._ky = kx[max(e - r, e - 2) : e], ky[max(e - r, e - 2) : e]


class Resampler:
    """Points every `spacing_m` of arc length along a polyline fed in pieces.

    The cumulative arc length is one sequential sum, continued exactly across pieces, so the
    resampled points do not depend on how the input was split. A step between two vertices
    longer than `MAX_POINTS_PER_STEP` spacings (a gap in the data, not a driven curve) is not
    filled: the resampled track breaks there (a NaN point, which no curvature triple spans)
    and starts afresh at the vertex after it, so the number of points is bounded by
    `MAX_POINTS_PER_STEP` per vertex whatever the geometry.
    """

    def __init__(self, spacing_m: float) -> None:
        if not spacing_m > 0 or not math.isfinite(spacing_m):
            raise ValueError(
                f"resample spacing must be a positive number of metres, got {spacing_m}"
            )
        self.spacing_m = spacing_m
        self.max_step_m = MAX_POINTS_PER_STEP * spacing_m
        self._restart()

    def _restart(self) -> None:
        #: the last vertex (x, y; None before the first) and its arc length
        self._last: tuple[float, float] | None = None
        self._s_end = 0.0
        #: index of the next resampled point (at arc length index x spacing)
        self._next_j = 0

    def update(self, x: F64, y: F64) -> tuple[F64, F64]:
        """The resampled points reached by these new polyline vertices (NaN marks a break):
        `resample_many` of this one."""
        rx, ry, _k = resample_many([self], x, y, [int(x.size)])
        return rx, ry

    def _update_long(self, xx: F64, yy: F64, step: F64) -> tuple[F64, F64]:
        """`update` of the vertices xx[1:] (following xx[0] by `step`) where some step is
        longer than `max_step_m`: the track breaks there and starts afresh."""
        m = int(step.size)
        long = (step > self.max_step_m).nonzero()[0]
        xs: list[F64] = []
        ys: list[F64] = []
        a = 0
        for i in [*long.tolist(), m]:
            if i > a:
                rx, ry, _k = _pieces([self], [xx[a : i + 1]], [yy[a : i + 1]], [step[a:i]])
                xs.append(rx)
                ys.append(ry)
            if i == m:
                break
            xs.append(_NAN1)
            ys.append(_NAN1)
            self._restart()
            # the track starts afresh at vertex i: it follows itself
            xx[i], yy[i], step[i] = xx[i + 1], yy[i + 1], 0.0
            a = i
        return np.concatenate(xs), np.concatenate(ys)


def resample_many(
    rs: list[Resampler], x: F64, y: F64, counts: list[int]
) -> tuple[F64, F64, list[int]]:
    """`Resampler.update` of several tracks at once: track i's new vertices are the next
    `counts[i]` rows. Returns the resampled points of all, in track order, and how many are
    each track's."""
    if x.size == 0:
        return _EMPTY, _EMPTY, [0] * len(rs)
    starts, ends = segments(counts)
    st_l, en_l = starts.tolist(), ends.tolist()
    # each vertex after the one before it (a track's first after its last one, or after
    # itself when the track starts here): step[i] leads to x[i]
    nz = [i for i, c in enumerate(counts) if c]
    x0, y0 = x[starts[nz]].tolist(), y[starts[nz]].tolist()
    px = np.empty(x.size)
    py = np.empty(y.size)
    px[1:], py[1:] = x[:-1], y[:-1]
    lasts = [rs[i]._last for i in nz]
    px[starts[nz]] = [p[0] if p is not None else a for p, a in zip(lasts, x0, strict=True)]
    py[starts[nz]] = [p[1] if p is not None else a for p, a in zip(lasts, y0, strict=True)]
    step = np.hypot(x - px, y - py)
    longest = np.maximum.reduceat(step, starts[nz]).tolist()
    plain = [i for i, mx in zip(nz, longest, strict=True) if not mx > rs[i].max_step_m]
    out: dict[int, tuple[F64, F64]] = {}
    # the short tracks in one padded batch, each long one (a backlog, a file) alone: the
    # padding stays within PAD_ROW_MAX columns a track
    groups = [[i for i in plain if counts[i] <= PAD_ROW_MAX]]
    groups += [[i] for i in plain if counts[i] > PAD_ROW_MAX]
    for group in groups:
        if group:
            _plain_pieces(rs, group, px, py, x, y, step, st_l, en_l, out)
    for i in nz:
        if i not in out:
            a, b = st_l[i], en_l[i]
            # (copies: it restarts the track in place at each long step)
            out[i] = rs[i]._update_long(
                _after_prev(px, x, a, b), _after_prev(py, y, a, b), step[a:b].copy()
            )
    parts = [out[i] for i in range(len(rs)) if i in out]
    if not parts:
        return _EMPTY, _EMPTY, [0] * len(rs)
    return (
        np.concatenate([p[0] for p in parts]),
        np.concatenate([p[1] for p in parts]),
        [out[i][0].size if i in out else 0 for i in range(len(rs))],
    )


def _plain_pieces(
    rs: list[Resampler],
    plain: list[int],
    px: F64,
    py: F64,
    x: F64,
    y: F64,
    step: F64,
    st_l: list[int],
    en_l: list[int],
    out: dict[int, tuple[F64, F64]],
) -> None:
    """`_pieces` of the tracks `plain` (no long step), each after its previous vertex."""
    xx = [_after_prev(px, x, st_l[i], en_l[i]) for i in plain]
    yy = [_after_prev(py, y, st_l[i], en_l[i]) for i in plain]
    rx, ry, k = _pieces([rs[i] for i in plain], xx, yy, [step[st_l[i] : en_l[i]] for i in plain])
    at = 0
    for i, n in zip(plain, k, strict=True):
        out[i] = (rx[at : at + n], ry[at : at + n])
        at += n


def _after_prev(prev: F64, v: F64, a: int, b: int) -> F64:
    """A track's new vertices v[a:b] after the one before its first (`prev[a]`)."""
    return np.concatenate((prev[a : a + 1], v[a:b]))


def _count_below(s: F64, row: I64, tgt: F64) -> I64:
    """For each target, the number of values of its row of `s` (sorted) below it. One row
    (a long track, resampled alone): a search; a batch of short rows (at most PAD_ROW_MAX + 1
    columns): one comparison of each target with its row, bounded by that width."""
    if s.shape[0] == 1:
        return np.asarray(s[0].searchsorted(tgt, side="left"), dtype=np.int64)
    return np.asarray(np.count_nonzero(s[row] < tgt[:, None], axis=1), dtype=np.int64)


def _pieces(
    rs: list[Resampler], xx: list[F64], yy: list[F64], step: list[F64]
) -> tuple[F64, F64, list[int]]:
    """The resampled points of vertices xx[i][1:], which follow xx[i][0] by step[i] (none
    longer than `max_step_m`), for each track i at once. Each track's arc length is one
    sequential sum continued from its last piece: a row of a padded 2-D cumulative sum (the
    padding adds exact zeros), so no split changes it."""
    n_r = len(rs)
    k = np.asarray([a.size for a in step], dtype=np.int64)
    width = int(k.max()) + 1
    col = np.arange(width)
    fill = col[None, :] <= k[:, None]  # row i: its s_end, then its k[i] steps
    s2 = np.zeros((n_r, width))
    s2[fill] = np.concatenate(
        [v for r, st in zip(rs, step, strict=True) for v in ((r._s_end,), st)]
    )
    s = s2.cumsum(axis=1)
    x2 = np.zeros((n_r, width))
    y2 = np.zeros((n_r, width))
    x2[fill] = np.concatenate(xx)
    y2[fill] = np.concatenate(yy)
    rows = np.arange(n_r)
    s_end = s[rows, k]
    sp = np.asarray([r.spacing_m for r in rs])
    j0 = np.asarray([r._next_j for r in rs], dtype=np.int64)
    # the last target at or before s_end (floor, corrected where a product rounds across)
    j1 = np.floor(s_end / sp).astype(np.int64)
    for _ in range(2):
        j1 -= j1 * sp > s_end
        j1 += (j1 + 1) * sp <= s_end
    n_t = np.maximum(j1 - j0 + 1, 0)
    for r, se, lx, ly, j in zip(
        rs, s_end.tolist(), x2[rows, k].tolist(), y2[rows, k].tolist(), (j1 + 1).tolist(),
        strict=True,
    ):  # fmt: skip
        r._s_end = se
        r._last = (lx, ly)
        if j > r._next_j:
            r._next_j = j
    tot = int(n_t.sum())
    if tot == 0:
        return _EMPTY, _EMPTY, [0] * n_r
    row = rows.repeat(n_t)
    first = n_t.cumsum() - n_t
    tgt = (j0.repeat(n_t) + np.arange(tot) - first.repeat(n_t)).astype(np.float64) * sp[row]
    # between the last vertex before each target and the first at or past it; s1 > s0 but
    # for the track's first target, at s0 = s1 = 0: its first vertex (f = 0)
    i1 = np.maximum(_count_below(s, row, tgt), 1)
    i0 = i1 - 1
    s0 = s[row, i0]
    f = (tgt - s0) / np.maximum(s[row, i1] - s0, _TINY)
    rx = x2[row, i0] + f * (x2[row, i1] - x2[row, i0])
    ry = y2[row, i0] + f * (y2[row, i1] - y2[row, i0])
    return rx, ry, n_t.tolist()
