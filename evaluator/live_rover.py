"""One rover's live state: the order of its fixes (evaluator.ordering), its runs
(evaluator.live_runs.RunTracker), its pending controls, its journal backfill
(evaluator.backfill.RoverBackfill), its place in the live schedule (evaluator.schedule) and
what viewers are shown of its latest fixes. No network in it."""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from evaluator.backfill import RoverBackfill
from evaluator.live_runs import Located, RunSlice, RunTracker
from evaluator.ordering import RoverOrder, fix_columns
from evaluator.schedule import Pacing
from navtest.fixes import FixArray
from navtest.ratelog import TokenBucket
from navtest.schema import Control, Fix
from navtest.trial import RoverSpec, Trial

#: distinct controls remembered per rover to drop repeats (`navtest run` repeats a control a
#: few times within seconds)
CONTROL_IDS = 256
#: per-fix errors kept for the next live metrics at most
RECENT_ERRORS = 2000

#: what `RoverLive.offer_control` made of a control
ACCEPTED, REPEAT, RATE_LIMITED = "accepted", "repeat", "rate_limited"


@dataclass(frozen=True, slots=True)
class PendingControl:
    """A control waiting to take effect: its action, wall time sent (ns), arrival (monotonic
    s) and sender."""

    action: str
    t_pub_ns: int
    arrived: float
    sender: str


class RoverLive:
    """Live state of one rover (see module doc)."""

    def __init__(
        self,
        rover_id: str,
        spec: RoverSpec | None,
        trial: Trial,
        evaluate: bool,
        *,
        reorder_s: float = 1.0,
        max_ahead_ns: int = 86_400 * 10**9,
        max_behind_ns: int = 86_400 * 10**9,
    ) -> None:
        self.id = rover_id
        self.spec = spec
        self.evaluate = evaluate
        self.tracker: RunTracker | None = (
            RunTracker(rover_id, spec, trial, live=True) if evaluate else None
        )
        #: arrival counters (a live final's "live" section)
        self.counts: Counter[str] = Counter()
        #: seq gaps, backfill requests, finished runs kept for revisions (evaluator.backfill)
        self.backfill = RoverBackfill(rover_id, self.counts)
        self.order = RoverOrder(
            self.counts,
            reorder_s=reorder_s,
            max_ahead_ns=max_ahead_ns,
            max_behind_ns=max_behind_ns,
            on_gap=self.backfill.on_gap,
            on_late=self._late,
            on_span=self.backfill.on_span,
        )
        self.pacing = Pacing()
        self.controls: deque[PendingControl] = deque()
        #: the latest `CONTROL_IDS` distinct controls (repeats are dropped), as a set and in
        #: arrival order; and this rover's control rate limit (made at its first control)
        self.control_ids: set[tuple[str, int, str]] = set()
        self.control_order: deque[tuple[str, int, str]] = deque()
        self.control_bucket: TokenBucket | None = None
        #: ENU (m) and signed error (m) of the latest located fix, for viewers
        self.last_enu: tuple[float | None, float | None, float | None] = (None, None, None)
        #: seq and signed error (m) of each fix located since the last live metrics
        self.recent_seq: list[int] = []
        self.recent_err: list[float] = []

    @property
    def run_no(self) -> int | None:
        """The open (or last) run's number, None for a rover only listed."""
        return None if self.tracker is None else self.tracker.run_no

    # ------------------------------------------------------------------ fixes
    def _late(self, f: Fix, now: float) -> None:
        """A fix older than what was released: it may fill a seq gap (backfill), joins the
        open run when it falls in it, else goes to the revision of a finished run."""
        bf = self.backfill
        if bf.gaps:
            bf.on_late(f)
        if self.tracker is not None:
            fx, tp = fix_columns([f])
            if not self.tracker.insert_late(fx, tp) and not bf.late_for_final(f, now):
                self.counts["late_outside_run"] += 1

    def feed(
        self, fx: FixArray, t_pub_ns: np.ndarray, loc: Located | None = None
    ) -> list[RunSlice]:
        """Released fixes (GNSS-time order) into the run tracker, with their ENU and path
        match when the caller computed them (`loc`, shown to viewers too); returns the runs
        they finished."""
        if loc is not None and len(fx):
            self._note(fx.seq, loc)
        if self.tracker is None:
            return []
        return self.tracker.feed(fx, t_pub_ns, loc)

    def flush(self) -> list[RunSlice]:
        """Every released fix into the run tracker (without ENU: the engine computes it)."""
        fixes = self.order.take()
        if not fixes:
            return []
        return self.feed(*fix_columns(fixes))

    def _note(self, seq: np.ndarray, loc: Located) -> None:
        east, north, mt = loc
        errs = None if mt is None else mt.error_m
        e_last = None if errs is None else float(errs[-1])
        self.last_enu = (
            float(east[-1]),
            float(north[-1]),
            e_last if e_last is not None and math.isfinite(e_last) else None,
        )
        if errs is not None:
            ok = np.isfinite(errs)
            if not ok.all():
                seq, errs = seq[ok], errs[ok]
            self.recent_seq += seq.tolist()
            self.recent_err += errs.tolist()
            if len(self.recent_err) > RECENT_ERRORS:
                del self.recent_seq[:-RECENT_ERRORS]
                del self.recent_err[:-RECENT_ERRORS]

    def take_recent(self) -> tuple[list[int], list[float]]:
        """The seqs and errors noted since the last call."""
        out = self.recent_seq, self.recent_err
        self.recent_seq, self.recent_err = [], []
        return out

    # ------------------------------------------------------------------ controls
    def offer_control(self, c: Control, now: float, rate_hz: float, burst: float) -> str:
        """A control for this rover: ACCEPTED (queued), REPEAT (the same request again:
        `navtest run` repeats itself so every subscriber surely gets it) or RATE_LIMITED
        (more than `rate_hz`/s after a burst of `burst`, the rover's own limit)."""
        ident = (c.action, c.t_pub_ns, c.sender)
        if ident in self.control_ids:
            self.counts["control_repeats"] += 1
            return REPEAT
        if self.control_bucket is None:
            self.control_bucket = TokenBucket(rate_hz, burst)
        if not self.control_bucket.take(now):
            self.counts["controls_rate_limited"] += 1
            return RATE_LIMITED
        self.control_ids.add(ident)
        self.control_order.append(ident)
        if len(self.control_order) > CONTROL_IDS:  # (bounded: idents come from the network)
            self.control_ids.discard(self.control_order.popleft())
        self.controls.append(PendingControl(c.action, c.t_pub_ns, now, c.sender))
        return ACCEPTED

    def control_limit_ns(self) -> int | None:
        """Fixes published at or after this wall time (ns) wait for the first pending
        control to take effect (None: no control waits)."""
        return self.controls[0].t_pub_ns if self.controls else None
