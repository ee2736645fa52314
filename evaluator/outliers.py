"""Outlier fixes: positions no vehicle can reach and GNSS times far outside the run.

Receivers now and then emit a fix that is not a position of the rover at all: latitude 0,
longitude 0 with RTK quality (a bad first fix, a firmware fault), or a date years ahead (a
week-number rollover). Taken as a path, one such fix adds thousands of kilometres of length,
millions of resampled points and a cross-track error of continents. Such a fix is an
*outlier*: counted by reason, shown in the report, and left out of every metric.

The rule decides each fix from the fixes before it only (so any split of the stream into
chunks gives the same answer: the live evaluator and `navtest evaluate` agree), against the
*anchor*, the latest fix that was not an outlier. For a fix with a position (quality not
invalid, latitude and longitude finite and in range), in this order:

- ``zero_position``: latitude and longitude both exactly 0 (the "null island" a receiver
  reports when it has no position; no trial takes place there);
- ``time_jump``: its GNSS time is more than `MAX_TIME_JUMP_S` (12 h) after or before the
  anchor's (a run does not pause for half a day; receivers' rollover dates are years off);
- ``position_jump``: its horizontal distance from the anchor exceeds
  `MAX_SPEED_MPS` x (time since the anchor) + `JUMP_SLACK_M`, i.e. a speed of more than
  100 m/s (360 km/h) beyond 100 m of slack for single-point and float fixes.

A fix that is not an outlier becomes the anchor. So that a bad *anchor* (the very first fix
being the one that was off) cannot turn every later, real fix into an outlier, a streak of
`REANCHOR_AFTER` consecutive outliers each consistent with the one before it (the same time
and distance tests between them) makes the last of them the new anchor; it and the fixes
after it are then used, the streak's earlier fixes stay outliers. Fixes without a position
are not judged (the quality filter leaves them out anyway).

Distances are computed on the sphere (equirectangular about the two latitudes' mean, exact
enough at these thresholds), so the rule needs no local frame.
"""

from __future__ import annotations

import bisect
import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from evaluator.kinematics import segments

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
I8 = npt.NDArray[np.int8]

#: fastest horizontal speed (m/s) a tested vehicle is credited with between two fixes
MAX_SPEED_MPS = 100.0
#: distance (m) allowed beyond MAX_SPEED_MPS x dt: metres-level single/float fixes are poor
#: fixes, not outliers
JUMP_SLACK_M = 100.0
#: largest GNSS time step (s) from the anchor, forward or back, that still belongs to a run
MAX_TIME_JUMP_S = 12 * 3600.0
#: consecutive mutually consistent outliers after which the last becomes the new anchor
REANCHOR_AFTER = 5
#: mean Earth radius (m) for the distance estimate
EARTH_RADIUS_M = 6_371_008.8

#: reason codes (index into REASONS); 0 = not an outlier
OK = 0
ZERO_POSITION = 1
TIME_JUMP = 2
POSITION_JUMP = 3
REASONS: tuple[str, ...] = ("ok", "zero_position", "time_jump", "position_jump")

_MAX_DT_NS = round(MAX_TIME_JUMP_S * 1e9)
_RAD = math.pi / 180.0
#: metres per degree of arc on the sphere
_M_PER_DEG = EARTH_RADIUS_M * _RAD


def has_position(rank: npt.NDArray[np.int8], lat_deg: F64, lon_deg: F64) -> npt.NDArray[np.bool_]:
    """Which fixes have a position: quality rank (navtest.quality) not invalid, latitude and
    longitude finite and in range."""
    return np.asarray(
        (rank >= 1) & (np.abs(lat_deg) <= 90.0) & (lon_deg >= -180.0) & (lon_deg <= 360.0)
    )


def empty_counts() -> dict[str, int]:
    """{reason: 0} for every outlier reason, in a fixed order (the report's `outliers`)."""
    return {r: 0 for r in REASONS[1:]}


class _Point(NamedTuple):
    """A fix's time and position (arrays of one)."""

    t_ns: I64
    lat_deg: F64
    lon_deg: F64


def _dist_m(lat0: F64, lon0: F64, lat1: F64, lon1: F64) -> F64:
    """Approximate horizontal distance (m) between points given in degrees."""
    dlon = (lon1 - lon0 + 180.0) % 360.0 - 180.0
    c = np.cos((lat1 + lat0) * (0.5 * _RAD))
    return _M_PER_DEG * np.hypot(lat1 - lat0, dlon * c)  # type: ignore[no-any-return]


def _consistent(t0: I64, la0: F64, lo0: F64, t: I64, la: F64, lo: F64) -> npt.NDArray[np.bool_]:
    """Whether each fix (t, la, lo) passes the time and position tests against the point
    (t0, la0, lo0) before it."""
    dt = np.abs(t - t0)
    reach_m = dt * (MAX_SPEED_MPS * 1e-9) + JUMP_SLACK_M
    return (dt <= _MAX_DT_NS) & (_dist_m(la0, lo0, la, lo) <= reach_m)  # type: ignore[no-any-return]


class OutlierFilter:
    """Streaming outlier rule of one rover's fixes (module doc): `update` returns a reason
    code per fix (0 for a fix that is not an outlier), `counts` the outliers by reason."""

    __slots__ = ("_anchor", "_streak", "_streak_last", "counts")

    def __init__(self) -> None:
        #: (t_ns, lat_deg, lon_deg) of the latest fix that was not an outlier (arrays of one)
        self._anchor: _Point | None = None
        #: consecutive mutually consistent outliers so far, and the latest of them
        self._streak = 0
        self._streak_last: _Point | None = None
        self.counts = empty_counts()

    @property
    def total(self) -> int:
        """Outliers found so far."""
        return sum(self.counts.values())

    def update(self, t_ns: I64, lat_deg: F64, lon_deg: F64, has_pos: npt.NDArray[np.bool_]) -> I8:
        """Reason codes (int8, 0 = not an outlier) of these fixes, in GNSS-time order after
        the ones already given; `has_pos` marks the fixes with a position (the rest are 0).
        (`outlier_codes` of this one filter.)"""
        return outlier_codes([self], t_ns, lat_deg, lon_deg, has_pos, [int(t_ns.size)])

    def _judge(self, p: _Point) -> int:
        """The rule for one fix with a position (module doc): its reason code, and the
        anchor and streak it leaves."""
        a = self._anchor
        if p.lat_deg.item() == 0.0 and p.lon_deg.item() == 0.0:
            code = ZERO_POSITION
        elif a is None or _consistent(*a, *p).item():
            self._anchor, self._streak, self._streak_last = p, 0, None
            return OK
        else:
            dt = p.t_ns.item() - a.t_ns.item()
            code = TIME_JUMP if abs(dt) > _MAX_DT_NS else POSITION_JUMP
            # a streak of outliers that agree with each other: a bad anchor, not bad fixes
            last = self._streak_last
            agree = last is None or _consistent(*last, *p).item()
            self._streak = self._streak + 1 if agree else 1
            self._streak_last = p
            if self._streak >= REANCHOR_AFTER:
                self._anchor, self._streak, self._streak_last = p, 0, None
                return OK
        self.counts[REASONS[code]] += 1
        return code


def outlier_codes(
    filters: list[OutlierFilter],
    t_ns: I64,
    lat_deg: F64,
    lon_deg: F64,
    has_pos: npt.NDArray[np.bool_],
    counts: list[int],
) -> I8:
    """`OutlierFilter.update` of several filters at once: filter i's fixes are the next
    `counts[i]` rows.

    The rule runs fix by fix only where it must: each fix is first tested against the fix
    with a position before it of its filter (its first against the anchor), in one
    vectorised pass over all filters, and while the anchor is that fix and no streak is
    open, a fix that passes is not an outlier; from a fix that fails until the rule is back
    in that state, a filter's fixes are judged one at a time against its anchor."""
    codes = np.zeros(t_ns.size, dtype=np.int8)
    idx = np.flatnonzero(has_pos)
    k = int(idx.size)
    if k == 0:
        return codes
    every = k == t_ns.size
    t, la, lo = (t_ns, lat_deg, lon_deg) if every else (t_ns[idx], lat_deg[idx], lon_deg[idx])
    _starts, ends = segments(counts)
    # each filter's rows among those with a position
    p_ends = ends if every else np.searchsorted(idx, ends)
    p_starts = np.concatenate(([0], p_ends[:-1]))
    ps_l, pe_l = p_starts.tolist(), p_ends.tolist()
    live = [i for i in range(len(filters)) if pe_l[i] > ps_l[i]]
    # passes[r]: fix r not at zero and consistent with the fix before it (a filter's first:
    # with its anchor, or with itself before its first anchor)
    a_t = np.empty(k, dtype=np.int64)
    a_la = np.empty(k)
    a_lo = np.empty(k)
    a_t[1:], a_la[1:], a_lo[1:] = t[:-1], la[:-1], lo[:-1]
    heads = [ps_l[i] for i in live]
    anchors = [filters[i]._anchor for i in live]
    a_t[heads] = [a.t_ns.item() if a else t.item(h) for a, h in zip(anchors, heads, strict=True)]
    a_la[heads] = [
        a.lat_deg.item() if a else la.item(h) for a, h in zip(anchors, heads, strict=True)
    ]
    a_lo[heads] = [
        a.lon_deg.item() if a else lo.item(h) for a, h in zip(anchors, heads, strict=True)
    ]
    passes = _consistent(a_t, a_la, a_lo, t, la, lo) & ((la != 0.0) | (lo != 0.0))
    fails = (~passes).nonzero()[0].tolist()
    for i in live:
        f = filters[i]
        a, b = ps_l[i], pe_l[i]
        lo_f = bisect.bisect_left(fails, a)
        if f._streak == 0 and (lo_f == len(fails) or fails[lo_f] >= b):
            # every fix passes: each is the anchor in turn
            f._anchor = _Point(t[b - 1 : b], la[b - 1 : b], lo[b - 1 : b])
            continue
        # `clean`: the anchor is the fix before and no streak is open (passes[r] holds then)
        clean = f._streak == 0
        r = a
        while r < b:
            if clean:
                nxt = fails[bisect.bisect_left(fails, r)] if fails and fails[-1] >= r else b
                nxt = min(nxt, b)
                if nxt > r:  # fixes r..nxt-1 pass: each is the anchor in turn
                    f._anchor = _Point(t[nxt - 1 : nxt], la[nxt - 1 : nxt], lo[nxt - 1 : nxt])
                    r = nxt
                    continue
            code = f._judge(_Point(t[r : r + 1], la[r : r + 1], lo[r : r + 1]))
            codes[r if every else idx[r]] = code
            clean = code == OK
            r += 1
    return codes
