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

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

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


def empty_counts() -> dict[str, int]:
    """{reason: 0} for every outlier reason, in a fixed order (the report's `outliers`)."""
    return {r: 0 for r in REASONS[1:]}


def _dist_m(lat0: F64 | float, lon0: F64 | float, lat1: F64 | float, lon1: F64 | float) -> F64:
    """Approximate horizontal distance (m) between points given in degrees."""
    dlat = (np.asarray(lat1) - lat0) * _RAD
    dlon = np.asarray(lon1) - lon0
    dlon = (dlon + 180.0) % 360.0 - 180.0
    c = np.cos((np.asarray(lat1) + lat0) * (0.5 * _RAD))
    return np.asarray(EARTH_RADIUS_M * np.hypot(dlat, dlon * _RAD * c), dtype=np.float64)


def _one(t0: int, la0: float, lo0: float, t: int, la: float, lo: float) -> int:
    """Reason code of fix (t, la, lo) judged against the point (t0, la0, lo0)."""
    dt = t - t0
    if dt > _MAX_DT_NS or dt < -_MAX_DT_NS:
        return TIME_JUMP
    dlon = (lo - lo0 + 180.0) % 360.0 - 180.0
    c = math.cos((la + la0) * (0.5 * _RAD))
    d = EARTH_RADIUS_M * math.hypot((la - la0) * _RAD, dlon * _RAD * c)
    if d > MAX_SPEED_MPS * abs(dt) * 1e-9 + JUMP_SLACK_M:
        return POSITION_JUMP
    return OK


class OutlierFilter:
    """Streaming outlier rule of one rover's fixes (module doc): `update` returns a reason
    code per fix (0 for a fix that is not an outlier), `counts` the outliers by reason."""

    __slots__ = ("_anchor", "_streak", "_streak_last", "counts")

    def __init__(self) -> None:
        #: (t_ns, lat_deg, lon_deg) of the latest fix that was not an outlier
        self._anchor: tuple[int, float, float] | None = None
        #: consecutive mutually consistent outliers so far, and the latest of them
        self._streak = 0
        self._streak_last: tuple[int, float, float] | None = None
        self.counts = empty_counts()

    @property
    def total(self) -> int:
        """Outliers found so far."""
        return sum(self.counts.values())

    def update(self, t_ns: I64, lat_deg: F64, lon_deg: F64, has_pos: npt.NDArray[np.bool_]) -> I8:
        """Reason codes (int8, 0 = not an outlier) of these fixes, in GNSS-time order after
        the ones already given; `has_pos` marks the fixes with a position (the rest are 0)."""
        m = int(t_ns.size)
        codes = np.zeros(m, dtype=np.int8)
        idx = np.flatnonzero(has_pos)
        if idx.size == 0:
            return codes
        t = t_ns[idx]
        la = lat_deg[idx]
        lo = lon_deg[idx]
        zero = (la == 0.0) & (lo == 0.0)
        # fast path: every fix consistent with the one before it (and the first with the
        # anchor) and no streak open -> none is an outlier, each becomes the anchor in turn
        if self._streak == 0 and not zero.any():
            if self._anchor is None:
                pt, pla, plo = t[:-1], la[:-1], lo[:-1]
                ct, cla, clo = t[1:], la[1:], lo[1:]
            else:
                a = self._anchor
                pt = np.concatenate([[a[0]], t[:-1]])
                pla = np.concatenate([[a[1]], la[:-1]])
                plo = np.concatenate([[a[2]], lo[:-1]])
                ct, cla, clo = t, la, lo
            dt = ct - pt
            ok = (np.abs(dt) <= _MAX_DT_NS) & (
                _dist_m(pla, plo, cla, clo) <= MAX_SPEED_MPS * np.abs(dt) * 1e-9 + JUMP_SLACK_M
            )
            if bool(ok.all()):
                self._anchor = (int(t[-1]), float(la[-1]), float(lo[-1]))
                return codes
        out = self.update_lists(t.tolist(), la.tolist(), lo.tolist())
        codes[idx] = out
        return codes

    def update_lists(
        self, t_ns: Sequence[int], lat_deg: Sequence[float], lon_deg: Sequence[float]
    ) -> list[int]:
        """`update` on plain values of fixes that all have a position: the reason codes."""
        out: list[int] = []
        anchor, streak, last = self._anchor, self._streak, self._streak_last
        counts = self.counts
        for t, la, lo in zip(t_ns, lat_deg, lon_deg, strict=True):
            if la == 0.0 and lo == 0.0:
                code = ZERO_POSITION
            elif anchor is None:
                code = OK
            else:
                code = _one(anchor[0], anchor[1], anchor[2], t, la, lo)
            if code == OK:
                anchor = (t, la, lo)
                streak, last = 0, None
            elif code != ZERO_POSITION:
                # a streak of outliers that agree with each other: a bad anchor, not bad fixes
                consistent = last is None or _one(last[0], last[1], last[2], t, la, lo) == OK
                streak = streak + 1 if consistent else 1
                last = (t, la, lo)
                if streak >= REANCHOR_AFTER:
                    anchor, streak, last = (t, la, lo), 0, None
                    code = OK
            if code != OK:
                counts[REASONS[code]] += 1
            out.append(code)
        self._anchor, self._streak, self._streak_last = anchor, streak, last
        return out
