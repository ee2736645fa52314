"""The live evaluator's side of journal backfill, and revisions of finals by late fixes.

Gaps: a rover's fixes are released in GNSS-time order after the reorder window
(`EvaluatorConfig.reorder_s`). When a released fix's `seq` jumps ahead of the previous one, the
fixes between are missing: a `Gap` of seqs `lo..hi` bracketed by the GNSS times of the two
fixes around it. A `seq` that goes backwards is a rover restart (seq starts at 0 in every
process run of the rover): it is no gap, and nothing is asked across it. The bracket goes with
every request (`after=`/`before=`), so the rover answers only fixes of that span even when its
seq numbers repeat across restarts (rover_agent.backfill). A span whose seqs are not known (a
resumed run's history after the evaluator's own restart: the rover may have restarted in it,
counting from 0 again) is asked for by time alone (`after=..;before=..`, `on_span`), in pieces
of at most `max_request` fixes at 100 Hz.

Requests: a gap still open `after_s` (1 s) after its release is asked of the rover with an
asynchronous `get` on `navtest/<trial>/rover/<rover>/journal?from=..;to=..;after=..;before=..;
publish=1` (consolidation off: every chunk is a reply on the same key). At most one request per
rover is outstanding (and at most `rate_hz` a second over every rover, when set); a gap not
closed when its request ends is asked again after `backoff_s`, 2x, 4x ..., and abandoned after
`tries` requests (counted `backfill_failed`, its fixes that never came `backfill_missing`,
logged). Replies go to the evaluator's normal path (`BackfillHost.backfill_reply`: validation,
dedupe, reorder, late) like any sample on the fix key, and the batches the rover republishes on
its fix key arrive through the subscription: the second copy of each fix is a duplicate. The
recorder (evaluator.recorder) runs the same manager with `republish` off: it writes the replies
into the recording itself.

Revisions: a late fix (older than what was released) that falls in the span of a run whose
final report was already published is kept for that run, for `revise_window_s` after the run
ended; `settle_s` after the last such fix the run's final is recomputed from its fixes plus the
late ones (the same `run_item` as offline) and published again with `revision` 1, 2, ...; the
query cache and the run's files follow. Late fixes after the window are counted
(`late_after_final`) and logged. Offline (`navtest evaluate` on the recording, which holds the
republished batches) the same fixes fall in the same run: runs are bounded by the controls'
GNSS-time boundaries (from the fixes published before the control, which the live evaluator
had released by then) or by the run's first/last fix, so the revised final equals the
re-evaluation number for number. In auto mode the segmenter saw the run with the gap; a gap
right at an automatic start or end can move that boundary by the missing fixes offline (the
final is still revised with every late fix inside the live run's span).

Everything here runs on the evaluator's main loop, except the reply callbacks, which only put
into a thread-safe queue. The manager knows the evaluator only as a `BackfillHost` and sends
requests through a `Requester` (the service's Zenoh `get`; tests answer them in-process).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import queue
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from evaluator.live_runs import RunSlice, dedupe_sorted
from evaluator.ordering import fix_columns
from navtest import keys
from navtest.backfill_query import BackfillRequest
from navtest.fixes import FixArray
from navtest.ratelog import RateLog, TokenBucket
from navtest.schema import Fix

log = logging.getLogger("navtest.evaluator")

#: per-rover counters (in a live final's `live` section and, summed, in the evaluator status)
BACKFILL_COUNTERS = (
    "seq_gaps", "backfill_requested", "backfill_fixes", "backfill_closed", "backfill_failed",
    "backfill_errors", "late_into_final", "late_after_final", "revisions",
)  # fmt: skip

#: the highest fix rate assumed where a span's number of fixes is not known (pieces of a
#: request by time hold at most `max_request` fixes at this rate)
MAX_FIX_RATE_HZ = 100

#: fixes of the gaps given up that never arrived (per rover only: not in BACKFILL_COUNTERS)
MISSING = "backfill_missing"

#: sends one request: (selector, on_reply(payload or None, error text or None), on_done);
#: False when it could not be sent (no session yet, or closing)
Requester = Callable[[str, Callable[[bytes | None, str | None], None], Callable[[], None]], bool]


class BackfillHost(Protocol):
    """What the manager needs of the evaluator."""

    def backfill_reply(self, rover_id: str, payload: bytes, now: float) -> None:
        """A reply payload (a FixBatch) of the rover's journal, to be taken like a sample on
        its fix key (validation, dedupe, reorder, late fixes, revisions)."""

    def revise(self, rover_id: str, sl: RunSlice, revision: int) -> None:
        """Publish revision `revision` (1, 2, ...) of a finished run's final, evaluated on
        `sl` (the run's fixes with the late ones)."""


def zenoh_get(
    session: Any,
    selector: str,
    on_reply: Callable[[bytes | None, str | None], None],
    on_done: Callable[[], None],
    timeout_s: float,
) -> bool:
    """Send one backfill request as a Zenoh `get` on `session` (every reply chunk on the same
    key: no consolidation); `on_reply` gets each payload or error text, `on_done` the end.
    Returns False when there is no session. The callbacks run on Zenoh's threads: they must
    only hand over (the manager's queue)."""
    if session is None:
        return False
    import zenoh

    def cb(reply: Any) -> None:
        try:
            ok = reply.ok
            if ok is not None:
                on_reply(ok.payload.to_bytes(), None)
            else:
                on_reply(None, reply.err.payload.to_bytes().decode("utf-8", "replace"))
        except Exception as e:  # a Zenoh callback must never raise
            on_reply(None, f"internal: {type(e).__name__}: {e}")

    session.get(
        selector,
        zenoh.handlers.Callback(cb, drop=on_done),
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    )
    return True


def no_requests(
    _selector: str,
    _on_reply: Callable[[bytes | None, str | None], None],
    _on_done: Callable[[], None],
) -> bool:
    """A Requester with no transport: nothing is sent (the gap is asked again later)."""
    return False


@dataclass
class BackfillConfig:
    """Options of backfill and revisions (see module doc); times in seconds."""

    enabled: bool = True
    #: how long a released gap stays open before it is asked for
    after_s: float = 1.0
    #: requests per gap before it is abandoned (8: about 2 minutes with the doubling wait,
    #: so a rover out of reach for a link cut and a restart still fills its gaps)
    tries: int = 8
    #: wait before the second request; doubled for each further one
    backoff_s: float = 1.0
    #: timeout of one request
    timeout_s: float = 5.0
    #: seqs asked for in one request (a longer gap is asked in pieces)
    max_request: int = 5000
    #: a longer jump in seq is noted, not asked for (about 3 h at 10 Hz)
    max_gap: int = 100_000
    #: open gaps remembered per rover (the oldest is given up beyond)
    max_gaps: int = 1000
    #: requests per second over every rover together (0: only one per rover at a time)
    rate_hz: float = 0.0
    #: ask the rover to republish its answer on its fix key (`publish=1`: the recorder and
    #: viewers get it too); the recorder, which writes the replies itself, does not
    republish: bool = True
    #: how long a finished run's fixes are kept for revisions
    revise_window_s: float = 300.0
    #: a revision waits this long after the latest late fix (one revision per backfill)
    settle_s: float = 0.3
    #: how long a stopping evaluator waits for the requests still being answered (a resumed
    #: run's history, a gap) before it writes its finals
    shutdown_wait_s: float = 30.0


@dataclass(eq=False)
class Gap:
    """Missing seqs `lo..hi` of a rover between GNSS times `after_t_ns` and `before_t_ns`
    (exclusive, ns); `got` holds the seqs that arrived since. A gap `by_time` is every fix
    of the bracket whatever its seq (`lo`/`hi` unused, `got` holds GNSS times; `open_end`)."""

    lo: int
    hi: int
    after_t_ns: int
    before_t_ns: int
    #: monotonic time (s) from which it may be asked for
    due: float
    got: set[int] = field(default_factory=set)
    tries: int = 0
    requested: bool = False
    #: a span of unknown size (the tail of a rover's previous process run, `on_restart`): the
    #: rover's first answer closes it (a bracketed answer holds all it has of the span)
    open_end: bool = False
    answered: bool = False
    by_time: bool = False

    @property
    def size(self) -> int:
        """Number of seqs in the gap."""
        return self.hi - self.lo + 1

    @property
    def complete(self) -> bool:
        """Every missing fix arrived (a gap by time: only its answer says so)."""
        return not self.by_time and len(self.got) >= self.size

    def covers(self, seq: int, t_ns: int) -> bool:
        """Whether a fix with this seq and GNSS time (ns) is one of the missing ones."""
        return (self.by_time or self.lo <= seq <= self.hi) and (
            self.after_t_ns < t_ns < self.before_t_ns
        )

    def describe(self) -> str:
        """The whole gap as `BackfillRequest.describe` writes it, for log lines."""
        if self.by_time:
            return BackfillRequest.between(self.after_t_ns, self.before_t_ns).describe()
        return BackfillRequest(self.lo, self.hi).describe()

    def parameters(self, publish: bool = True) -> str:
        """Selector parameters asking for the seqs still missing (from the first to the last
        of them) inside the gap's GNSS-time bracket, republished unless `publish` is False;
        for a gap by time, every fix of the bracket."""
        if self.by_time:
            return BackfillRequest.between(self.after_t_ns, self.before_t_ns, publish).parameters()
        lo, hi = self.lo, self.hi
        while lo in self.got and lo < hi:
            lo += 1
        while hi in self.got and hi > lo:
            hi -= 1
        return BackfillRequest(lo, hi, self.after_t_ns, self.before_t_ns, publish).parameters()


def split_gap(
    prev_seq: int, prev_t_ns: int, seq: int, t_ns: int, due: float, max_request: int
) -> list[Gap]:
    """The gap between two consecutive released fixes (seq prev_seq < seq - 1), in pieces of at
    most `max_request` seqs, each with the same GNSS-time bracket."""
    out = []
    lo = prev_seq + 1
    while lo < seq:
        hi = min(seq - 1, lo + max_request - 1)
        out.append(Gap(lo, hi, prev_t_ns, t_ns, due))
        lo = hi + 1
    return out


@dataclass(eq=False)
class Finished:
    """A finished run kept for revisions: its slice (fixes so far), GNSS-time span, the
    latest revision, and late fixes waiting for the next one."""

    slice: RunSlice
    t_lo_ns: int
    t_hi_ns: int
    #: the end is inclusive (a control's boundary is not: fixes before it are the run's)
    hi_inclusive: bool
    #: the loop's clock (s) when the manager first saw it (NaN until then)
    ended_mono: float = math.nan
    revision: int = 0
    pending: list[Fix] = field(default_factory=list)
    last_late_mono: float = -math.inf

    def contains(self, t_ns: int) -> bool:
        """Whether a fix at GNSS time t_ns (ns) belongs to the run."""
        if t_ns < self.t_lo_ns:
            return False
        return t_ns <= self.t_hi_ns if self.hi_inclusive else t_ns < self.t_hi_ns


def finished_span(sl: RunSlice) -> tuple[int, int, bool]:
    """(first, last GNSS ns, last inclusive) of the times that belong to a finished run, as
    RunTracker/runs_of_rover place fixes: from the run's start boundary (control or automatic
    start; its first fix for a run started by the first fix) to its end (a control's boundary,
    exclusive; an automatic end or the end of the data, inclusive)."""
    t = sl.fixes.t_ns
    lo = sl.t_start_ns if sl.t_start_ns is not None else int(t[0])
    if sl.t_end_ns is None:
        return int(lo), int(t[-1]), True
    return int(lo), int(sl.t_end_ns), sl.ended_by != "control"


class RoverBackfill:
    """Gaps and finished runs of one rover (held by evaluator.live.RoverLive). The hooks
    cost nothing per ordinary fix: RoverLive calls them only for a gap or a late fix."""

    def __init__(
        self, rover_id: str, counts: Counter[str], logger: logging.Logger | None = None
    ) -> None:
        self.id = rover_id
        self.counts = counts
        self.cfg = BackfillConfig()
        self.totals: Counter[str] | None = None
        self.gaps: list[Gap] = []
        self.outstanding: Gap | None = None
        self.sent_mono = 0.0
        self.finished: deque[Finished] = deque()
        #: spans of finished runs whose fixes were let go (late fixes there are counted)
        self.expired: deque[tuple[int, int, bool, int]] = deque(maxlen=256)
        self.wake: Callable[[RoverBackfill], None] | None = None
        # (the recorder's lines go to its own logger)
        self._ratelog = RateLog(logger or log, 5.0, prefix=rover_id)

    # ------------------------------------------------------------------ bookkeeping
    def count(self, key: str, n: int = 1) -> None:
        """Count on the rover and on the evaluator's totals."""
        self.counts[key] += n
        if self.totals is not None:
            self.totals[key] += n

    def log_limited(self, kind: str, level: int, msg: str, *args: Any) -> None:
        """One line per rover and kind every 5 s at most (with how many were not logged)."""
        self._ratelog.hit(kind, level, msg, *args)

    @property
    def busy(self) -> bool:
        """Anything to do (gaps, pending revisions, finished runs to let go)."""
        return bool(self.gaps or self.outstanding is not None or self.finished)

    def _wake(self) -> None:
        if self.wake is not None:
            self.wake(self)

    # ------------------------------------------------------------------ hooks
    def on_gap(self, prev_seq: int, prev_t_ns: int, seq: int, t_ns: int, now: float) -> None:
        """A released fix (seq, t_ns) follows the released (prev_seq, prev_t_ns) with seqs
        missing between (the reorder window has passed)."""
        n = seq - prev_seq - 1
        self.count("seq_gaps")
        cfg = self.cfg
        if not cfg.enabled:
            return
        if n > cfg.max_gap:
            self.log_limited(
                "gap_too_large",
                logging.WARNING,
                "seq jumps from %d to %d (%d missing, more than %d): not asked for",
                prev_seq,
                seq,
                n,
                cfg.max_gap,
            )
            return
        self.gaps += split_gap(prev_seq, prev_t_ns, seq, t_ns, now + cfg.after_s, cfg.max_request)
        while len(self.gaps) > cfg.max_gaps:
            old = next(g for g in self.gaps if g is not self.outstanding)
            self.gaps.remove(old)
            self.count("backfill_failed")
            if not old.open_end:
                self.count(MISSING, old.size - len(old.got))
            self.log_limited(
                "too_many_gaps",
                logging.WARNING,
                "more than %d open gaps: gave up %s",
                cfg.max_gaps,
                old.describe(),
            )
        self.log_limited(
            "gap",
            logging.INFO,
            "seq %d-%d missing (%d fixes) after the reorder window",
            prev_seq + 1,
            seq - 1,
            n,
        )
        self._wake()

    def on_restart(
        self, prev_seq: int, prev_t_ns: int, seq: int, t_ns: int, now: float, max_seqs: int
    ) -> None:
        """A fix (seq, t_ns) of a new process run of the rover (seq went back) follows the
        latest one of the previous run (prev_seq, prev_t_ns): the fixes between them in GNSS
        time may be missing from both runs, the previous one's tail (seqs from prev_seq + 1,
        at most `max_seqs`, as many as the rover has: `open_end` gaps) and the new one's
        head (seqs 0 to seq - 1, an ordinary gap)."""
        cfg = self.cfg
        if not cfg.enabled or t_ns <= prev_t_ns + 1:
            return
        if seq > 0:
            self.on_gap(-1, prev_t_ns, seq, t_ns, now)
        n = min(max_seqs, cfg.max_gap)
        if n <= 0:
            return
        tail = split_gap(prev_seq, prev_t_ns, prev_seq + n + 1, t_ns, now + cfg.after_s,
                         cfg.max_request)  # fmt: skip
        for g in tail:
            g.open_end = True
        self.gaps += tail
        self.count("restart_spans")
        self._wake()

    def on_span(self, after_t_ns: int, before_t_ns: int, now: float) -> None:
        """Every fix strictly between these GNSS times (ns) may be missing, whatever its seq
        (ordering.RoverOrder.expect_after: a resumed run's history): asked for by time, in
        pieces of at most `max_request` fixes at `MAX_FIX_RATE_HZ`."""
        cfg = self.cfg
        if not cfg.enabled or before_t_ns <= after_t_ns + 1:
            return
        step = max(1, cfg.max_request) * (10**9 // MAX_FIX_RATE_HZ)
        lo = after_t_ns
        while lo < before_t_ns - 1:
            hi = min(before_t_ns, lo + step + 1)
            self.gaps.append(Gap(0, -1, lo, hi, now + cfg.after_s, open_end=True, by_time=True))
            lo = hi - 1  # (the brackets are exclusive: the pieces meet without a hole)
        self.count("restart_spans")
        self.log_limited(
            "span",
            logging.INFO,
            "fixes of GNSS %d-%d ns missing (any seq): asked for by time",
            after_t_ns,
            before_t_ns,
        )
        self._wake()

    def on_late(self, f: Fix) -> None:
        """A late fix arrived: it may fill a gap."""
        seq, t = f.seq, f.t_gnss_ns
        for g in self.gaps:
            if g.covers(seq, t):
                key = t if g.by_time else seq
                if key in g.got:
                    return
                g.got.add(key)
                if g.requested:
                    self.count("backfill_fixes")
                if g.complete:
                    self.gaps.remove(g)
                    if g.requested:
                        self.count("backfill_closed")
                        self.log_limited(
                            "closed",
                            logging.INFO,
                            "backfill of %s complete (%d fixes, %d request(s))",
                            g.describe(),
                            g.size,
                            g.tries,
                        )
                return

    def late_for_final(self, fix: Fix, now: float) -> bool:
        """A late fix outside the open run: kept for the revision of the finished run whose
        span holds it (True), counted when that run's window has passed (True), else False."""
        t = fix.t_gnss_ns
        for f in reversed(self.finished):
            if f.contains(t):
                f.pending.append(fix)
                f.last_late_mono = now
                self.count("late_into_final")
                self._wake()
                return True
        for lo, hi, incl, run in self.expired:
            if lo <= t and (t <= hi if incl else t < hi):
                self.count("late_after_final")
                self.log_limited(
                    "late_after_final",
                    logging.WARNING,
                    "a late fix (seq %d) of run %d arrived after its revision window: counted, "
                    "the final stays as it is",
                    fix.seq,
                    run,
                )
                return True
        return False

    def retain(self, sl: RunSlice) -> None:
        """A run's first final was published: keep its fixes for revisions."""
        if len(sl.fixes) == 0 or self.cfg.revise_window_s <= 0:
            return
        lo, hi, incl = finished_span(sl)
        self.finished.append(Finished(sl, lo, hi, incl))
        self._wake()

    def expire(self, now: float) -> None:
        """Let go of finished runs older than the revision window (pending ones first revised)."""
        w = self.cfg.revise_window_s
        for f in self.finished:
            if math.isnan(f.ended_mono):
                f.ended_mono = now  # the window runs on the loop's clock
        while (
            self.finished and now - self.finished[0].ended_mono > w and not self.finished[0].pending
        ):
            f = self.finished.popleft()
            self.expired.append((f.t_lo_ns, f.t_hi_ns, f.hi_inclusive, f.slice.run))


class BackfillManager:
    """Requests and revisions for every rover of one evaluator (see module doc), of trial
    `trial_name`. `tick` runs on the main loop; `finalized` is told of every final."""

    def __init__(
        self,
        host: BackfillHost,
        cfg: BackfillConfig,
        trial_name: str,
        requester: Requester = no_requests,
    ) -> None:
        self.host = host
        self.cfg = cfg
        self.trial_name = trial_name
        #: sends a request (the service's Zenoh `get`; tests replace it)
        self.requester: Requester = requester
        self.totals: Counter[str] = Counter()
        #: every rover adopted, and those with something to do
        self.rovers: dict[str, RoverBackfill] = {}
        self.active: dict[str, RoverBackfill] = {}
        self._inbox: queue.SimpleQueue[tuple[str, Gap, bytes | None, str | None, bool]] = (
            queue.SimpleQueue()
        )
        self._next_sweep = 0.0
        self._bucket = TokenBucket(cfg.rate_hz, max(1.0, cfg.rate_hz)) if cfg.rate_hz > 0 else None

    def adopt(self, rb: RoverBackfill) -> None:
        """Configure a rover's state (called when the evaluator creates the rover)."""
        rb.cfg = self.cfg
        rb.totals = self.totals
        rb.wake = self._wake
        self.rovers[rb.id] = rb

    def _wake(self, rb: RoverBackfill) -> None:
        self.active[rb.id] = rb

    # ------------------------------------------------------------------ requests
    def _send(self, rb: RoverBackfill, g: Gap, now: float) -> None:
        rid = rb.id
        selector = f"{keys.rover_journal(self.trial_name, rid)}?{g.parameters(self.cfg.republish)}"
        inbox = self._inbox

        def on_reply(payload: bytes | None, err: str | None) -> None:
            inbox.put((rid, g, payload, err, False))

        def on_done() -> None:
            inbox.put((rid, g, None, None, True))

        try:
            sent = self.requester(selector, on_reply, on_done)
        except Exception as e:  # a closing session: try again later
            rb.log_limited("send_failed", logging.WARNING, "backfill request failed: %s", e)
            sent = False
        if not sent:
            g.due = now + self.cfg.backoff_s
            return
        g.tries += 1
        g.requested = True
        rb.outstanding = g
        rb.sent_mono = now
        rb.count("backfill_requested")
        rb.log_limited(
            "request",
            logging.INFO,
            "asking the rover for %s (try %d of %d): %s",
            g.describe(),
            g.tries,
            self.cfg.tries,
            selector,
        )

    def _done(self, rb: RoverBackfill, g: Gap, now: float) -> None:
        if rb.outstanding is g:
            rb.outstanding = None
        if g.open_end and g.answered and g in rb.gaps:
            rb.gaps.remove(g)  # all the rover has of the span came
            rb.count("backfill_closed")
        elif g in rb.gaps:
            # not closed by this request: ask again later (2x the wait each time)
            g.due = now + self.cfg.backoff_s * 2 ** max(0, g.tries - 1)

    def _drain(self, now: float) -> None:
        if self._inbox.empty():
            return
        while True:
            try:
                rid, g, payload, err, done = self._inbox.get_nowait()
            except queue.Empty:
                return
            rb = self.rovers.get(rid)
            if rb is None:
                continue
            if done:
                self._done(rb, g, now)
            elif err is not None:
                rb.count("backfill_errors")
                rb.log_limited(
                    "reply_error", logging.WARNING, "backfill reply error: %s", err[:200]
                )
            elif payload is not None:
                g.answered = True
                self.host.backfill_reply(rid, payload, now)

    # ------------------------------------------------------------------ revisions
    def _revise(self, rb: RoverBackfill, f: Finished) -> None:
        late, f.pending = f.pending, []
        if not late:
            return
        fx_new, tp_new = fix_columns(late)
        old = f.slice
        fx = FixArray.concat([old.fixes, fx_new])
        tp = np.concatenate([old.t_pub_ns, tp_new])
        fx, tp, _dups = dedupe_sorted(fx, tp)
        if len(fx) == len(old.fixes):
            return  # every one was already in the run
        f.slice = dataclasses.replace(old, fixes=fx, t_pub_ns=tp)
        f.revision += 1
        rb.count("revisions")
        log.info(
            "%s run %d revised (revision %d): %d late fixes, %d -> %d fixes",
            rb.id,
            old.run,
            f.revision,
            len(fx) - len(old.fixes),
            len(old.fixes),
            len(fx),
        )
        self.host.revise(rb.id, f.slice, f.revision)

    def finalized(self, rb: RoverBackfill, sl: RunSlice, revision: int) -> None:
        """A final of the rover was published: its first keeps the run for revisions."""
        if revision == 0 and self.cfg.revise_window_s > 0:
            rb.retain(sl)

    # ------------------------------------------------------------------ the loop
    def tick(self, now: float, *, force: bool = False) -> None:
        """Feed replies, send due requests, publish due revisions, let go of old runs.
        `force`: revise whatever is pending now (shutdown)."""
        self._drain(now)
        if not self.active or (now < self._next_sweep and not force):
            return
        self._next_sweep = now + 0.05
        cfg = self.cfg
        for rid, rb in list(self.active.items()):
            if rb.outstanding is not None and now - rb.sent_mono > cfg.timeout_s + 5.0:
                self._done(rb, rb.outstanding, now)  # its end never came (session closing)
            if rb.outstanding is None and rb.gaps and not force:
                for g in rb.gaps:
                    if g.due <= now:
                        if g.tries >= cfg.tries:
                            rb.gaps.remove(g)
                            rb.count("backfill_failed")
                            if not g.open_end:  # (of an open-ended span: not known)
                                rb.count(MISSING, g.size - len(g.got))
                            rb.log_limited(
                                "failed",
                                logging.WARNING,
                                "backfill of %s abandoned after %d requests (%d fixes arrived)",
                                g.describe(),
                                g.tries,
                                len(g.got),
                            )
                        elif self._bucket is None or self._bucket.take(now):
                            self._send(rb, g, now)
                        break
            for f in list(rb.finished):
                if f.pending and (force or now - f.last_late_mono >= cfg.settle_s):
                    self._revise(rb, f)
            rb.expire(now)
            if not rb.busy:
                del self.active[rid]

    def answering(self) -> bool:
        """Whether a rover is answering: a request out, or a gap asked before that will be
        asked again (never without a network: nothing is ever asked)."""
        tries = self.cfg.tries
        return any(
            rb.outstanding is not None or any(g.requested and g.tries < tries for g in rb.gaps)
            for rb in self.active.values()
        )

    def status(self) -> dict[str, int]:
        """Totals for the evaluator status: counters plus `gaps_open` now."""
        out = {k: int(self.totals.get(k, 0)) for k in BACKFILL_COUNTERS}
        out["gaps_open"] = sum(len(rb.gaps) for rb in self.active.values())
        return out
