"""The arrival order of one rover's fixes, with no network in it: duplicates, the reorder
window, seq gaps, late fixes and bounds on GNSS time.

A fix is a validated `schema.Fix` from its arrival to its release; released fixes become
columns (`fix_columns`: a FixArray and the publish times) when they are fed to the engine.

Rules, per rover:
- a fix whose GNSS time was already seen (the last 1-2 generations of `SEEN_GENERATION`
  epochs) is a duplicate and dropped (counted `duplicates`);
- a fix whose seq follows the last released one is released at once; otherwise it waits in
  the reorder buffer up to `reorder_s` for the missing ones, and the buffer releases in
  GNSS-time order (a seq still missing then is a gap, reported to `on_gap`);
- a seq that goes back while GNSS time goes on is a restart of the rover's agent: released at
  once (`seq_restarts`), nothing earlier can still be on its way;
- after `expect_after(t)` (a restarted evaluator's open run, a restarted recorder) the next
  fix is released at once, and `on_span` is told of the GNSS-time span between `t` and it:
  its fixes are missing whatever their seqs (the rover may have restarted meanwhile);
- a fix no newer than what was released is `late`, handed to `on_late` (it still joins its
  run: the final report is computed from the run's fixes in time order);
- a GNSS time more than `max_ahead_ns` past the wall clock, or more than `max_behind_ns`
  before the rover's newest released fix, is refused (`time_future`, `time_past`): kept, a
  week-number rollover would make every later real fix late, or stretch a run over years.
"""

from __future__ import annotations

import heapq
import itertools
import math
from array import array
from collections import Counter
from collections.abc import Callable, Sequence
from operator import attrgetter

import numpy as np
import numpy.typing as npt

from evaluator.live_runs import RECENT_ROWS, control_boundary_ns
from navtest.fixes import COLUMNS, FixArray
from navtest.schema import Fix

I64 = npt.NDArray[np.int64]

#: duplicate detection remembers the last 1-2 generations of this many GNSS epochs per rover
#: (older repeats are caught as "late" and dropped when the run is evaluated in time order)
SEEN_GENERATION = 1024

#: what `RoverOrder.arrive` made of a fix
RELEASED, HELD, DUPLICATE, LATE = "released", "held", "duplicate", "late"
TIME_FUTURE, TIME_PAST = "time_future", "time_past"

#: FixArray column -> the schema.Fix field it is read from (the rest have the same name)
_FIELD_OF_COLUMN = {"t_ns": "t_gnss_ns"}
_GETTERS = [
    (col, attrgetter(_FIELD_OF_COLUMN.get(col, col)), np.dtype(dt), fill)
    for col, (dt, fill) in COLUMNS.items()
]
_T_PUB = attrgetter("t_pub_ns")


def fix_columns(fixes: Sequence[Fix]) -> tuple[FixArray, I64]:
    """Validated fixes as columns: (FixArray, publish times in ns), in the given order.
    Missing optional values become the column's missing value (NaN, -1)."""
    cols = {}
    for col, get, dt, fill in _GETTERS:
        vals = list(map(get, fixes))
        if dt.kind != "f":  # (None becomes NaN in a float column by itself)
            vals = [fill if v is None else v for v in vals]
        cols[col] = np.array(vals, dtype=dt)
    return FixArray(**cols), np.array(list(map(_T_PUB, fixes)), dtype=np.int64)


#: `on_gap(prev_seq, prev_t_ns, seq, t_ns, now)`: released fixes (prev_seq, prev_t_ns) and
#: (seq, t_ns) follow each other with seqs missing between
OnGap = Callable[[int, int, int, int, float], None]
#: `on_span(after_t_ns, before_t_ns, now)`: the fixes strictly between these GNSS times (ns)
#: are missing, whatever their seqs (`RoverOrder.expect_after`)
OnSpan = Callable[[int, int, float], None]
#: `on_late(fix, now)`: a fix no newer than what was released arrived
OnLate = Callable[[Fix, float], None]


class RoverOrder:
    """The arrival order of one rover's fixes (see module doc); `now` is the evaluator's
    monotonic clock (s), `wall_ns` the wall clock (ns since 1970)."""

    def __init__(
        self,
        counts: Counter[str],
        *,
        reorder_s: float = 1.0,
        max_ahead_ns: int = 86_400 * 10**9,
        max_behind_ns: int = 86_400 * 10**9,
        on_gap: OnGap | None = None,
        on_late: OnLate | None = None,
        on_span: OnSpan | None = None,
    ) -> None:
        self.counts = counts
        self.reorder_s = reorder_s
        self.max_ahead_ns = max_ahead_ns
        self.max_behind_ns = max_behind_ns
        self.on_gap = on_gap
        self.on_late = on_late
        self.on_span = on_span
        #: `expect_after`'s time: the next release tells `on_span` of the span from it
        self.span_after_t: int | None = None
        self.seen_new: set[int] = set()
        self.seen_old: set[int] = set()
        #: the reorder buffer: (GNSS ns, seq, arrival s, tie-break, fix)
        self.heap: list[tuple[int, int, float, int, Fix]] = []
        self._tie = itertools.count()
        #: whether a fix was released (or `expect`ed): seqs are counted from it
        self.started = False
        self.last_seq = -1
        self.max_seq = -1
        #: GNSS time (ns) of the latest released fix
        self.last_t = -(1 << 62)
        #: the latest released fix, and when it was released (monotonic s)
        self.last: Fix | None = None
        self.release_mono = -math.inf
        #: released, not yet taken
        self.released: list[Fix] = []
        # GNSS and publish times (ns) of the latest released fixes (at least RECENT_ROWS,
        # at most twice that), for control boundaries: int64 arrays, nothing for the
        # garbage collector to walk through
        self.recent_t = array("q")
        self.recent_p = array("q")

    # ------------------------------------------------------------------ arrival
    def arrive(self, f: Fix, now: float, wall_ns: int) -> str:
        """One validated fix arrives; returns what became of it (RELEASED, HELD, DUPLICATE,
        LATE, TIME_FUTURE, TIME_PAST; the last two are counted under their name)."""
        t = f.t_gnss_ns
        if t > wall_ns + self.max_ahead_ns:
            self.counts[TIME_FUTURE] += 1
            return TIME_FUTURE
        if t < self.last_t - self.max_behind_ns:
            self.counts[TIME_PAST] += 1
            return TIME_PAST
        if t in self.seen_new or t in self.seen_old:
            self.counts["duplicates"] += 1
            return DUPLICATE
        self.seen_new.add(t)
        if len(self.seen_new) >= SEEN_GENERATION:
            self.seen_old, self.seen_new = self.seen_new, set()
        self.counts["received"] += 1
        if t <= self.last_t:
            self._late(f, now)
            return LATE
        seq = f.seq
        if seq <= self.last_seq and not self.heap:
            # the agent restarted (seq back, GNSS time on): nothing earlier can still be on
            # its way, so holding it for the window would only stall the live metrics
            self.counts["seq_restarts"] += 1
            self.max_seq = seq
            self._release(f, now)
            return RELEASED
        if seq < self.max_seq:
            self.counts["reordered"] += 1  # arrived after a fix with a later seq
        else:
            self.max_seq = seq
        if self.heap or (self.started and seq != self.last_seq + 1):
            heapq.heappush(self.heap, (t, seq, now, next(self._tie), f))
            self.release(now)
            return HELD if self.heap else RELEASED
        self._release(f, now)
        return RELEASED

    def _late(self, f: Fix, now: float) -> None:
        self.counts["late"] += 1
        if self.on_late is not None:
            self.on_late(f, now)

    def _release(self, f: Fix, now: float) -> None:
        if f.seq > self.last_seq + 1 and self.started and self.on_gap is not None:
            self.on_gap(self.last_seq, self.last_t, f.seq, f.t_gnss_ns, now)
        if self.span_after_t is not None:
            after, self.span_after_t = self.span_after_t, None
            if self.on_span is not None and f.t_gnss_ns > after + 1:
                self.on_span(after, f.t_gnss_ns, now)
        self.started = True
        self.last_t = f.t_gnss_ns
        self.last_seq = f.seq
        self.last = f
        self.release_mono = now
        self.released.append(f)
        self.recent_t.append(f.t_gnss_ns)
        self.recent_p.append(f.t_pub_ns)
        if len(self.recent_t) >= 2 * RECENT_ROWS:
            del self.recent_t[:-RECENT_ROWS]
            del self.recent_p[:-RECENT_ROWS]

    def release(self, now: float, reorder_s: float | None = None) -> bool:
        """Release held fixes that are next in sequence or waited `reorder_s` (default: the
        rover's window); returns whether any was released."""
        window = self.reorder_s if reorder_s is None else reorder_s
        h = self.heap
        out = False
        while h:
            t, seq, arrived, _tie, f = h[0]
            if t <= self.last_t:  # overtaken by a release after the window: late
                heapq.heappop(h)
                self._late(f, now)
                continue
            if seq == self.last_seq + 1 or not self.started or now - arrived >= window:
                heapq.heappop(h)
                self._release(f, now)
                out = True
            else:
                break
        return out

    def expect(self, first_seq: int, after_t_ns: int) -> None:
        """Count the fixes from seq `first_seq`, GNSS time after `after_t_ns`, as missing
        (the seqs of a rover not heard before count from 0): the next fix released opens a
        gap from there."""
        self.started = True
        self.last_seq = self.max_seq = first_seq - 1
        self.last_t = after_t_ns

    def expect_after(self, after_t_ns: int) -> None:
        """Count every fix after GNSS time `after_t_ns` as missing, whatever its seq (a
        restarted evaluator's open run, a restarted recorder: the rover may have restarted
        too, counting seqs from 0 again): the next fix is released at once and `on_span` is
        told of the span up to it; earlier fixes are late."""
        self.started = False
        self.last_seq = self.max_seq = -1
        self.last_t = after_t_ns
        self.span_after_t = after_t_ns

    # ------------------------------------------------------------------ taking
    def take(self, limit_t_pub_ns: int | None = None) -> list[Fix]:
        """Released fixes not taken yet (only those published before `limit_t_pub_ns`)."""
        if not self.released:
            return []
        if limit_t_pub_ns is None:
            out, self.released = self.released, []
            return out
        out = [f for f in self.released if f.t_pub_ns < limit_t_pub_ns]
        if out:
            self.released = [f for f in self.released if f.t_pub_ns >= limit_t_pub_ns]
        return out

    def take_before(self, t_ns: int) -> list[Fix]:
        """Released fixes not taken yet whose GNSS time is before `t_ns`."""
        out = [f for f in self.released if f.t_gnss_ns < t_ns]
        if out:
            self.released = [f for f in self.released if f.t_gnss_ns >= t_ns]
        return out

    # ------------------------------------------------------------------ controls
    def boundary(self, t_control_ns: int) -> int:
        """The GNSS-time boundary (ns) of a control sent at wall time `t_control_ns`, from
        the recent released fixes (evaluator.live_runs.control_boundary_ns)."""
        if not self.recent_t:
            return int(t_control_ns)
        t_gnss = np.frombuffer(self.recent_t, dtype=np.int64)[-RECENT_ROWS:]
        t_pub = np.frombuffer(self.recent_p, dtype=np.int64)[-RECENT_ROWS:]
        return control_boundary_ns(t_gnss.copy(), t_pub.copy(), t_control_ns)

    def control_ready(self, t_control_ns: int, arrived: float, now: float, grace_s: float) -> bool:
        """Whether a control sent at `t_control_ns` can take effect: the released fixes passed
        its time and nothing published before it waits in the reorder buffer, or it waited
        `grace_s`."""
        if now - arrived >= grace_s:
            return True
        if self.last is None or self.last.t_pub_ns < t_control_ns:
            return False
        return not any(e[4].t_pub_ns <= t_control_ns for e in self.heap)
