"""When each rover's live metrics go out, with no network in it.

A rover's live metrics fall due right after the release of a fix that lies in a later live
period of the rover's own than the newest fix its last live metrics carried, and `min_gap` or
more after that fix, or in any case `due_gap` after it, all counted in the fixes' GNSS time;
the fix must also be released `min_gap` or more after the one the last live metrics carried
(evaluator time), so a replay faster than real time gets them at most 1 / `min_gap` a second.
A rover whose fixes stop gets them `max_gap` after its last ones (the >= 2 Hz floor), which
leaves its due rule alone.

Counting in GNSS time, not from when live metrics left, lets rovers published together after
a stall fall back to their own phases within one period, and a rover whose live metrics left
late is due again at its next period's first fix, carrying a fix milliseconds old.
`due_gap` (0.9 period) lies between two fixes of a 10 Hz rover, so fixes jittering around the
start of a period do not wait a whole fix longer now and then, past the floor.

Due rovers go out in the order they fell due, in slices (`take`): after a stall, those due for
under `FRESH_S` go first (up to half a slice), the rest of the slice to the oldest.
"""

from __future__ import annotations

import zlib
from collections import deque
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

#: rovers published per pass of the main loop at most while a backlog of due live metrics
#: drains, so fixes and controls keep being received meanwhile
PUBLISH_SLICE = 64

#: live metrics that fell due wait at most this long (s), or until this many rovers are due,
#: to go out together: a publication pass has a fixed cost (ENU and path matching are one
#: numpy call per pass), which one or two rovers a pass would pay each time
PUBLISH_WAIT_S = 0.003
PUBLISH_BATCH = 16

#: in a backlog of due live metrics, those due for less than this (s) go out first
FRESH_S = 0.02


def phase_of(rover_id: str) -> float:
    """Where in the live period a rover's live metrics fall due, as a fraction in [0, 1).
    Receivers stamp fixes on whole GNSS epochs, so with one phase for all every rover would
    fall due in the same pass of each period (tests/test_live.py: ..._fall_back_to_their_own
    _phases); from the id (CRC-32), the same in every run."""
    return zlib.crc32(rover_id.encode()) / 2.0**32


@dataclass(slots=True)
class Pacing:
    """One rover's place in the schedule."""

    #: where in the live period its periods start (GNSS ns)
    phase_ns: int = 0
    #: GNSS time (ns) of the newest fix its last live metrics carried, and when that fix was
    #: released (evaluator monotonic s)
    pub_fix_t_ns: int = -(1 << 62)
    pub_fix_mono: float = -1e12
    #: when its live metrics last went out (monotonic s)
    last_pub: float = 0.0
    #: waiting in the schedule's queue of due live metrics, since `due_mono`
    queued: bool = False
    due_mono: float = 0.0


class Paced(Protocol):
    """What the schedule schedules: anything with a Pacing."""

    @property
    def pacing(self) -> Pacing: ...


P = TypeVar("P", bound=Paced)


class LiveSchedule(Generic[P]):
    """The queue of rovers whose live metrics are due (see module doc). Times: `now` the
    evaluator's monotonic clock (s), fix times GNSS ns."""

    def __init__(self, live_hz: float) -> None:
        period = 1.0 / live_hz
        self.period_ns = round(period * 1e9)
        self.max_gap = min(1.2 * period, 0.48)
        self.min_gap = min(0.5 * period, self.max_gap)
        self._min_gap_ns = round(self.min_gap * 1e9)
        self._due_gap_ns = round(min(0.9 * period, self.max_gap) * 1e9)
        #: rovers whose live metrics are due, in the order they fell due
        self.due: deque[P] = deque()
        #: (time of a publication, its rover) in publication order: the front holds the
        #: rovers quiet the longest, so the floor needs no scan over every rover
        self._by_pub: deque[tuple[float, P]] = deque()
        #: the most rovers due at once since `due_max` was last reset
        self.due_max = 0

    def add(self, item: P, rover_id: str) -> None:
        """A new rover: its phase from its id; the floor watches it from now on."""
        p = item.pacing
        p.phase_ns = int(phase_of(rover_id) * self.period_ns)
        self._by_pub.append((p.last_pub, item))

    def _queue(self, item: P, now: float) -> None:
        p = item.pacing
        p.queued = True
        p.due_mono = now
        self.due.append(item)
        if len(self.due) > self.due_max:
            self.due_max = len(self.due)

    def released(self, item: P, last_t_ns: int, release_mono: float) -> None:
        """The rover's newest released fix (GNSS ns) and when it was released: queue its live
        metrics if that makes them due."""
        p = item.pacing
        if p.queued:
            return
        gap = last_t_ns - p.pub_fix_t_ns
        per, ph = self.period_ns, p.phase_ns
        if (
            gap >= self._due_gap_ns
            or (gap >= self._min_gap_ns and (last_t_ns - ph) // per > (p.pub_fix_t_ns - ph) // per)
        ) and release_mono - p.pub_fix_mono >= self.min_gap:
            self._queue(item, release_mono)

    def quiet(self, now: float) -> None:
        """Queue the rovers without live metrics for `max_gap` (the floor)."""
        q = self._by_pub
        while q and now - q[0][0] >= self.max_gap:
            t_pub, item = q.popleft()
            p = item.pacing
            if p.last_pub == t_pub and not p.queued:  # else published since, or already due
                self._queue(item, now)

    def ready(self, now: float) -> bool:
        """Whether the due live metrics should go out now: enough rovers, or the first has
        waited `PUBLISH_WAIT_S`."""
        due = self.due
        return bool(due) and (
            len(due) >= PUBLISH_BATCH or now - due[0].pacing.due_mono >= PUBLISH_WAIT_S
        )

    def take(self, now: float, limit: int | None = None) -> list[P]:
        """Up to `limit` due rovers to publish now (see module doc), out of the queue."""
        q = self.due
        k = len(q) if limit is None else min(limit, len(q))
        fresh: list[P] = []
        if k < len(q):
            # a backlog: the newest go first while they can still be on time; at least half
            # of every slice goes to the oldest, so under overload all still drain
            while len(fresh) < k // 2 and now - q[-1].pacing.due_mono < FRESH_S:
                fresh.append(q.pop())
        out = fresh + [q.popleft() for _ in range(k - len(fresh))]
        for item in out:
            item.pacing.queued = False
        return out

    def published(self, item: P, now: float, last_t_ns: int, release_mono: float) -> None:
        """The rover's live metrics went out at `now`, carrying fixes up to `last_t_ns`
        (released at `release_mono`)."""
        p = item.pacing
        p.last_pub = now
        self._by_pub.append((now, item))
        if last_t_ns > p.pub_fix_t_ns:  # a fix was released since: else (the floor's live
            # metrics of a quiet rover) the due rule is left alone
            p.pub_fix_t_ns = last_t_ns
            p.pub_fix_mono = release_mono
