"""Splitting a rover's fixes into runs: whole, automatic (`trial.runs.mode == "auto"`), or
by time windows. The automatic rule (also used live, through `RunSegmenter`):

- only fixes with a valid position (quality not invalid, finite lat/lon) that are not outliers
  (`evaluator.outliers`) take part;
- a fix is *moving* when its speed (receiver SOG, else displacement over >= 1 s) exceeds
  `trial.runs.moving_speed_mps`; *at the start* when within `trial.runs.start_radius_m` of the
  path's start point. Unset (the default), both follow the path's size so that a small slow
  path splits as well as a big one: start radius = 10 % of the path length within
  [0.2 m, 2 m] (`start_radius_for`), moving threshold = the path length / 200 s within
  [0.02, 0.2] m/s (`moving_speed_for`);
- a fix is *at rest* when its speed is at most `REST_SHARE` (1/4) of the moving threshold;
  between the two (a slow, uneven hand or robot) it is on its way, neither at rest nor moving;
- a run STARTS when the rover leaves the start moving: at the first fix outside the start zone
  that is moving and whose previous valid fix was inside it. The run begins at the last fix
  at rest in the start zone before the rover set off (the start of the streak of not-at-rest
  fixes inside the zone that led out of it), so no metre of the path is lost;
- an open path (line, sine, open polyline) run ENDS at the first fix whose matched arc
  position reaches the path's end, or, once the rover came within the start radius of the end
  point (past half the path), at the first fix there at rest, or at the last fix before
  it leaves that zone;
- a closed path (circle, polygon, closed polyline) run ENDS after one full loop: at the first
  fix where the progress along the path since the run's start (arc-position steps wrapped to
  +-half the length, summed) reaches the path length, or where the rover is at rest in the start
  zone with less than a start radius of the loop to go;
- the end fix belongs to the run; the next run can start at the fix after it at the earliest;
- at the end of the data (`RunSegmenter.finish()`, and offline) a run in progress is closed at
  the last valid fix when only the end condition is missing: an open path's rover inside the
  end zone, or a loop less than a start radius short; otherwise it is dropped as incomplete.

A static rover, and modes "whole" and "control" (offline there are no control messages), give
one run of everything.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from evaluator.kinematics import WindowSpeed
from evaluator.outliers import OutlierFilter, has_position
from evaluator.paths import PathModel, path_model
from navtest.errors import EvaluationError
from navtest.fixes import FixArray
from navtest.quality import rank_of
from navtest.trial import RoverSpec, Trial

F64 = npt.NDArray[np.float64]


_NEXT = -1


@dataclass(frozen=True)
class RunEvent:
    """A run boundary: kind "start" (first fix of the run) or "end" (last fix of the run);
    `index` counts every fix given to the segmenter since it was made, from 0."""

    kind: str
    index: int
    t_ns: int


class RunSegmenter:
    """Streaming automatic run segmentation of one path rover (rule in the module doc).

    `update(fixes)` returns the boundaries found in this chunk (a start may point back to a
    fix of an earlier chunk: keep fixes from `keep_from` on to be able to build the run).
    """

    def __init__(self, rover: RoverSpec, trial: Trial) -> None:
        if rover.path is None:
            raise EvaluationError(f"rover {rover.id!r}: automatic runs need a planned path")
        self.model: PathModel = path_model(rover.path)
        self.frame = trial.frame()
        ro = trial.runs
        self.start_radius_m = (
            ro.start_radius_m if ro.start_radius_m is not None else start_radius_for(self.model)
        )
        self.moving_mps = (
            ro.moving_speed_mps if ro.moving_speed_mps is not None else moving_speed_for(self.model)
        )
        self._start = self.model.start_m
        self._end = self.model.end_m
        self._speed = WindowSpeed(1.0)
        self._outliers = OutlierFilter()
        self.n_seen = 0
        self.running = False
        self.run_start: int | None = None
        # idle state: was the previous valid fix in the start zone; the candidate start of a
        # run (global index and arc position), _NEXT meaning "the next valid fix"
        self._prev_in_start = False
        self._cand: int = _NEXT
        self._cand_s = 0.0
        self._cand_t_ns = 0
        # running state
        self._progress = 0.0
        self._prev_s: float | None = None
        self._entered_end = False
        self._min_next_start = 0
        self._last_valid: tuple[int, int] | None = None

    @property
    def keep_from(self) -> int:
        """Earliest fix index a future "start" event may name (keep fixes from here on)."""
        if self.running and self.run_start is not None:
            return self.run_start
        if self._cand == _NEXT:
            return self.n_seen
        return max(self._min_next_start, self._cand)

    def update(self, fixes: FixArray) -> list[RunEvent]:
        """Feed fixes in GNSS-time order; returns the run starts and ends they reveal."""
        m = len(fixes)
        base = self.n_seen
        self.n_seen += m
        valid = _valid_mask(fixes)
        valid &= self._outliers.update(fixes.t_ns, fixes.lat_deg, fixes.lon_deg, valid) == 0
        idx = np.flatnonzero(valid)
        if idx.size == 0:
            return []
        t = fixes.t_ns[idx]
        e, n, _u = self.frame.to_enu(fixes.lat_deg[idx], fixes.lon_deg[idx], fixes.h_m[idx])
        sog = fixes.speed_mps[idx]
        v_pos = self._speed.update(t, e, n)
        speed = np.where(np.isfinite(sog), sog, v_pos)
        moving = speed > self.moving_mps
        # at rest: well below the moving threshold (a slow, uneven hand or robot between the
        # two is still on its way: it neither starts a run late nor ends one early)
        rest = ~(speed > REST_SHARE * self.moving_mps)
        in_start = np.hypot(e - self._start[0], n - self._start[1]) <= self.start_radius_m
        in_end = np.hypot(e - self._end[0], n - self._end[1]) <= self.start_radius_m
        s = self.model.match(e, n).s_m
        gidx = idx + base
        events: list[RunEvent] = []
        length = self.model.length_m
        i = 0
        k = int(idx.size)
        while i < k:
            if not self.running:
                prev_in = np.concatenate([[self._prev_in_start], in_start[:-1]])[i:]
                exits = np.flatnonzero(prev_in & ~in_start[i:] & moving[i:])
                j = k if exits.size == 0 else i + int(exits[0])
                if j > i:
                    # the candidate start: the last stationary in-zone fix before the streak
                    # of moving in-zone fixes (or the streak's first fix if it drove in)
                    bad = np.flatnonzero(~(in_start[i:j] & ~rest[i:j]))
                    if bad.size:
                        g = i + int(bad[-1])
                        if in_start[g]:
                            self._set_cand(int(gidx[g]), float(s[g]), int(t[g]))
                        elif g + 1 < k:
                            self._set_cand(int(gidx[g + 1]), float(s[g + 1]), int(t[g + 1]))
                        else:
                            self._cand = _NEXT
                    elif self._cand == _NEXT:
                        self._set_cand(int(gidx[i]), float(s[i]), int(t[i]))
                    self._prev_in_start = bool(in_start[j - 1])
                if exits.size == 0:
                    break
                if self._cand == _NEXT:
                    self._set_cand(int(gidx[j]), float(s[j]), int(t[j]))
                # the candidate always follows the previous run's end fix (reset there)
                start = self._cand
                self.running = True
                self.run_start = start
                self._progress = 0.0
                self._prev_s = self._cand_s
                self._entered_end = False
                events.append(RunEvent("start", start, self._cand_t_ns))
                i = j
                continue
            found = self._find_end(s[i:], in_end[i:], ~rest[i:], length)
            if found is None:
                self._prev_in_start = bool(in_start[k - 1])
                break
            off, include = found
            j = i + off
            if include:
                end_idx, end_t, nxt = int(gidx[j]), int(t[j]), j + 1
                self._prev_in_start = bool(in_start[j])
            elif j > 0:
                end_idx, end_t, nxt = int(gidx[j - 1]), int(t[j - 1]), j
                self._prev_in_start = bool(in_start[j - 1])
            else:
                assert self._last_valid is not None
                end_idx, end_t = self._last_valid
                nxt = j
            events.append(RunEvent("end", end_idx, end_t))
            self.running = False
            self.run_start = None
            self._min_next_start = end_idx + 1
            self._cand = _NEXT
            i = nxt
        self._last_valid = (int(gidx[k - 1]), int(t[k - 1]))
        return events

    def finish(self) -> list[RunEvent]:
        """End of data: close a run in progress at the last valid fix when it is complete but
        for the end condition (an open path's rover inside the end zone; a closed loop with
        less than a start radius to go). Returns that end event, or nothing."""
        if not self.running or self._last_valid is None:
            return []
        done = (
            self._progress >= self.model.length_m - self.start_radius_m
            if self.model.closed
            else self._entered_end
        )
        if not done:
            return []
        idx, t_ns = self._last_valid
        self.running = False
        self.run_start = None
        self._min_next_start = idx + 1
        self._cand = _NEXT
        return [RunEvent("end", idx, t_ns)]

    def _set_cand(self, index: int, s_m: float, t_ns: int) -> None:
        self._cand, self._cand_s, self._cand_t_ns = index, s_m, t_ns

    def _find_end(
        self, s: F64, in_end: npt.NDArray[np.bool_], moving: npt.NDArray[np.bool_], L: float
    ) -> tuple[int, bool] | None:
        """(offset of the end, whether the fix there belongs to the run) in these running-state
        arrays, or None when the run goes on (the state is then carried)."""
        if self.model.closed:
            prev = self._prev_s if self._prev_s is not None else float(s[0])
            ds = np.diff(np.concatenate([[prev], s]))
            ds = ds - L * np.round(ds / L)
            prog = self._progress + np.cumsum(ds)
            # a loop is done at the first fix past the start point, or when the rover stops
            # back in the start zone less than a start radius short of it (noise near the
            # start point must not push the end past a dwell there)
            hit = np.flatnonzero(
                (prog >= L) | ((prog >= L - self.start_radius_m) & in_end & ~moving)
            )
            if hit.size:
                return int(hit[0]), True
            self._progress = float(prog[-1])
            self._prev_s = float(s[-1])
            return None
        reached = np.flatnonzero(s >= L - 1e-6)
        best: tuple[int, bool] | None = (int(reached[0]), True) if reached.size else None
        first_zone: int | None = 0 if self._entered_end else None
        if first_zone is None:
            z = np.flatnonzero(in_end & (s >= 0.5 * L))
            first_zone = int(z[0]) if z.size else None
        if first_zone is not None:
            self._entered_end = True
            tail_in, tail_mov = in_end[first_zone:], moving[first_zone:]
            stop = np.flatnonzero(tail_in & ~tail_mov)
            out = np.flatnonzero(~tail_in)
            for cand in (
                (first_zone + int(stop[0]), True) if stop.size else None,
                (first_zone + int(out[0]), False) if out.size else None,
            ):
                if cand is not None and (best is None or cand[0] < best[0]):
                    best = cand
        return best


#: a fix is at rest below this share of the moving threshold
REST_SHARE = 0.25
#: automatic start radius: this share of the path's length, within the bounds below (m)
START_RADIUS_SHARE = 0.1
START_RADIUS_MIN_M = 0.2
START_RADIUS_MAX_M = 2.0
#: automatic moving threshold: the speed that drives the path in this many seconds, within the
#: bounds below (m/s)
MOVING_PATH_S = 200.0
MOVING_MIN_MPS = 0.02
MOVING_MAX_MPS = 0.2


def start_radius_for(model: PathModel) -> float:
    """The automatic start radius (m): 10 % of the path's length, at least 0.2 m (well
    above RTK noise) and at most 2 m: 2 m for paths of 20 m and more, 0.62 m for the paper's
    0.98 m circle."""
    return min(START_RADIUS_MAX_M, max(START_RADIUS_MIN_M, START_RADIUS_SHARE * model.length_m))


def moving_speed_for(model: PathModel) -> float:
    """The automatic moving threshold (m/s): the speed that drives the path in 200 s, at
    least 0.02 m/s (above the ~1.4 cm/s that 1 cm of noise makes over a second) and at most
    0.2 m/s: 0.2 m/s for paths of 40 m and more, 0.031 m/s for the paper's 0.98 m circle."""
    return min(MOVING_MAX_MPS, max(MOVING_MIN_MPS, model.length_m / MOVING_PATH_S))


def _valid_mask(fixes: FixArray) -> npt.NDArray[np.bool_]:
    return has_position(rank_of(fixes.quality), fixes.lat_deg, fixes.lon_deg)


def segment_runs(
    fixes: FixArray, rover: RoverSpec, trial: Trial, mode: str | None = None
) -> list[slice]:
    """Runs of one rover's fixes (GNSS-time order) as slices: `mode` (default
    trial.runs.mode) "auto" uses the automatic rule for path rovers; otherwise (and for
    static rovers) one slice of everything. Auto mode with no complete run gives []."""
    n = len(fixes)
    mode = mode or trial.runs.mode
    if n == 0:
        return []
    if mode != "auto" or rover.path is None:
        return [slice(0, n)]
    seg = RunSegmenter(rover, trial)
    out: list[slice] = []
    start: int | None = None
    for ev in seg.update(fixes) + seg.finish():
        if ev.kind == "start":
            start = ev.index
        elif start is not None:
            out.append(slice(start, ev.index + 1))
            start = None
    return out


def split_by_windows(fixes: FixArray, windows_ns: list[tuple[int, int]]) -> list[slice]:
    """Slices of fixes (GNSS-time order) with t_start <= t_ns < t_end for each window."""
    out = []
    for a, b in windows_ns:
        i = int(np.searchsorted(fixes.t_ns, a, side="left"))
        j = int(np.searchsorted(fixes.t_ns, b, side="left"))
        out.append(slice(i, j))
    return out
