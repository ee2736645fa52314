"""Runs of a rover, decided the same way live and offline.

A run is a span of a rover's fixes in GNSS time. The live evaluator and the re-evaluation of a
recording feed the same `RunTracker` with the same events in the same order: the rover's fixes
in GNSS-time order (duplicate epochs dropped) and the control messages, each placed at a GNSS
time boundary computed from the rover's own fixes (`control_boundary_ns`). So a recording of
the same fixes and controls gives the same runs, and the engine's batch `evaluate_run` on each
run's fixes gives the same numbers, as the live final reports.

Rules (docs/live.md):
- mode "control": a run starts at a `start` control and ends at a `stop` control;
- mode "auto": the engine's `RunSegmenter` starts a run when the rover leaves the start of its
  path moving and ends it at the path's end (or after one loop of a closed path); controls
  override it (a `stop` ends the run now, a `start` starts one now);
- mode "whole" (and static or unknown rovers in "auto" mode): run 1 starts with the first fix;
  controls stop and start further runs;
- whatever is still open at the end of the data (evaluator shutdown, end of a recording) ends
  there (`ended_by` "end").
A control sent at wall-clock time t_c (its `t_pub_ns`) falls between the rover's fixes by their
publish times: the boundary is the GNSS time of the last fix published at or before t_c plus
the time elapsed since that fix was published, which keeps replays of old recordings and
receivers with historical timestamps working.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from evaluator import live_engine
from evaluator.cloud import spread_fraction
from evaluator.metrics import Located as Located  # (the live service takes it from here)
from evaluator.metrics import RunAccumulator
from evaluator.paths import Match
from evaluator.runs import RunSegmenter
from navtest.errors import NavtestError
from navtest.fixes import COLUMN_NAMES, COLUMNS, FixArray
from navtest.recording import ControlRecord, Recording
from navtest.trial import RoverSpec, Trial

log = logging.getLogger("navtest.evaluator")
I64 = npt.NDArray[np.int64]
#: fixes kept after release so a late control can still reach back
RECENT_ROWS = 4096
#: an open run's fixes are written in place into chunks of columns, each chunk twice the
#: size of the one before from _CHUNK_MIN rows up to _CHUNK_MAX: a fix is copied once, a run
#: of n fixes is O(log n + n / _CHUNK_MAX) arrays, and at most one chunk is allocated ahead
#: (np.empty: its pages are touched as it fills)
_CHUNK_MIN = 64
_CHUNK_MAX = 2048
#: additions an open run keeps before writing them; its first write after 1 to 32, or runs started
#: together all write in one live period (test_run_fixes_of_runs_fed_in_step_write_at_different_*)
_PENDING_PARTS = 32
_RUNS = itertools.count()


class RunFixes:
    """The fixes of an open run and their publish times, in the order they were added:
    sealed chunks, the open chunk being written in place, and the last few additions as
    they were given (`add` keeps up to `_PENDING_PARTS` of them, then writes them into the
    chunk at once: one concatenation and one slice assignment per column for all of them
    instead of one assignment per addition; the fixes are stored once, and copied twice on
    the way, which measured no slower than concatenating straight into the chunk). The
    arrays given to `add` must not change afterwards (nothing writes through FixArray's
    views)."""

    __slots__ = ("_cols", "_n", "_parts_max", "_pending", "_sealed", "_tp", "n")

    def __init__(self) -> None:
        self._sealed: list[tuple[FixArray, I64]] = []
        self._cols: list[npt.NDArray[Any]] = []
        self._tp: I64 = np.zeros(0, dtype=np.int64)
        self._n = 0  # rows written into the open chunk
        #: additions not written yet: (fixes, publish times)
        self._pending: list[tuple[FixArray, I64]] = []
        #: additions kept before the next write (the first: spread, see `_PENDING_PARTS`)
        self._parts_max = 1 + int(_PENDING_PARTS * spread_fraction(next(_RUNS))) % _PENDING_PARTS
        self.n = 0  # rows in all

    def add(self, fx: FixArray, tp: I64) -> None:
        """Add fixes and their publish times (ns); a large addition is written at once, after
        what waits."""
        k = len(fx)
        if k == 0:
            return
        self.n += k
        if k >= _CHUNK_MIN:
            self._write_pending()
            self._write(fx, tp)
            return
        self._pending.append((fx, tp))
        if len(self._pending) >= self._parts_max:
            self._parts_max = _PENDING_PARTS
            self._write_pending()

    def _write_pending(self) -> None:
        pend = self._pending
        if not pend:
            return
        self._pending = []
        if len(pend) == 1:
            self._write(*pend[0])
            return
        fx = FixArray.concat([p[0] for p in pend])
        self._write(fx, np.concatenate([p[1] for p in pend]))

    def _write(self, fx: FixArray, tp: I64) -> None:
        k = len(fx)
        n = self._n
        cap = self._tp.shape[0]
        if n + k > cap:
            self._seal()
            cap = max(k, min(max(2 * cap, _CHUNK_MIN), _CHUNK_MAX))
            self._cols = [np.empty(cap, dtype=dt) for dt, _fill in COLUMNS.values()]
            self._tp = np.empty(cap, dtype=np.int64)
            n = 0
        e = n + k
        for col, name in zip(self._cols, COLUMN_NAMES, strict=True):
            col[n:e] = getattr(fx, name)
        self._tp[n:e] = tp
        self._n = e

    def _written(self) -> tuple[FixArray, I64]:
        """Views of the open chunk's rows written so far."""
        n = self._n
        return FixArray(*[c[:n] for c in self._cols]), self._tp[:n]

    def _seal(self) -> None:
        if self._n:
            self._sealed.append(self._written())
        self._n = 0

    def parts(self) -> list[tuple[FixArray, I64]]:
        """(fixes, publish times) chunks in order: views, which later `add`s leave as they are
        (they write past them or into a new chunk)."""
        written = [self._written()] if self._n else []
        return [*self._sealed, *written, *self._pending]

    def arrays(self) -> tuple[FixArray, I64]:
        """Every fix and publish time, in the order added (copies)."""
        ps = self.parts()
        if not ps:
            return FixArray.empty(0), np.zeros(0, dtype=np.int64)
        return FixArray.concat([p[0] for p in ps]), np.concatenate([p[1] for p in ps])

    def replace(self, fx: FixArray, tp: I64) -> None:
        """Hold exactly these fixes from now on (one sealed chunk)."""
        self._sealed = [(fx, tp)] if len(fx) else []
        self._cols, self._tp, self._n = [], np.zeros(0, dtype=np.int64), 0
        self._pending = []
        self.n = len(fx)


# ------------------------------------------------------------------------ pure helpers


def dedupe_sorted(fixes: FixArray, t_pub_ns: I64) -> tuple[FixArray, I64, int]:
    """Fixes in GNSS-time order with duplicate epochs (same GNSS time) kept once (the first
    in input order); returns (fixes, their publish times, number dropped)."""
    if len(fixes) == 0:
        return fixes, t_pub_ns, 0
    order = np.argsort(fixes.t_ns, kind="stable")
    t = fixes.t_ns[order]
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = t[1:] != t[:-1]
    idx = order[keep]
    return fixes.take(idx), t_pub_ns[idx], int(len(t) - len(idx))


def forward_gaps(seq: I64) -> I64:
    """Indices i of fixes in GNSS-time order after which seqs are missing (`seq[i + 1] >
    seq[i] + 1`; a seq that goes back is a rover restart, no gap). The offline sequence report
    and the recorder's look at its earlier files both find gaps so."""
    return np.flatnonzero(np.diff(seq) > 1)


def sequence_report(seq: I64, *, max_gaps: int = 100) -> dict[str, Any]:
    """Sequence-number continuity of a run's fixes (in GNSS-time order): first and last seq,
    `missing` = fixes lost in forward gaps, `gaps` = [first missing, last missing] ranges (up
    to `max_gaps`), `resets` = times the sequence went backwards (a rover restart)."""
    s = seq[seq >= 0]
    if len(s) == 0:
        return {"first": None, "last": None, "missing": 0, "gaps": [], "gap_count": 0, "resets": 0}
    d = np.diff(s)
    gi = forward_gaps(s)
    gaps = [[int(s[i] + 1), int(s[i + 1] - 1)] for i in gi[:max_gaps]]
    return {
        "first": int(s[0]),
        "last": int(s[-1]),
        "missing": int((d[gi] - 1).sum()) if len(gi) else 0,
        "gaps": gaps,
        "gap_count": len(gi),
        "resets": int((d <= 0).sum()),
    }


def control_boundary_ns(t_gnss_ns: I64, t_pub_ns: I64, t_control_ns: int) -> int:
    """GNSS time at which a control sent at wall time `t_control_ns` takes effect for a rover
    whose fixes (GNSS-time order) have these GNSS and publish times."""
    if len(t_gnss_ns) == 0:
        return int(t_control_ns)
    before = np.flatnonzero(t_pub_ns <= t_control_ns)
    i = int(before[-1]) if len(before) else int(np.flatnonzero(t_pub_ns > t_control_ns)[0])
    return int(t_gnss_ns[i]) + (int(t_control_ns) - int(t_pub_ns[i]))


def _sub(loc: Located | None, sl: slice) -> Located | None:
    """The part of `loc` for the fixes selected by slice `sl`."""
    if loc is None:
        return None
    mt = loc.match
    sub_mt = None if mt is None else Match(mt.error_m[sl], mt.tangent_deg[sl], mt.s_m[sl])
    return Located(loc.east_m[sl], loc.north_m[sl], sub_mt)


# ------------------------------------------------------------------------ the state machine


@dataclass
class RunSlice:
    """A finished run: its number, fixes (GNSS-time order) and how it started and ended."""

    rover: str
    run: int
    fixes: FixArray
    t_pub_ns: I64
    started_by: str
    ended_by: str
    t_start_ns: int | None = None
    t_end_ns: int | None = None


@dataclass
class _Open:
    run: int
    started_by: str
    t_start_ns: int | None
    fixes: RunFixes = field(default_factory=RunFixes)
    acc: RunAccumulator | None = None
    acc_dirty: bool = False


class RunTracker:
    """Deterministic run segmentation of one rover (see module doc).

    Feed fixes in GNSS-time order with `feed`, controls with `control(action, boundary_ns)`
    after every fix before the boundary was fed; both return the runs they finish. With
    `live=True` the open run also keeps the engine's streaming accumulator for live metrics.
    """

    def __init__(
        self, rover_id: str, spec: RoverSpec | None, trial: Trial, *, live: bool = False
    ) -> None:
        self.rover_id = rover_id
        self.spec = spec
        self.trial = trial
        self.live = live
        mode = trial.runs.mode
        if mode == "auto" and (spec is None or spec.path is None):
            mode = "whole"  # static and unknown rovers: the whole session is one run
        self.mode = mode
        self.segmenter: RunSegmenter | None = None
        #: tracker index (fixes fed so far) of the segmenter's fix index 0
        self._seg_offset = 0
        if mode == "auto" and spec is not None:
            self.segmenter = live_engine.new_segmenter(spec, trial)
        self.open: _Open | None = None
        self.runs_done = 0
        self.fed = 0
        self.idle_fixes = 0
        self.last_t_ns: int | None = None
        self.last_final: dict[str, Any] | None = None
        # fixes fed while idle, as (tracker index of the first, fixes, publish times): an
        # automatic start may point back into them, and so may a late `start` control
        self._idle_parts: deque[tuple[int, FixArray, I64]] = deque()

    # --------------------------------------------------------------------- state
    @property
    def state(self) -> str:
        """idle | running."""
        return "running" if self.open is not None else "idle"

    @property
    def run_no(self) -> int:
        """Number of the open run, else of the last finished one (0 before any)."""
        return self.open.run if self.open is not None else self.runs_done

    # --------------------------------------------------------------------- internals
    def _start(self, by: str, t_ns: int | None) -> None:
        run = self.runs_done + 1
        o = _Open(run=run, started_by=by, t_start_ns=t_ns)
        if self.live:
            o.acc = self._new_acc(run)
        self.open = o

    def _new_acc(self, run: int) -> RunAccumulator | None:
        spec = self.spec if self.spec is not None else RoverSpec(id=self.rover_id)
        try:
            return live_engine.new_accumulator(spec, self.trial, run=run)
        except NavtestError as e:
            # no live metrics for this run (the final report is still computed in batch)
            log.warning("%s run %d: no streaming metrics: %s", self.rover_id, run, e)
            return None

    def _append(self, fx: FixArray, tp: I64, loc: Located | None = None) -> None:
        o = self.open
        assert o is not None
        if len(fx) == 0:
            return
        o.fixes.add(fx, tp)
        if o.acc is not None and not o.acc_dirty:
            if loc is not None:
                o.acc.update(fx, loc.east_m, loc.north_m, loc.match)
            else:
                o.acc.update(fx)

    def _end(self, by: str, t_ns: int | None) -> RunSlice:
        o = self.open
        assert o is not None
        self.open = None
        # an empty run (started and stopped with no fix between) gives no report and uses
        # no number, so runs are numbered 1, 2, ... as an offline split numbers them
        if o.fixes.n > 0:
            self.runs_done = o.run
        fx, tp = o.fixes.arrays()
        # late fixes were appended out of order: the run is evaluated in time order
        if len(fx) > 1 and bool(np.any(np.diff(fx.t_ns) <= 0)):
            fx, tp, _ = dedupe_sorted(fx, tp)
        return RunSlice(self.rover_id, o.run, fx, tp, o.started_by, by, o.t_start_ns, t_ns)

    def _idle(self, g: int, fx: FixArray, tp: I64) -> None:
        """Fixes outside any run, starting at tracker index g."""
        if len(fx) == 0:
            return
        self.idle_fixes += len(fx)
        self._idle_parts.append((g, fx, tp))
        keep_from = self.fed - RECENT_ROWS
        if self.segmenter is not None:
            keep_from = min(keep_from, self._seg_offset + int(self.segmenter.keep_from))
        while (
            self._idle_parts and self._idle_parts[0][0] + len(self._idle_parts[0][1]) <= keep_from
        ):
            self._idle_parts.popleft()

    def _take_idle(self, pred: Any) -> None:
        """Move idle fixes selected by pred(tracker indices, fixes) into the open run."""
        parts = list(self._idle_parts)
        self._idle_parts.clear()
        for g, fx, tp in parts:
            m = pred(np.arange(g, g + len(fx)), fx)
            if m.any():
                self._append(fx.take(m), tp[m])

    # --------------------------------------------------------------------- events
    def feed(self, fx: FixArray, tp: I64, loc: Located | None = None) -> list[RunSlice]:
        """Fixes (GNSS-time order, after every fix fed so far); returns finished runs.

        `loc`: the fixes' ENU (m) and path match when the caller computed them (live: once
        for every rover due), handed to the streaming accumulator so it need not redo them."""
        out: list[RunSlice] = []
        m = len(fx)
        if m == 0:
            return out
        g0 = self.fed
        self.fed += m
        self.last_t_ns = int(fx.t_ns[-1])
        if self.segmenter is not None:
            events = self.segmenter.update(fx)
            cur = g0  # tracker index of the next fix of this chunk to place
            for ev in events:
                gi = self._seg_offset + int(ev.index)
                if ev.kind == "start":
                    if self.open is not None:  # cannot happen with a sane segmenter
                        continue
                    if gi > cur:
                        self._idle(cur, fx.take(slice(cur - g0, gi - g0)), tp[cur - g0 : gi - g0])
                        cur = gi
                    self._start("auto", int(ev.t_ns))
                    self._take_idle(lambda idx, _fx, gi=gi: idx >= gi)
                elif self.open is not None:
                    e = min(gi + 1, g0 + m)
                    if e > cur:
                        sl = slice(cur - g0, e - g0)
                        self._append(fx.take(sl), tp[sl], _sub(loc, sl))
                        cur = e
                    out.append(self._end("auto", int(ev.t_ns)))
            rest = slice(cur - g0, None)
            if self.open is not None:
                self._append(fx.take(rest), tp[rest], _sub(loc, rest))
            else:
                self._idle(cur, fx.take(rest), tp[rest])
            return out
        if self.open is None and self.mode == "whole" and self.runs_done == 0:
            self._start("first_fix", int(fx.t_ns[0]))
        if self.open is not None:
            self._append(fx, tp, loc)
        else:
            self._idle(g0, fx, tp)
        return out

    def control(self, action: str, boundary_ns: int) -> list[RunSlice]:
        """A run control taking effect at GNSS time `boundary_ns`; returns finished runs.
        When fixes at or after the boundary were already fed (a late control), the open run
        is split there (stop) or reaches back into recent idle fixes (start)."""
        out: list[RunSlice] = []
        if action == "stop":
            if self.open is None:
                return out
            o = self.open
            after: tuple[FixArray, I64] | None = None
            if self.last_t_ns is not None and self.last_t_ns >= boundary_ns and o.fixes.n:
                fx, tp = o.fixes.arrays()
                m = fx.t_ns < boundary_ns
                if not m.all():
                    o.fixes.replace(fx.take(m), tp[m])
                    after = (fx.take(~m), tp[~m])
                o.acc_dirty = True
            out.append(self._end("control", boundary_ns))
            if self.mode == "auto" and self.spec is not None:
                # auto segmentation resumes from a fresh state after a stop
                self.segmenter = live_engine.new_segmenter(self.spec, self.trial)
            if after is not None:
                self.fed -= len(after[0])
            self._seg_offset = self.fed
            if after is not None:  # a late stop: what followed it is fed again, as offline
                out += self.feed(*after)
            return out
        if action == "start":
            if self.open is not None:
                return out  # already running: a repeated start changes nothing
            self._start("control", boundary_ns)
            if self.last_t_ns is not None and self.last_t_ns >= boundary_ns:
                self._take_idle(lambda _idx, fx: fx.t_ns >= boundary_ns)
            self._idle_parts.clear()
            # a run started by control ends by control (or at the end of the data)
            self.segmenter = None
            return out
        return out

    def insert_late(self, fx: FixArray, tp: I64) -> bool:
        """A fix older than what was fed (live only): joins the open run when it falls in
        it (the accumulator is rebuilt before the next snapshot). Returns whether it joined."""
        o = self.open
        if o is None or len(fx) == 0:
            return False
        if o.t_start_ns is not None and int(fx.t_ns[0]) < o.t_start_ns:
            return False
        o.fixes.add(fx, tp)
        o.acc_dirty = True
        return True

    def finish(self) -> list[RunSlice]:
        """End of data: the open run ends here."""
        if self.open is None:
            return []
        return [self._end("end", self.last_t_ns)]

    # --------------------------------------------------------------------- live view
    @property
    def live_accumulator(self) -> RunAccumulator | None:
        """The open run's streaming accumulator, when its next `snapshot` reads it as it is
        (the live service flushes those of every due rover together: metrics.flush_many)."""
        o = self.open
        if o is None or o.acc is None or o.acc_dirty:
            return None
        return o.acc

    def snapshot(self) -> dict[str, Any] | None:
        """The open run's metrics so far (engine streaming form), or None when idle."""
        o = self.open
        if o is None or o.acc is None:
            return None
        if o.acc_dirty or o.acc.broken is not None:
            # late fixes or a split, or a batch that failed (metrics.flush_many): rebuild
            # from the run's fixes once (rare; alone, so a failure is this run's only)
            fx, tp = o.fixes.arrays()
            fx, tp, _ = dedupe_sorted(fx, tp)
            o.fixes.replace(fx, tp)
            o.acc = self._new_acc(o.run)
            o.acc_dirty = False
            if o.acc is None:
                return None
            o.acc.update(fx)
        if o.fixes.n == 0:
            return {}
        return dict(o.acc.snapshot())


# ------------------------------------------------------------------------ reports


def run_item(sl: RunSlice, spec: RoverSpec | None, trial: Trial) -> dict[str, Any]:
    """The report item of a finished run: the engine's evaluation plus `sequence`,
    `started_by`, `ended_by` (same function live and offline)."""
    rover = spec if spec is not None else RoverSpec(id=sl.rover)
    item = live_engine.evaluate_run(sl.fixes, rover, trial, run=sl.run)
    item.setdefault("rover", sl.rover)
    item.setdefault("run", sl.run)
    item["sequence"] = sequence_report(sl.fixes.seq)
    item["started_by"] = sl.started_by
    item["ended_by"] = sl.ended_by
    out: dict[str, Any] = round_floats(item)
    return out


#: significant digits of the floats of a final run report
REPORT_DIGITS = 10


def round_floats(x: Any, digits: int = REPORT_DIGITS) -> Any:
    """Floats rounded to `digits` significant digits, recursively (ints, bools, None kept).

    The same computation on the same fixes can differ in the last bit between two processes
    (numpy's vectorised reductions depend on memory alignment); 10 significant digits (well
    below a nanometre for metre-scale figures) make the live and the re-evaluated reports
    identical, number for number."""
    if isinstance(x, float):
        return float(f"{x:.{digits}g}") if math.isfinite(x) else x
    if isinstance(x, np.floating):
        return round_floats(float(x), digits)
    if isinstance(x, dict):
        return {k: round_floats(v, digits) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [round_floats(v, digits) for v in x]
    return x


def is_static_item(spec: RoverSpec | None, item: dict[str, Any]) -> bool:
    """Whether a run item belongs in report["static"]."""
    return (spec is not None and spec.static is not None) or "arrivals" in item


def assemble_report(
    trial: Trial,
    items: list[tuple[RoverSpec | None, dict[str, Any]]],
    inputs: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """A report JSON (schema navtest.report/1, the engine's layout) of run items, ordered by
    rover then run."""
    from evaluator.report import assemble_report as engine_assemble

    def key(it: dict[str, Any]) -> tuple[str, int]:
        return (str(it.get("rover")), int(it.get("run") or 0))

    runs = sorted((it for sp, it in items if not is_static_item(sp, it)), key=key)
    static = sorted((it for sp, it in items if is_static_item(sp, it)), key=key)
    return dict(engine_assemble(trial, runs, static, inputs or []))


def runs_of_rover(
    rover_id: str,
    fixes: FixArray,
    t_pub_ns: I64,
    controls: list[ControlRecord],
    spec: RoverSpec | None,
    trial: Trial,
) -> list[RunSlice]:
    """Every run of one rover from all its fixes and controls (the offline path)."""
    fx, tp, _dups = dedupe_sorted(fixes, t_pub_ns)
    tr = RunTracker(rover_id, spec, trial, live=False)
    out: list[RunSlice] = []
    pos = 0
    seen: set[tuple[str, int, str]] = set()
    unique = []
    for c in controls:  # a repeated request (same action, time, sender) counts once, as live
        if (c.action, c.t_pub_ns, c.sender) not in seen:
            seen.add((c.action, c.t_pub_ns, c.sender))
            unique.append(c)
    for c in sorted(unique, key=lambda c: c.t_pub_ns):
        b = control_boundary_ns(fx.t_ns, tp, c.t_pub_ns)
        cut = int(np.searchsorted(fx.t_ns, b, side="left"))
        cut = max(cut, pos)
        out += tr.feed(fx.take(slice(pos, cut)), tp[pos:cut])
        pos = cut
        out += tr.control(c.action, b)
    out += tr.feed(fx.take(slice(pos, None)), tp[pos:])
    out += tr.finish()
    return out


def evaluate_recording(
    rec: Recording, trial: Trial, *, evaluate_unknown: bool = True
) -> dict[str, Any]:
    """Re-evaluate a recording (or journal): every run of every rover, as the live evaluator
    decided them; returns the report JSON (plus an `input` section about the recording)."""
    items: list[tuple[RoverSpec | None, dict[str, Any]]] = []
    rovers = sorted(set(rec.fixes) | {c.rover for c in rec.controls})
    for rid in rovers:
        spec = trial.rover(rid)
        if spec is None and not evaluate_unknown:
            continue
        fx = rec.fixes.get(rid, FixArray.empty(0))
        tp = rec.fix_t_pub_ns.get(rid, np.zeros(0, dtype=np.int64))
        ctl = [c for c in rec.controls if c.rover == rid]
        for sl in runs_of_rover(rid, fx, tp, ctl, spec, trial):
            if len(sl.fixes) == 0:
                continue
            items.append((spec, run_item(sl, spec, trial)))
    inp = {
        "rover": "*",
        "source": ", ".join(rec.paths),
        "format": "mcap",
        "messages": dict(rec.topics),
        "epochs": sum(len(v) for v in rec.fixes.values()),
        "chunks": rec.chunks,
        "truncated": rec.truncated,
        "errors": dict(rec.errors),
        "error_examples": rec.error_examples[:10],
        "fixes_by_rover": {k: len(v) for k, v in sorted(rec.fixes.items())},
        "controls": len(rec.controls),
        "unknown_rovers": sorted(r for r in rovers if trial.rover(r) is None),
    }
    report = assemble_report(trial, items, [inp])
    return report
