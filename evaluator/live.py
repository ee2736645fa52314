"""The live evaluator service: one wildcard subscription to every rover's fixes, runs decided
by control messages or automatically (evaluator.live_runs), live metrics from the engine's
streaming form, final reports at each run's end, a queryable for all of it, and a status.

Threading: one main loop owns all state. It polls the fix and control FifoChannels (faster
than callbacks), releases fixes in GNSS-time order through a small per-rover reorder buffer,
and publishes what is due. The queryable's callback only reads a dict of ready-encoded
payloads (`_cache`), so it never touches the state. Report files are written by a child
process (evaluator.report_writer), so figures never hold the interpreter lock against the main
loop.

Ordering and duplicates: per rover, a fix already seen (same GNSS epoch) is a duplicate and
dropped (counted). A fix whose seq follows the last released one passes at once; otherwise it
waits in the reorder buffer up to `reorder_s` for the missing ones, then the buffer releases
in GNSS-time order (a lasting gap is noted in the run's `sequence` report). A fix older than
what was already released is "late": it still joins its run (the live accumulator is rebuilt
once; the final report is computed from the run's fixes in time order anyway).
"""

from __future__ import annotations

import contextlib
import gc
import heapq
import logging
import math
import threading
import time
import zlib
from array import array
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from evaluator.backfill import BACKFILL_COUNTERS, BackfillConfig, BackfillManager, RoverBackfill
from evaluator.live_runs import (
    RECENT_ROWS,
    Located,
    RunSlice,
    RunTracker,
    control_boundary_ns,
    rows_to_fixes,
    run_item,
)
from evaluator.paths import match_many
from evaluator.report_writer import ReportWriter
from navtest import keys, schema
from navtest.errors import NavtestError, SchemaError
from navtest.fixes import FixArray
from navtest.ratelog import RateLog, TokenBucket
from navtest.trial import ID_RE, RoverSpec, Trial
from navtest.zconf import ZenohOptions, open_session, publisher_fix, publisher_lossy

log = logging.getLogger("navtest.evaluator")

_FIX_FIELDS = (
    "t_gnss_ns", "lat_deg", "lon_deg", "h_m", "quality", "sats", "hdop", "h_acc_m",
    "speed_mps", "course_deg", "corr_age_s", "seq",
)  # fmt: skip


#: duplicate detection remembers the last 1-2 generations of this many GNSS epochs per rover
#: (older repeats are caught as "late" and dropped when the run is evaluated in time order)
SEEN_GENERATION = 1024

#: per-rover arrival counters reported in a live final report's "live" section
ARRIVAL_COUNTERS = (
    "received", "duplicates", "reordered", "late", "late_outside_run", "control_repeats",
    "seq_restarts", "time_future", "time_past", "controls_rate_limited", *BACKFILL_COUNTERS,
)  # fmt: skip

#: defaults of the bounds on what the network may send (EvaluatorConfig): without the
#: router's access control any peer may publish on any key, so nothing a message says may
#: grow the state or the work without limit. One day either way of GNSS time: a week-number
#: rollover or a bad first fix is off by years, an unsynchronised clock by minutes
MAX_AHEAD_S = 86_400.0
MAX_BEHIND_S = 86_400.0
MAX_UNKNOWN_ROVERS = 256
#: a fix is ~200 bytes, a backfill FixBatch of 500 fixes ~80 KB
MAX_PAYLOAD_BYTES = 1 << 20
#: controls handled per second (all rovers) and in a burst; per rover a tenth of each
CONTROL_RATE_HZ = 50.0
CONTROL_BURST = 200


#: the LiveMetrics envelope (its fields are written in schema order in `_publish_live`)
_LIVE_TYPE = schema.LiveMetrics.TYPE
_LIVE_VERSION = schema.LiveMetrics.VERSION

#: how often the main loop moves what survived into the collector's permanent generation,
#: and how often it runs a full collection over everything (see `gc_tick`)
_FREEZE_S = 1.0
_FULL_GC_S = 300.0

#: fix samples taken per pass of the main loop at most (~25 ms of reception). After a stall
#: the whole backlog is read before the live metrics it made due go out, so they carry the
#: newest fixes: with 128 per pass, a rover published while its later fixes still waited in
#: the queue (measured at 10,000 fixes/s, pinned: p99 298 and 178 ms against 66 and 109 ms)
_PASS_SAMPLES = 2048

#: rovers published per pass of the main loop at most while a backlog of due live metrics
#: drains (about 10 ms of work), so fixes and controls keep being received meanwhile
_PUBLISH_SLICE = 64

#: live metrics that fell due wait at most this long (s), or until this many rovers are due,
#: to go out together: each publication pass has a fixed cost (columns, ENU, path matching
#: are one numpy/pyproj call per pass), which one or two rovers a pass would pay each time
_PUBLISH_WAIT_S = 0.003
_PUBLISH_BATCH = 16

#: in a backlog of due live metrics, those due for less than this (s) go out first
_FRESH_S = 0.02

#: distinct controls remembered per rover to drop repeats (`navtest run` repeats a control a
#: few times within seconds)
_CONTROL_IDS = 256

#: GNSS and publish times and sequence numbers are kept in int64 columns
_I64_END = 1 << 63

_FLOAT_OPT = ("hdop", "h_acc_m", "speed_mps", "course_deg", "corr_age_s")
_isfinite = math.isfinite


def _fast_fix_row(payload: bytes) -> tuple[str, tuple[Any, ...]] | None:
    """(rover, row) for a well-formed `fix` payload in its usual form (exact types, every
    value in range), else None: the caller then validates with `schema.decode`, which
    accepts the same messages and says precisely what is wrong with the others. About 4x
    cheaper than the general validation at 10,000 fixes/s."""
    try:
        d = msgpack.unpackb(payload, raw=False)
    except Exception:
        return None
    if type(d) is not dict or d.get("type") != "fix" or d.get("v") != schema.Fix.VERSION:
        return None
    try:
        rover = d["rover"]
        seq = d["seq"]
        t = d["t_gnss_ns"]
        tp = d["t_pub_ns"]
        lat = d["lat_deg"]
        lon = d["lon_deg"]
    except KeyError:
        return None
    h = d.get("h_m", 0.0)
    q = d.get("quality", 0)
    sats = d.get("sats")
    if not (
        type(rover) is str and type(seq) is int and type(t) is int and type(tp) is int
        and type(lat) is float and type(lon) is float and type(h) is float and type(q) is int
        and 0 <= seq < _I64_END and 0 <= t < _I64_END and 0 <= tp < _I64_END and 0 <= q <= 9
        and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 360.0 and _isfinite(h)
        and (sats is None or type(sats) is int)
    ):  # fmt: skip
        return None
    opt = []
    for k in _FLOAT_OPT:
        v = d.get(k)
        if v is None:
            opt.append(math.nan)
        elif type(v) is float and _isfinite(v):
            opt.append(v)
        else:
            return None
    base = d.get("base")
    if base is not None and type(base) is not str:
        return None
    return rover, (t, lat, lon, h, q, -1 if sats is None else sats, *opt, seq, tp)


def fix_row(f: schema.Fix) -> tuple[Any, ...]:
    """A validated fix as a row tuple (FixArray column order, then t_pub_ns)."""
    return (
        f.t_gnss_ns,
        f.lat_deg,
        f.lon_deg,
        f.h_m,
        f.quality,
        -1 if f.sats is None else f.sats,
        math.nan if f.hdop is None else f.hdop,
        math.nan if f.h_acc_m is None else f.h_acc_m,
        math.nan if f.speed_mps is None else f.speed_mps,
        math.nan if f.course_deg is None else f.course_deg,
        math.nan if f.corr_age_s is None else f.corr_age_s,
        f.seq,
        f.t_pub_ns,
    )


@dataclass
class EvaluatorConfig:
    """Options of the live evaluator."""

    trial: Trial
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    evaluator_id: str = "eval1"
    #: rover id chunk (zenoh key-expression syntax: `*`, `a$*`) or a whole key expression
    rovers: str = "*"
    out_dir: Path | None = None
    live_hz: float = 2.5
    reorder_s: float = 1.0
    #: how long a control waits for the rover's fixes to pass its time
    grace_s: float = 2.0
    #: evaluate rovers the trial does not list (against no path) instead of only listing them
    evaluate_unknown: bool = True
    status_period_s: float = 1.0
    #: per-fix errors in LiveMetrics (recent_seq / recent_error_m) for viewers
    recent_errors: bool = True
    #: journal backfill of seq gaps and revisions of finals by late fixes (evaluator.backfill)
    backfill: BackfillConfig = field(default_factory=BackfillConfig)
    #: a fix whose GNSS time is more than this ahead of the evaluator's clock is rejected
    #: (`time_future`), one more than `max_behind_s` older than the rover's newest released
    #: fix too (`time_past`); s
    max_ahead_s: float = MAX_AHEAD_S
    max_behind_s: float = MAX_BEHIND_S
    #: rovers the trial does not list tracked at most; fixes and controls of more are
    #: rejected (`unknown_rover_cap`)
    max_unknown_rovers: int = MAX_UNKNOWN_ROVERS
    #: a fix or control payload larger than this (bytes) is rejected before it is decoded
    #: (`payload_too_large`)
    max_payload_bytes: int = MAX_PAYLOAD_BYTES
    #: controls handled per second on average and in a burst (all rovers, the burst at least
    #: two per trial rover; each rover a tenth of both, at least 2/s and 10); more are
    #: rejected (`control_rate`) before decoding
    control_rate_hz: float = CONTROL_RATE_HZ
    control_burst: int = CONTROL_BURST


class RoverLive:
    """Live state of one rover: dedupe, reorder buffer, run tracker, counters."""

    def __init__(
        self,
        rover_id: str,
        spec: RoverSpec | None,
        trial: Trial,
        evaluate: bool,
        reorder_s: float = 1.0,
        locate: Callable[[str, FixArray], tuple[Any, Any, Any]] | None = None,
    ) -> None:
        self.id = rover_id
        self.reorder_s = reorder_s
        self.locate = locate
        self.last_enu: tuple[float | None, float | None, float | None] = (None, None, None)
        self.spec = spec
        self.evaluate = evaluate
        self.tracker: RunTracker | None = (
            RunTracker(rover_id, spec, trial, live=True) if evaluate else None
        )
        self.seen_new: set[int] = set()
        self.seen_old: set[int] = set()
        self.heap: list[tuple[int, int, float, tuple[Any, ...]]] = []
        self.last_seq = -1
        self.max_seq = -1
        self.last_t = -(1 << 62)  # GNSS time (ns) of the latest released fix
        self.released: list[tuple[Any, ...]] = []  # released, not yet fed to the tracker
        # GNSS and publish times (ns) of the latest released fixes (at least RECENT_ROWS,
        # at most twice that): raw int64 arrays, not tuples, so the garbage collector has
        # nothing to walk through (1,000 rovers x 4096 tuples made its full passes take tens
        # of milliseconds, a stall of every rover's live metrics)
        self.recent_t = array("q")
        self.recent_p = array("q")
        self.controls: deque[tuple[str, int, float, str]] = deque()
        #: the latest `_CONTROL_IDS` distinct controls (repeats are dropped), as a set and in
        #: arrival order; and this rover's control rate limit (made at its first control)
        self.control_ids: set[tuple[str, int, str]] = set()
        self.control_order: deque[tuple[str, int, str]] = deque()
        self.control_bucket: TokenBucket | None = None
        self.counts: Counter[str] = Counter()
        #: seq gaps, backfill requests, finished runs kept for revisions (evaluator.backfill)
        self.backfill = RoverBackfill(rover_id, self.counts)
        self.last_pub = 0.0
        #: where in the live period this rover's live periods start (GNSS ns, set by the
        #: evaluator from its id: rovers spread evenly over the period)
        self.pub_phase_ns = 0
        #: GNSS time (ns) of the newest fix its last live metrics carried, and when it was
        #: released (monotonic s)
        self.pub_fix_gnss_ns = -(1 << 62)
        self.pub_fix_mono = -1e12
        self.dirty = True
        #: a fix was released since the last LiveMetrics (publish right after it: fresh data)
        self.fresh = False
        #: monotonic time (s) of the latest release: live metrics wait for a fix released
        #: after their minimum gap, so they carry a fix only milliseconds old
        self.fresh_mono = -math.inf
        self.last_row: tuple[Any, ...] | None = None
        #: seq and signed error (m) of each fix located since the last LiveMetrics
        self.recent_seq: list[int] = []
        self.recent_err: list[float] = []
        self.state_published = ""
        #: waiting in the evaluator's queue of live metrics to publish (`LiveEvaluator._due`),
        #: since when (monotonic s)
        self.queued = False
        self.due_mono = 0.0

    # ------------------------------------------------------------------ arrival
    def arrive(self, row: tuple[Any, ...], now: float) -> None:
        """One validated fix row arrives."""
        t = row[0]
        if t in self.seen_new or t in self.seen_old:
            self.counts["duplicates"] += 1
            return
        self.seen_new.add(t)
        if len(self.seen_new) >= SEEN_GENERATION:
            self.rotate_seen()
        self.counts["received"] += 1
        if t <= self.last_t:
            self.counts["late"] += 1
            self._late(row, now)
            self.dirty = True
            return
        seq = row[11]
        if seq <= self.last_seq and not self.heap:
            # the seq went back (or stood still) while GNSS time went on: the receiver or its
            # agent restarted, and a new sequence begins here. Nothing earlier can still be on
            # its way, so it is released now, not held for the reorder window (which would
            # stall the rover's live metrics for `reorder_s`, and, with many rovers behind one
            # restarted agent, release all their fixes at once)
            self.counts["seq_restarts"] += 1
            self.max_seq = seq
            self._release(row, now)
            return
        if seq < self.max_seq:
            self.counts["reordered"] += 1  # arrived after a fix with a later seq
        else:
            self.max_seq = seq
        if self.heap or (self.last_seq >= 0 and seq != self.last_seq + 1):
            heapq.heappush(self.heap, (t, row[11], now, row))
            self.release(now, self.reorder_s)
        else:
            self._release(row, now)

    def _late(self, row: tuple[Any, ...], now: float) -> None:
        """A fix older than what was released: it may fill a seq gap (backfill), joins the
        open run when it falls in it, else goes to the revision of a finished run."""
        bf = self.backfill
        if bf.gaps:
            bf.on_late(row)
        if self.tracker is not None:
            fx, tp = rows_to_fixes([row])
            if not self.tracker.insert_late(fx, tp) and not bf.late_for_final(row, now):
                self.counts["late_outside_run"] += 1

    def _release(self, row: tuple[Any, ...], now: float) -> None:
        if row[11] > self.last_seq + 1 and self.last_seq >= 0:
            # seqs missing after the reorder window (a seq going backwards is a restart)
            self.backfill.on_gap(self.last_seq, self.last_t, row[11], row[0], now)
        self.last_t = row[0]
        self.last_seq = row[11]
        self.released.append(row)
        self.recent_t.append(row[0])
        self.recent_p.append(row[12])
        if len(self.recent_t) >= 2 * RECENT_ROWS:
            del self.recent_t[:-RECENT_ROWS]
            del self.recent_p[:-RECENT_ROWS]
        self.last_row = row
        self.dirty = True
        self.fresh = True
        self.fresh_mono = now

    def release(self, now: float, reorder_s: float = 1.0) -> None:
        """Release held fixes that are next in sequence or have waited long enough."""
        h = self.heap
        while h:
            t, seq, arr, row = h[0]
            if t <= self.last_t:  # overtaken by a timeout release: late
                heapq.heappop(h)
                self.counts["late"] += 1
                self._late(row, now)
                continue
            if seq == self.last_seq + 1 or self.last_seq < 0 or now - arr >= reorder_s:
                heapq.heappop(h)
                self._release(row, now)
            else:
                break

    def rotate_seen(self) -> None:
        """Forget the oldest dedupe generation (bounded memory)."""
        self.seen_old = self.seen_new
        self.seen_new = set()

    # ------------------------------------------------------------------ feeding
    def flush(self, limit_t_pub: int | None = None) -> list[RunSlice]:
        """Feed released fixes to the tracker (only those published before `limit_t_pub`
        while a control waits)."""
        if not self.released:
            return []
        if limit_t_pub is None:
            rows, self.released = self.released, []
        else:
            rows = [r for r in self.released if r[12] < limit_t_pub]
            if not rows:
                return []
            self.released = [r for r in self.released if r[12] >= limit_t_pub]
        fx, tp = rows_to_fixes(rows)
        return self._feed(fx, tp)

    def take(self, limit_t_pub: int | None = None) -> list[tuple[Any, ...]]:
        """Released rows ready to feed (only those published before `limit_t_pub`)."""
        if not self.released:
            return []
        if limit_t_pub is None:
            rows, self.released = self.released, []
            return rows
        rows = [r for r in self.released if r[12] < limit_t_pub]
        if rows:
            self.released = [r for r in self.released if r[12] >= limit_t_pub]
        return rows

    def feed_located(self, fx: FixArray, tp: Any, loc: Located) -> list[RunSlice]:
        """Feed released fixes with their ENU (m) and path match, computed by the caller
        (the same frame and path model as the engine's, so the accumulator takes them)."""
        err = None if loc.match is None else loc.match.error_m
        self._note_located(fx, loc.east_m, loc.north_m, err)
        if self.tracker is None:
            return []
        return self.tracker.feed(fx, tp, loc)

    def _note_located(self, fx: FixArray, east: Any, north: Any, err: Any) -> None:
        self._note(
            fx.seq.tolist(),
            float(east[-1]),
            float(north[-1]),
            None if err is None else err.tolist(),
        )

    def _note(
        self, seqs: list[int], east_last: float, north_last: float, errs: list[float] | None
    ) -> None:
        """The latest position and error for viewers, and the errors since the last live
        metrics (`recent_seq`, `recent_err`)."""
        e_last = None if errs is None else errs[-1]
        self.last_enu = (
            east_last,
            north_last,
            e_last if e_last is not None and math.isfinite(e_last) else None,
        )
        if errs is not None:
            if not all(map(_isfinite, errs)):
                fin = [_isfinite(x) for x in errs]
                seqs = [x for x, ok in zip(seqs, fin, strict=True) if ok]
                errs = [x for x, ok in zip(errs, fin, strict=True) if ok]
            self.recent_seq += seqs
            self.recent_err += errs
            if len(self.recent_err) > 2000:
                del self.recent_seq[:-2000]
                del self.recent_err[:-2000]

    def _feed(self, fx: FixArray, tp: Any) -> list[RunSlice]:
        if self.locate is not None and len(fx):
            # ENU and signed error of each fix, for viewers (the engine's path model)
            east, north, err = self.locate(self.id, fx)
            self._note_located(fx, east, north, err)
        if self.tracker is None:
            return []
        return self.tracker.feed(fx, tp)

    def boundary(self, t_c: int) -> int:
        """The GNSS-time boundary of a control sent at t_c (see live_runs)."""
        if not self.recent_t:
            return int(t_c)
        t_gnss = np.frombuffer(self.recent_t, dtype=np.int64)[-RECENT_ROWS:]
        t_pub = np.frombuffer(self.recent_p, dtype=np.int64)[-RECENT_ROWS:]
        return control_boundary_ns(t_gnss.copy(), t_pub.copy(), t_c)

    def control_ready(self, t_c: int, arrived: float, now: float, grace_s: float) -> bool:
        """A control can take effect once the rover's released fixes passed its time (and
        nothing older waits in the reorder buffer), or after the grace time."""
        if now - arrived >= grace_s:
            return True
        if self.last_row is None or self.last_row[12] < t_c:
            return False
        return not any(r[3][12] <= t_c for r in self.heap)

    def apply_control(self, action: str, t_c: int) -> list[RunSlice]:
        """Apply a control at its boundary (fixes before it fed first)."""
        if self.tracker is None:
            return []
        b = self.boundary(t_c)
        before = [r for r in self.released if r[0] < b]
        self.released = [r for r in self.released if r[0] >= b]
        out = []
        if before:
            fx, tp = rows_to_fixes(before)
            out += self._feed(fx, tp)
        out += self.tracker.control(action, b)
        self.dirty = True
        return out


class LiveEvaluator:
    """The service (see module doc). `run()` blocks until `stop()`; tests call both."""

    def __init__(self, cfg: EvaluatorConfig) -> None:
        self.cfg = cfg
        self.trial = cfg.trial
        self.name = cfg.trial.name
        self.rovers: dict[str, RoverLive] = {}
        self.rejects: Counter[str] = Counter()
        self._reject_log = RateLog(log, 5.0)
        #: failures of one rover's or run's computation (final, live, shutdown) by where,
        #: isolated so the other rovers go on (EvaluatorStatus.errors)
        self.errors: Counter[str] = Counter()
        self._error_log = RateLog(log, 5.0)
        self._unknown_log = RateLog(log, 5.0)
        self._control_log = RateLog(log, 1.0)
        self._unknown_n = 0
        self._ahead_ns = round(cfg.max_ahead_s * 1e9)
        self._behind_ns = round(cfg.max_behind_s * 1e9)
        # (a burst holds a start or stop of every rover of the trial at once, and a repeat)
        self._controls = TokenBucket(
            cfg.control_rate_hz, max(cfg.control_burst, 2 * len(cfg.trial.rovers))
        )
        self.fixes_total = 0
        self._stop = threading.Event()
        self._cache: dict[str, bytes] = {}
        self._pubs: dict[str, Any] = {}
        self._live_keys: dict[str, str] = {}
        #: report files of finished runs (a child process; evaluator.report_writer)
        self._reports = ReportWriter(cfg.out_dir, cfg.trial) if cfg.out_dir is not None else None
        self.session: Any = None
        self.ready = threading.Event()
        self._rate_n = 0
        self._rate_t = time.monotonic()
        #: the main loop's figures since the last status (EvaluatorStatus.loop)
        self._last_tpub_ns = 0  # t_pub_ns of the latest fix read
        self._passes = 0
        self._pass_max_s = 0.0
        self._lag_max_ns = 0
        self._due_max = 0
        self.fixes_per_s = 0.0
        self.on_final: Callable[[dict[str, Any]], None] | None = None
        self._packb = msgpack.Packer(use_bin_type=True, default=_np_default).pack
        #: fix key -> its valid rover id (parsing and checking the key once per rover)
        self._key_ids: dict[str, str] = {}
        # live metrics of a rover go out right after the release of a fix that lies in a later
        # live period of its own (`_queue_if_fresh`) than the newest fix its last ones
        # carried, `_min_gap` or more after it, or in any case `_due_gap` after it (so they
        # carry a fix milliseconds old); a rover whose fixes stop gets them `_max_gap` after
        # the last (>= 2 Hz guaranteed). Each rover's periods start at its own phase, spread
        # over the period by its id. The rule counts in the fixes' own GNSS time, not from
        # when live metrics left nor when fixes were released:
        # - rovers published together after a stall fall back to their own phases within a
        #   period instead of falling due together again and again (measured at 10,000
        #   fixes/s under a rule counting 0.9 periods from the last publication: a 400 ms
        #   cycle of ~500, 5, 105 and ~450 publications per 100 ms);
        # - a rover whose live metrics left late (a stall, the backlog behind it) is due again
        #   at its next period's first fix: counted from the late release instead, a 5 Hz
        #   rover's next due fix fell after the floor, which then sent a fix ~180 ms old
        #   (measured at 5,000 fixes/s, 2026-12-13).
        # `_due_gap` lies between two fixes of a 10 Hz rover: a rover whose fixes lie right at
        # the start of its periods, a few ms early or late, would otherwise wait a whole fix
        # longer now and then, past `_max_gap`, and the floor would publish a fix 80 ms old
        # (simulated with 2 ms of jitter: 12 % of phases, up to a quarter of their intervals).
        # The fix must also be released `_min_gap` after the one the last live metrics carried
        # (evaluator time), so a replay faster than real time gets them at most 1 / `_min_gap`
        # a second
        period = 1.0 / cfg.live_hz
        self._period_ns = round(period * 1e9)
        self._max_gap = min(1.2 * period, 0.48)
        self._min_gap = min(0.5 * period, self._max_gap)
        self._min_gap_ns = round(self._min_gap * 1e9)
        self._due_gap_ns = round(min(0.9 * period, self._max_gap) * 1e9)
        #: rovers whose live metrics are due, in the order they fell due (`publish_due`)
        self._due: deque[RoverLive] = deque()
        #: when `gc_tick` next freezes, and next runs a full collection (monotonic s)
        self._next_freeze = -math.inf
        self._next_full_gc = math.inf
        #: rovers with fixes held in their reorder buffer or controls waiting (the step
        #: looks at these, not at every rover)
        self._held: dict[str, RoverLive] = {}
        #: (time of a live publication, its rover) in publication order: the front holds the
        #: rovers quiet the longest, so the 2 Hz floor needs no scan over every rover
        self._by_pub: deque[tuple[float, RoverLive]] = deque()
        self._backfill = BackfillManager(self, cfg.backfill)
        if cfg.rovers and "/" in cfg.rovers:
            self.fix_key = cfg.rovers
            self.control_key = keys.control_all(self.name)
        else:
            chunk = cfg.rovers or "*"
            self.fix_key = f"{keys.trial_root(self.name)}/rover/{chunk}/fix"
            self.control_key = f"{keys.trial_root(self.name)}/control/{chunk}"
        from evaluator.paths import path_model

        self._frame = self.trial.frame()
        self._models = {s.id: path_model(s.path) for s in self.trial.rovers if s.path is not None}
        for spec in self.trial.rovers:
            self._rover(spec.id, create_only_if_mine=True)

    # ------------------------------------------------------------------ helpers
    def _mine(self, rover_id: str) -> bool:
        import zenoh

        try:
            return bool(zenoh.KeyExpr(self.fix_key).intersects(keys.rover_fix(self.name, rover_id)))
        except Exception:
            return False

    def _rover(self, rover_id: str, create_only_if_mine: bool = False) -> RoverLive | None:
        r = self.rovers.get(rover_id)
        if r is not None:
            return r
        if create_only_if_mine and not self._mine(rover_id):
            return None
        spec = self.trial.rover(rover_id)
        if spec is None:
            # ids come from the network: each costs tens of KB of state, so only so many
            if self._unknown_n >= self.cfg.max_unknown_rovers:
                return None
            self._unknown_n += 1
        evaluate = spec is not None or self.cfg.evaluate_unknown
        r = RoverLive(rover_id, spec, self.trial, evaluate, self.cfg.reorder_s, self._locate)
        r.pub_phase_ns = int(_phase_of(rover_id) * self._period_ns)
        self._backfill.adopt(r.backfill)
        self.rovers[rover_id] = r
        self._by_pub.append((r.last_pub, r))
        if spec is None:
            self._unknown_log.hit(
                "unknown_rover", logging.WARNING, "rover %r is not in trial %s: %s (%d of %d)",
                rover_id, self.trial.source,
                "evaluated against no path" if evaluate else "listed only",
                self._unknown_n, self.cfg.max_unknown_rovers,
            )  # fmt: skip
        return r

    def _capped(self, key: str, rover_id: str) -> None:
        self._reject(
            "unknown_rover_cap",
            f"{key}: rover {rover_id!r} is not in the trial and {self._unknown_n} such rovers "
            "are tracked already (--max-unknown-rovers)",
        )

    def _reject(self, reason: str, detail: str) -> None:
        self.rejects[reason] += 1
        # one line per reason per 5 s (a flood costs counting, not logging)
        self._reject_log.hit(
            reason, logging.WARNING, "rejected (%s, %d so far): %s", reason,
            self.rejects[reason], detail,
        )  # fmt: skip

    def _failed(self, where: str, rover: str, run: int | None, e: BaseException) -> None:
        """One rover's (or run's) computation raised: counted by where, logged with the
        rover and run (rate-limited, with the traceback), and the others go on."""
        self.errors[where] += 1
        self._error_log.hit(
            f"{where}:{type(e).__name__}", logging.ERROR,
            "%s failed for rover %s run %s: %s: %s", where, rover,
            "-" if run is None else run, type(e).__name__, e, exc_info=e,
        )  # fmt: skip

    def _pub(self, key: str, reliable: bool = False) -> Any:
        p = self._pubs.get(key)
        if p is None:
            p = (
                publisher_fix(self.session, key)
                if reliable
                else publisher_lossy(self.session, key, express=False)
            )
            self._pubs[key] = p
        return p

    # ------------------------------------------------------------------ inputs
    def on_fix_sample(self, key: str, payload: bytes, now: float) -> None:
        """Decode and route one sample from a rover's fix key."""
        if len(payload) > self.cfg.max_payload_bytes:
            self._reject_large(key, len(payload))
            return
        key_rover = self._key_ids.get(key)
        if key_rover is None:
            parts = key.split("/")
            key_rover = parts[3] if len(parts) > 4 else ""
            if not ID_RE.match(key_rover):
                # ids that cannot name a key of ours (the live/final keys are built from them)
                self._reject("bad_rover_id", f"{key}: rover id {key_rover!r} is not a valid id")
                return
            if len(self._key_ids) < 100_000:  # bounded: keys come from the network
                self._key_ids[key] = key_rover
        row = _fast_fix_row(payload)
        if row is not None and row[0] == key_rover:
            r = self._rover(key_rover)
            if r is None:
                self._capped(key, key_rover)
                return
            self.fixes_total += 1
            self._rate_n += 1
            self._last_tpub_ns = row[1][12]
            self._arrive(r, row[1], now)
            return
        try:
            msg: schema.Message = schema.decode(payload)
        except SchemaError as e:
            self._reject(e.reason, f"{key}: {e}")
            return
        fixes: list[schema.Fix]
        if isinstance(msg, schema.Fix):
            fixes = [msg]
        elif isinstance(msg, schema.FixBatch):
            fixes = []
            for i, item in enumerate(msg.fixes):
                try:
                    fixes.append(schema.from_dict(item, schema.Fix))
                except SchemaError as e:
                    self._reject(f"batch_{e.reason}", f"{key}: item {i}: {e}")
        else:
            self._reject("wrong_type", f"{key}: got a {msg.TYPE!r} message, expected 'fix'")
            return
        for f in fixes:
            if f.rover != key_rover:
                self._reject(
                    "rover_mismatch", f"{key}: fix of rover {f.rover!r} on the key of {key_rover!r}"
                )
                continue
            if not (f.t_gnss_ns < _I64_END and f.t_pub_ns < _I64_END and f.seq < _I64_END):
                self._reject(
                    "out_of_range",
                    f"{key}: t_gnss_ns {f.t_gnss_ns}, t_pub_ns {f.t_pub_ns} or seq {f.seq} "
                    "does not fit int64 (expected nanoseconds since 1970, a counter)",
                )
                continue
            r = self._rover(f.rover)
            if r is None:
                self._capped(key, f.rover)
                return
            self.fixes_total += 1
            self._rate_n += 1
            self._last_tpub_ns = f.t_pub_ns
            self._arrive(r, fix_row(f), now)

    def _arrive(self, r: RoverLive, row: tuple[Any, ...], now: float) -> None:
        """A validated fix row for rover r: into its reorder buffer or released; the rover
        is watched by the step while fixes wait, and queued when its live metrics fall due.
        A GNSS time far from the evaluator's clock (ahead) or from the rover's newest released
        fix (behind) is rejected: kept, it would make every later real fix `late` (ahead) or
        stretch a run over years (behind)."""
        t = row[0]
        if t > time.time_ns() + self._ahead_ns:
            self._reject_time(r, "time_future", row, "ahead of this evaluator's clock")
            return
        if t < r.last_t - self._behind_ns:
            self._reject_time(r, "time_past", row, "behind the rover's newest fix")
            return
        r.arrive(row, now)
        if r.heap:
            self._held[r.id] = r
        self._queue_if_fresh(r)

    def _reject_time(self, r: RoverLive, reason: str, row: tuple[Any, ...], what: str) -> None:
        r.counts[reason] += 1
        bound = self.cfg.max_ahead_s if reason == "time_future" else self.cfg.max_behind_s
        self._reject(
            reason,
            f"rover {r.id}: fix seq {row[11]} at GNSS time {row[0]} ns is more than {bound:g} s "
            f"{what} (newest released {r.last_t if r.last_t >= 0 else '-'} ns): left out",
        )

    def _reject_large(self, key: str, n: int) -> None:
        self._reject(
            "payload_too_large",
            f"{key}: payload of {n} bytes, expected at most {self.cfg.max_payload_bytes} "
            "(--max-payload-bytes): not decoded",
        )

    def _queue_if_fresh(self, r: RoverLive) -> None:
        """Queue r's live metrics if its newest released fix lies in a later live period of
        its own than the newest fix they last carried, and `_min_gap` or more after it, or
        in any case `_due_gap` after it, all in the fixes' GNSS time; and released `_min_gap`
        or more after that fix was (in the evaluator's time: a replay faster than real time
        publishes at most twice as often)."""
        t, t_pub = r.last_t, r.pub_fix_gnss_ns  # (GNSS ns of the latest released fix)
        gap = t - t_pub
        p, ph = self._period_ns, r.pub_phase_ns
        if (
            not r.queued
            and (
                gap >= self._due_gap_ns
                or (gap >= self._min_gap_ns and (t - ph) // p > (t_pub - ph) // p)
            )
            and r.fresh_mono - r.pub_fix_mono >= self._min_gap
        ):
            r.queued = True
            r.due_mono = r.fresh_mono
            self._due.append(r)

    def on_control_sample(self, key: str, payload: bytes, now: float) -> None:
        """A run control request (rate-limited: a flood costs a counter per control)."""
        if len(payload) > self.cfg.max_payload_bytes:
            self._reject("control_payload_too_large", f"{key}: payload of {len(payload)} bytes")
            return
        if not self._controls.take(now):
            self._reject("control_rate", f"{key}: more than {self.cfg.control_rate_hz:g}/s")
            return
        try:
            c = schema.decode(payload, schema.Control)
        except SchemaError as e:
            self._reject(f"control_{e.reason}", f"{key}: {e}")
            return
        if not key.endswith("/" + c.rover) or not ID_RE.match(c.rover):
            self._reject("control_rover_mismatch", f"{key}: control for rover {c.rover!r}")
            return
        if c.rover not in self.rovers and not self._mine(c.rover):
            return  # another evaluator's rover (see --rovers)
        r = self._rover(c.rover)
        if r is None:
            self._capped(key, c.rover)
            return
        ident = (c.action, c.t_pub_ns, c.sender)
        if ident in r.control_ids:
            # the same request again (`navtest run` repeats itself so every subscriber,
            # the recorder too, surely gets it): once is enough
            r.counts["control_repeats"] += 1
            return
        if r.control_bucket is None:
            r.control_bucket = TokenBucket(
                max(2.0, self.cfg.control_rate_hz / 10), max(10.0, self.cfg.control_burst / 10)
            )
        if not r.control_bucket.take(now):
            r.counts["controls_rate_limited"] += 1
            self._reject("control_rate", f"{key}: too many controls for rover {c.rover!r}")
            return
        r.control_ids.add(ident)
        r.control_order.append(ident)
        if len(r.control_order) > _CONTROL_IDS:  # (bounded: idents come from the network)
            r.control_ids.discard(r.control_order.popleft())
        self._control_log.hit(
            f"control:{c.rover}", logging.INFO, "control %s for %s from %r", c.action, c.rover,
            c.sender or "?",
        )  # fmt: skip
        r.controls.append((c.action, c.t_pub_ns, now, c.sender))
        self._held[r.id] = r

    # ------------------------------------------------------------------ periodic
    def step(self, now: float, limit: int | None = None) -> None:
        """Release held fixes, apply due controls, publish what is due (at most `limit`
        rovers' live metrics; see `publish_due`)."""
        self._backfill.tick(now)  # backfill replies and requests, revised finals
        for r in list(self._held.values()):
            if r.heap:
                r.release(now, self.cfg.reorder_s)
            while r.controls:
                action, t_c, arrived, _sender = r.controls[0]
                if not r.control_ready(t_c, arrived, now, self.cfg.grace_s):
                    break
                r.controls.popleft()
                for sl in r.apply_control(action, t_c):
                    self._finalize(r, sl)
            if not r.heap and not r.controls:
                del self._held[r.id]
            self._queue_if_fresh(r)  # released from the reorder buffer just now
        # rovers quiet for `max_gap` (>= 2 Hz whatever their fixes do)
        q = self._by_pub
        while q and now - q[0][0] >= self._max_gap:
            t_pub, r = q.popleft()
            if r.last_pub == t_pub and not r.queued:  # else published since, or already due
                r.queued = True
                r.due_mono = now
                self._due.append(r)
        self.publish_due(now, limit)

    def publish_due(self, now: float, limit: int | None = None) -> int:
        """Feed the new fixes of the rovers whose live metrics are due and publish them, in
        the order they fell due (at most `limit` rovers; the rest stay queued; when more are
        due than that, those due for under `_FRESH_S` go first, up to half of the limit).
        The main loop calls this after every batch of samples (or within `_PUBLISH_WAIT_S`),
        so live metrics leave within milliseconds of the fix that made them due; fixes of
        rovers not due wait in their `released` list (feeding costs per call, not per fix).
        Returns the rovers published."""
        q = self._due
        if not q:
            return 0
        k = len(q) if limit is None else min(limit, len(q))
        fresh: list[RoverLive] = []
        if k < len(q):
            # a backlog (after a stall): the live metrics that fell due in the last
            # `_FRESH_S` go first, while they can still be on time, newest first; at least
            # half of every slice goes to the oldest, so under overload all still drain
            while len(fresh) < k // 2 and now - q[-1].due_mono < _FRESH_S:
                fresh.append(q.pop())
        due = fresh + [q.popleft() for _ in range(k - len(fresh))]
        batch: list[tuple[RoverLive, list[tuple[Any, ...]]]] = []
        rows_all: list[tuple[Any, ...]] = []
        for r in due:
            r.queued = False
            rows = r.take(r.controls[0][1] if r.controls else None)
            if rows:
                rows_all += rows
                batch.append((r, rows))
        if batch:
            # one ENU conversion for every due rover's new fixes (pyproj costs per call), and
            # one path match per path kind (evaluator.paths.match_many), on columns built
            # once for every due rover; each rover gets its slice of them
            fx_all, tp_all = rows_to_fixes(rows_all)
            e_all, n_all, _u = self._frame.to_enu(fx_all.lat_deg, fx_all.lon_deg, fx_all.h_m)
            e_all, n_all = np.asarray(e_all), np.asarray(n_all)
            matches = match_many(
                [self._models.get(r.id) for r, _rows in batch],
                e_all,
                n_all,
                [len(rows) for _r, rows in batch],
            )
            pos = 0
            for (r, rows), mt in zip(batch, matches, strict=True):
                part = slice(pos, pos + len(rows))
                pos = part.stop
                loc = Located(e_all[part], n_all[part], mt)
                try:
                    slices = r.feed_located(fx_all.take(part), tp_all[part], loc)
                except Exception as e:  # one rover's failure must not cost the others theirs
                    self._failed("live", r.id, None if r.tracker is None else r.tracker.run_no, e)
                    continue
                for sl in slices:
                    self._finalize(r, sl)
        # payloads first, then every put back to back: a put that finds Zenoh's transmit
        # thread idle wakes it (a syscall of tens of microseconds on the development VM),
        # the ones right behind it usually do not
        out: list[tuple[str, bytes]] = []
        for r in due:
            try:
                self._publish_live(r, now, out)
            except Exception as e:
                self._failed("live", r.id, None if r.tracker is None else r.tracker.run_no, e)
        for key, payload in out:
            self._put_live(key, payload)
        return k

    def _publish_live(
        self, r: RoverLive, now: float, out: list[tuple[str, bytes]] | None = None
    ) -> None:
        """Build (and cache) a rover's LiveMetrics and publish it, or append (key, payload)
        to `out` for the caller to publish."""
        r.last_pub = now
        self._by_pub.append((now, r))
        r.dirty = False
        if r.fresh:  # (the floor's live metrics of a quiet rover leave its due rule alone)
            r.pub_fix_gnss_ns = r.last_t
            r.pub_fix_mono = r.fresh_mono
        r.fresh = False
        tr = r.tracker
        metrics: dict[str, Any] = {}
        if tr is not None and tr.state == "running":
            state = "running"
            try:
                metrics = tr.snapshot() or {}
            except NavtestError as e:
                metrics = {"error": str(e)}
            except Exception as e:  # this rover's bug: its live metrics say so, others go on
                self._failed("live", r.id, tr.run_no, e)
                metrics = {"error": f"{type(e).__name__}: {e}"}
        elif tr is not None and tr.last_final is not None:
            state = "finished"
            metrics = tr.last_final
        else:
            state = "idle"
        run = tr.run_no if tr is not None else 0
        rseq: list[int] | None = None
        rerr: list[float] | None = None
        east, north, err = r.last_enu
        if self.cfg.recent_errors and r.recent_err:
            rseq, rerr = r.recent_seq, r.recent_err
            r.recent_seq, r.recent_err = [], []
        elif r.recent_err:
            r.recent_seq, r.recent_err = [], []
        # schema.LiveMetrics' own map, as its `to_dict` builds it (same keys, same order: a
        # test checks), without building the dataclass first; numpy scalars are converted
        # by the packer on the way
        d: dict[str, Any] = {
            "type": _LIVE_TYPE,
            "v": _LIVE_VERSION,
            "rover": r.id,
            "run": run,
            "state": state,
            "t_pub_ns": time.time_ns(),
            "metrics": metrics,
            "last_fix_t_ns": None if r.last_row is None else int(r.last_row[0]),
            "last_seq": None if r.last_row is None else int(r.last_row[11]),
            "east_m": east,
            "north_m": north,
            "error_m": err,
            "recent_seq": rseq,
            "recent_error_m": rerr,
        }
        payload = self._packb(d)
        key = self._live_keys.get(r.id)
        if key is None:  # built (and validated) once per rover, not per message
            key = self._live_keys[r.id] = keys.eval_live(self.name, r.id)
        self._cache[key] = payload
        if out is not None:
            out.append((key, payload))
        else:
            self._put_live(key, payload)

    def _put_live(self, key: str, payload: bytes) -> None:
        try:
            self._pub(key).put(payload)
        except Exception as e:  # a closing session must not kill the loop
            log.debug("live publish failed: %s", e)

    def _locate(self, rover_id: str, fx: FixArray) -> tuple[Any, Any, Any]:
        """ENU (m) of fixes and their signed error against the rover's path (None: no path)."""
        e, n, _u = self._frame.to_enu(fx.lat_deg, fx.lon_deg, fx.h_m)
        model = self._models.get(rover_id)
        err = None if model is None else model.match(np.asarray(e), np.asarray(n)).error_m
        return e, n, err

    def _finalize(self, r: RoverLive, sl: RunSlice, revision: int = 0) -> None:
        """Evaluate a finished run and publish its final (`revision` > 0: again, recomputed
        with late fixes; evaluator.backfill), cache it, write its files. A failure other
        than ours (a bug, bad numbers) costs this run's final only: counted (`errors.final`)
        and logged with the rover and run."""
        try:
            self._finalize_run(r, sl, revision)
        except Exception as e:
            self._failed("final", r.id, sl.run, e)

    def _finalize_run(self, r: RoverLive, sl: RunSlice, revision: int) -> None:
        tr = r.tracker
        if len(sl.fixes) == 0:
            log.info("%s run %d ended (%s) with no fixes: no report", r.id, sl.run, sl.ended_by)
            return
        try:
            item = run_item(sl, r.spec, self.trial)
        except NavtestError as e:
            log.warning("%s run %d: cannot evaluate: %s", r.id, sl.run, e)
            return
        # arrival counters of the rover since the evaluator started (live only), and which
        # revision of the run's final this is
        item["live"] = {k: int(r.counts.get(k, 0)) for k in ARRIVAL_COUNTERS}
        item["live"]["revision"] = revision
        item = _jsonable(item)
        # a revision of an older run does not replace the latest run's final
        latest = revision == 0 or (
            tr is not None and tr.last_final is not None and tr.last_final.get("run") == sl.run
        )
        if tr is not None and latest:
            tr.last_final = item
        fr = schema.FinalReport(
            rover=r.id, run=sl.run, t_pub_ns=time.time_ns(), report=item, revision=revision
        )
        payload = fr.encode()
        self._cache[keys.eval_final_run(self.name, r.id, sl.run)] = payload
        if latest:
            self._cache[keys.eval_final(self.name, r.id)] = payload
        try:
            self._pub(keys.eval_final(self.name, r.id), reliable=True).put(payload)
        except Exception as e:
            log.warning("final publish failed: %s", e)
        if not revision:
            log.info(
                "%s run %d finished (%s -> %s): %d fixes",
                r.id,
                sl.run,
                sl.started_by,
                sl.ended_by,
                len(sl.fixes),
            )
        if self._reports is not None:
            self._reports.submit(r.spec, item, sl.fixes)
        if self.on_final is not None:
            self.on_final(item)
        self._backfill.finalized(r, sl, revision)
        r.dirty = True

    def _publish_status(self) -> None:
        now = time.monotonic()
        dt = now - self._rate_t
        if dt > 0:
            self.fixes_per_s = self._rate_n / dt
        self._rate_n = 0
        self._rate_t = now
        st = schema.EvaluatorStatus(
            evaluator=self.cfg.evaluator_id,
            t_pub_ns=time.time_ns(),
            rovers=sorted(self.rovers),
            unknown_rovers=sorted(k for k, r in self.rovers.items() if r.spec is None),
            rejects=dict(self.rejects),
            fixes_total=self.fixes_total,
            fixes_per_s=round(self.fixes_per_s, 1),
            backfill=self._backfill.status(),
            errors=dict(self.errors),
            loop={
                "passes": self._passes,
                "pass_max_ms": round(self._pass_max_s * 1e3, 2),
                "input_lag_max_ms": round(self._lag_max_ns / 1e6, 2),
                "due_max": self._due_max,
            },
        )
        self._passes = self._due_max = self._lag_max_ns = 0
        self._pass_max_s = 0.0
        payload = st.encode()
        key = keys.evaluator_status(self.name, self.cfg.evaluator_id)
        self._cache[key] = payload
        try:
            self._pub(key).put(payload)
        except Exception as e:
            log.debug("status publish failed: %s", e)

    # ------------------------------------------------------------------ queries
    def _on_query(self, q: Any) -> None:
        import zenoh

        try:
            qk = zenoh.KeyExpr(str(q.key_expr))
            for k, payload in list(self._cache.items()):
                if qk.intersects(k):
                    q.reply(k, payload, encoding=zenoh.Encoding("application/msgpack"))
        except Exception as e:  # never let a query kill the Zenoh thread
            log.warning("query %s failed: %s", q.key_expr, e)

    # ------------------------------------------------------------------ main
    def stop(self) -> None:
        """Ask the main loop to finish (open runs end and are reported)."""
        self._stop.set()

    def run(self) -> int:
        """Run until stop(); returns an exit code."""
        import zenoh

        if self._reports is not None:
            self._reports.start()
        self.session = open_session(self.cfg.zenoh)
        try:
            sub = self.session.declare_subscriber(self.fix_key, zenoh.handlers.FifoChannel(1 << 16))
            csub = self.session.declare_subscriber(
                self.control_key, zenoh.handlers.FifoChannel(1024)
            )
            qbl = self.session.declare_queryable(keys.eval_all(self.name), self._on_query)
            qst = self.session.declare_queryable(
                keys.evaluator_status(self.name, self.cfg.evaluator_id), self._on_query
            )
            log.info(
                "evaluator %s: trial %s, fixes on %s, controls on %s, queryable %s, runs %s",
                self.cfg.evaluator_id,
                self.name,
                self.fix_key,
                self.control_key,
                keys.eval_all(self.name),
                self.trial.runs.mode,
            )
            self.ready.set()
            # everything imported and built so far lives as long as the service: out of the
            # collector's sight, so its full passes (a pause of every rover's live metrics)
            # walk only the evaluation state
            gc.collect()
            gc.freeze()
            self._loop(sub, csub)
            self._shutdown()
            for x in (sub, csub, qbl, qst):
                with contextlib.suppress(Exception):
                    x.undeclare()
        finally:
            gc.unfreeze()  # what the loop froze is the collector's again (tests run in-process)
            with contextlib.suppress(Exception):
                self.session.close()
            if self._reports is not None:
                self._reports.close()
        return 0

    def gc_tick(self, now: float) -> None:
        """The main loop's collector policy, once a second (`now`: monotonic s).

        The evaluation state grows with every fix, and the collector's older generations walk
        all of it: at 1,000 rovers passes took up to 24 ms (middle generation) and 88 ms
        (oldest), each a stall of every rover's live metrics. So what survived a second is
        moved out of its sight (`gc.freeze`, O(1)); young objects are still collected as
        usual, and a full collection over everything runs every `_FULL_GC_S` (~70 ms at 1,000
        rovers: a safety net, as reference cycles in the state were never seen, and the
        report figures, which make them, are drawn in a child process)."""
        if now < self._next_freeze:
            return
        if self._next_full_gc == math.inf:  # the first call
            self._next_full_gc = now + _FULL_GC_S
        if now >= self._next_full_gc:
            gc.unfreeze()
            gc.collect()
            self._next_full_gc = now + _FULL_GC_S
        gc.freeze()
        self._next_freeze = now + _FREEZE_S

    def _loop(self, sub: Any, csub: Any) -> None:
        next_status = time.monotonic()
        next_step = 0.0
        self._next_freeze = next_status + _FREEZE_S
        self._next_full_gc = next_status + _FULL_GC_S
        while not self._stop.is_set():
            now = t_pass = time.monotonic()
            self.gc_tick(now)
            n = 0
            # a pass takes what has arrived (at most `_PASS_SAMPLES`), then publishes the live
            # metrics that fell due in it, at most `_PUBLISH_SLICE` before reading again
            while n < _PASS_SAMPLES:
                s = sub.try_recv()
                if s is None:
                    break
                try:
                    self.on_fix_sample(str(s.key_expr), s.payload.to_bytes(), now)
                except Exception as e:  # a bug on one sample must not stop the service
                    self._reject("internal_error", f"{s.key_expr}: {type(e).__name__}: {e}")
                n += 1
            if n:
                lag_ns = time.time_ns() - self._last_tpub_ns
                if lag_ns > self._lag_max_ns:
                    self._lag_max_ns = lag_ns
            while True:
                c = csub.try_recv()
                if c is None:
                    break
                try:
                    self.on_control_sample(str(c.key_expr), c.payload.to_bytes(), now)
                except Exception as e:
                    self._reject("internal_error", f"{c.key_expr}: {type(e).__name__}: {e}")
            now = time.monotonic()
            # a step every 10 ms: reorder-buffer releases, controls, backfill, and the live
            # metrics of rovers quiet for `_max_gap`
            backlog = False  # live metrics left due by a full slice: no sleep this pass
            if now >= next_step:
                try:
                    self.step(now, limit=_PUBLISH_SLICE)
                except Exception as e:
                    self._reject("internal_error", f"step: {type(e).__name__}: {e}")
                next_step = now + 0.01
            due = self._due
            if len(due) > self._due_max:
                self._due_max = len(due)
            if due and (len(due) >= _PUBLISH_BATCH or now - due[0].due_mono >= _PUBLISH_WAIT_S):
                # live metrics that fell due leave within `_PUBLISH_WAIT_S`, not at the next
                # step; a backlog (after a stall) goes out in slices with reception in between
                try:
                    backlog = self.publish_due(now, limit=_PUBLISH_SLICE) == _PUBLISH_SLICE
                except Exception as e:
                    self._reject("internal_error", f"live: {type(e).__name__}: {e}")
            self._passes += 1
            dt = time.monotonic() - t_pass
            if dt > self._pass_max_s:
                self._pass_max_s = dt
            if now >= next_status:
                self._publish_status()
                next_status = now + self.cfg.status_period_s
            if backlog and self._due:
                continue  # (a backlog drains without pauses, whatever the fixes do)
            if n == 0:
                time.sleep(0.002)
            elif n < 64:
                # a trickle: let ~1 ms of fixes gather so each pass takes them in a batch
                # (polling one sample at a time costs more CPU than the fixes themselves)
                time.sleep(0.001)

    def _shutdown_rover(self, r: RoverLive, now: float) -> None:
        """End of service for one rover: held fixes and controls applied, its open run
        finished and reported, its last live metrics published."""
        r.release(now, 0.0)
        while r.controls:
            action, t_c, _arr, _s = r.controls.popleft()
            for sl in r.apply_control(action, t_c):
                self._finalize(r, sl)
        for sl in r.flush():
            self._finalize(r, sl)
        if r.tracker is not None:
            for sl in r.tracker.finish():
                self._finalize(r, sl)
        self._publish_live(r, time.monotonic())

    def _shutdown(self) -> None:
        # backfill replies that came in and revisions still settling go out first
        try:
            self._backfill.tick(time.monotonic(), force=True)
        except Exception as e:
            self._failed("shutdown", "*", None, e)
        now = time.monotonic() + 1e6  # everything held is released, every control applied
        for r in self.rovers.values():
            # each rover on its own: one's failure must not cost the others their finals
            try:
                self._shutdown_rover(r, now)
            except Exception as e:
                self._failed("shutdown", r.id, None if r.tracker is None else r.tracker.run_no, e)
        try:
            self._backfill.tick(time.monotonic(), force=True)  # late fixes the release let go
        except Exception as e:
            self._failed("shutdown", "*", None, e)
        self._publish_status()
        time.sleep(0.2)  # let the last finals leave before the session closes


def _phase_of(rover_id: str) -> float:
    """Where in the live period a rover's live metrics fall due, as a fraction in [0, 1):
    from its id (CRC-32), so it is the same in every run and rovers spread evenly."""
    return zlib.crc32(rover_id.encode()) / 2.0**32


def _np_default(x: Any) -> Any:
    """msgpack fallback for numpy values in metrics (non-finite floats become nil)."""
    if isinstance(x, np.ndarray):
        return _jsonable(x)
    if isinstance(x, np.generic):
        v = x.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    raise TypeError(f"cannot pack {type(x).__name__}")


def _jsonable(x: Any) -> Any:
    """Plain JSON/msgpack types (numpy scalars/arrays converted, NaN/inf -> None)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [_jsonable(v) for v in x.tolist()]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
