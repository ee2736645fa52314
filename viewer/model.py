"""The viewer's pure state: what it has heard about each rover, base and run, and the batching
of tracks into scene nodes. No viser, no Zenoh: messages in (already decoded and validated by
navtest.schema), plain data out, so the live path and the replay of a recording share it and
tests need no browser.

The viewer computes no metric: errors, run states and reports come from the evaluator's
LiveMetrics / FinalReport. It only converts fix positions to the trial's ENU frame for drawing.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from navtest import schema
from navtest.errors import SchemaError
from navtest.frame import LocalFrame
from navtest.quality import name_of, rank_of
from navtest.trial import Trial
from viewer import geometry

F64 = npt.NDArray[np.float64]

#: consecutive fixes further apart than this in GNSS time are not joined by a track segment
GAP_S = 3.0
#: the marker does not follow a fix dated more than this after its arrival (ns; a day, as
#: the evaluator's bound on GNSS time ahead of its clock)
MAX_AHEAD_NS = 86_400 * 10**9


class _Grow:
    """A growable float64/int64 column (amortised O(1) append)."""

    def __init__(self, dtype: type[np.generic], fill: float | int) -> None:
        self._a = np.full(256, fill, dtype=dtype)
        self._n = 0
        self._fill = fill

    def extend(self, values: npt.ArrayLike) -> None:
        v = np.asarray(values, dtype=self._a.dtype)
        need = self._n + v.shape[0]
        if need > self._a.shape[0]:
            cap = max(need, 2 * self._a.shape[0])
            b = np.full(cap, self._fill, dtype=self._a.dtype)
            b[: self._n] = self._a[: self._n]
            self._a = b
        self._a[self._n : need] = v
        self._n = need

    def drop_first(self, k: int) -> None:
        """Remove the first k values (the backing array shrinks when mostly empty)."""
        k = min(k, self._n)
        if k <= 0:
            return
        rest = self._n - k
        if self._a.shape[0] > 256 and self._a.shape[0] > 4 * rest:
            b = np.full(max(256, 2 * rest), self._fill, dtype=self._a.dtype)
            b[:rest] = self._a[k : self._n]
            self._a = b
        else:
            self._a[:rest] = self._a[k : self._n]
            self._a[rest : self._n] = self._fill
        self._n = rest

    @property
    def view(self) -> npt.NDArray[Any]:
        return self._a[: self._n]

    @property
    def raw(self) -> npt.NDArray[Any]:
        """The whole backing array (writes to [:n] change the column)."""
        return self._a

    def __len__(self) -> int:
        return self._n


class Track:
    """A rover's fixes in arrival order, in ENU metres, with the evaluator's per-fix errors.

    Columns: t_ns (GNSS time, ns), seq, east_m, north_m, up_m, quality (GGA code), speed_mps,
    course_deg (NaN when the receiver gave none), error_m (NaN until the evaluator publishes it).
    """

    def __init__(self) -> None:
        self.t_ns = _Grow(np.int64, 0)
        self.seq = _Grow(np.int64, -1)
        self.east_m = _Grow(np.float64, np.nan)
        self.north_m = _Grow(np.float64, np.nan)
        self.up_m = _Grow(np.float64, np.nan)
        self.quality = _Grow(np.int64, 0)
        self.speed_mps = _Grow(np.float64, np.nan)
        self.course_deg = _Grow(np.float64, np.nan)
        self.error_m = _Grow(np.float64, np.nan)
        #: when each fix arrived (ns, wall clock or recording log time)
        self.rx_ns = _Grow(np.int64, 0)
        self._idx_by_seq: dict[int, int] = {}

    def __len__(self) -> int:
        return len(self.t_ns)

    def append(self, fixes: list[schema.Fix], frame: LocalFrame, rx_ns: int = 0) -> int:
        """Append fixes (a fix whose seq and GNSS time were seen is a duplicate, ignored);
        returns how many were new. A restarted rover counts seq from 0 again: its fixes are
        new (their times differ), and a seq then names the newest fix that had it."""
        t_seen = self.t_ns.raw
        idx = self._idx_by_seq
        new = []
        for f in fixes:
            i = idx.get(f.seq)
            if i is None or t_seen[i] != f.t_gnss_ns:
                new.append(f)
        if not new:
            return 0
        e, n, u = frame.to_enu(
            [f.lat_deg for f in new], [f.lon_deg for f in new], [f.h_m for f in new]
        )
        base = len(self)
        for i, f in enumerate(new):
            self._idx_by_seq[f.seq] = base + i
        self.t_ns.extend([f.t_gnss_ns for f in new])
        self.seq.extend([f.seq for f in new])
        self.east_m.extend(e)
        self.north_m.extend(n)
        self.up_m.extend(u)
        self.quality.extend([f.quality for f in new])
        self.speed_mps.extend([np.nan if f.speed_mps is None else f.speed_mps for f in new])
        self.course_deg.extend([np.nan if f.course_deg is None else f.course_deg for f in new])
        self.error_m.extend(np.full(len(new), np.nan))
        self.rx_ns.extend(np.full(len(new), rx_ns))
        return len(new)

    def columns(self) -> tuple[_Grow, ...]:
        """Every column."""
        return (self.t_ns, self.seq, self.east_m, self.north_m, self.up_m, self.quality,
                self.speed_mps, self.course_deg, self.error_m, self.rx_ns)  # fmt: skip

    def arrived_before(self, rx_cut_ns: int) -> int:
        """How many fixes from the first on (arrival order) arrived before rx_cut_ns."""
        rx = self.rx_ns.view
        if rx.size == 0:
            return 0
        newer = rx >= rx_cut_ns
        return int(np.argmax(newer)) if newer.any() else int(rx.size)

    def drop_first(self, k: int) -> None:
        """Forget the first k fixes (arrival order): indices then count from the next one."""
        if k <= 0:
            return
        for c in self.columns():
            c.drop_first(k)
        self._idx_by_seq = {int(s): i for i, s in enumerate(self.seq.view.tolist())}

    def set_errors(self, seqs: Iterable[int], errors_m: Iterable[float]) -> int:
        """Record the evaluator's signed error of fixes by seq; returns how many matched."""
        raw = self.error_m.raw
        k = 0
        for s, err in zip(seqs, errors_m, strict=False):
            i = self._idx_by_seq.get(int(s))
            if i is not None and math.isfinite(err):
                raw[i] = err
                k += 1
        return k

    def index_of(self, seq: int) -> int | None:
        """Index of the fix with this seq, or None."""
        return self._idx_by_seq.get(seq)

    def display_errors(self, upto: int, hold_s: float = 1.5) -> F64:
        """Errors of fixes [0, upto) for colouring: the evaluator's own value where published;
        between two published values at most hold_s apart (GNSS time), interpolated by index
        (when the evaluator sent only the latest fix's error); after the last one, held for
        hold_s; NaN (drawn as 'unknown') elsewhere, so a silent evaluator never leaves a
        stale colour on new fixes."""
        err = self.error_m.view[:upto].copy()
        known = np.flatnonzero(np.isfinite(err))
        if known.size == 0 or known.size == upto:
            return np.asarray(err, dtype=np.float64)
        t = self.t_ns.view[:upto]
        idx = np.arange(upto)
        nxt_pos = np.searchsorted(known, idx, side="left")  # first known >= i
        prv_pos = nxt_pos - 1
        has_prev = prv_pos >= 0
        has_next = nxt_pos < known.size
        prv = known[np.clip(prv_pos, 0, known.size - 1)]
        nxt = known[np.clip(nxt_pos, 0, known.size - 1)]
        hold_ns = int(hold_s * 1e9)
        fill = np.interp(idx, known, err[known])
        between = has_prev & has_next & (np.abs(t[nxt] - t[prv]) <= hold_ns)
        after = has_prev & ~has_next & (np.abs(t - t[prv]) <= hold_ns)
        out = np.where(between | after, fill, np.nan)
        out[known] = err[known]
        return np.asarray(out, dtype=np.float64)


@dataclass
class RunInfo:
    """What the viewer knows of one run of a rover (bookkeeping, not metrics)."""

    run: int
    first_seq: int | None = None
    last_seq: int | None = None
    report: dict[str, Any] | None = None
    t_final_ns: int | None = None


@dataclass
class RoverView:
    """Everything shown for one rover."""

    id: str
    track: Track = field(default_factory=Track)
    last_fix: schema.Fix | None = None
    last_fix_rx_ns: int | None = None
    status: schema.RoverStatus | None = None
    live: schema.LiveMetrics | None = None
    live_rx_ns: int | None = None
    runs: dict[int, RunInfo] = field(default_factory=dict)
    #: heading of the marker (compass deg): receiver course, else from the last displacement
    heading_deg: float = 0.0
    #: a Start/Stop the user clicked, until the evaluator's state shows it (action, t_ns)
    pending: tuple[str, int] | None = None
    listed: bool = True
    #: link ("source", "zenoh") -> when it last came back (see `note_reconnects`)
    reconnected_ns: dict[str, int] = field(default_factory=dict)

    def run_info(self, run: int) -> RunInfo:
        """The RunInfo of a run number (created on first mention)."""
        ri = self.runs.get(run)
        if ri is None:
            ri = self.runs[run] = RunInfo(run)
        return ri


@dataclass
class BaseView:
    """A base station as its status reports it."""

    id: str
    status: schema.BaseStatus | None = None
    rx_ns: int | None = None
    east_m: float | None = None
    north_m: float | None = None
    #: link ("source", "zenoh") -> when it last came back (see `note_reconnects`)
    reconnected_ns: dict[str, int] = field(default_factory=dict)


def note_reconnects(
    seen: dict[str, int],
    prev: schema.RoverStatus | schema.BaseStatus | None,
    m: schema.RoverStatus | schema.BaseStatus,
) -> None:
    """Record in `seen` (link -> ns since 1970) the publish time of a status whose reconnect
    count went up since the previous one: the status carries counts, not times, so a return
    before the viewer's first status of that process has no time."""
    if prev is None:
        return
    if m.source_reconnects > prev.source_reconnects:
        seen["source"] = m.t_pub_ns
    if m.zenoh_reconnects > prev.zenoh_reconnects:
        seen["zenoh"] = m.t_pub_ns


#: rovers not in the trial the viewer follows at most (ids come from the network: each gets a
#: track and a panel); messages of further ones are counted `rover_cap` and dropped
MAX_UNLISTED_ROVERS = 64


class ViewerModel:
    """State of the whole trial as heard on the wire. `handle()` takes any decoded message;
    the viewer app reads the state at its own pace."""

    def __init__(self, trial: Trial, *, max_unlisted: int = MAX_UNLISTED_ROVERS) -> None:
        self.trial = trial
        self.max_unlisted = max_unlisted
        self._unlisted = 0
        self.frame = trial.frame()
        self.min_rank = trial.min_rank
        self.rovers: dict[str, RoverView] = {r.id: RoverView(r.id) for r in trial.rovers}
        self.bases: dict[str, BaseView] = {}
        self.finals: list[tuple[str, int]] = []
        self.counts: dict[str, int] = {}
        #: evaluator's EvaluatorStatus, if any
        self.evaluator: schema.EvaluatorStatus | None = None

    def follows(self, rid: str) -> bool:
        """Whether messages of this rover are taken: a trial rover, one followed already, or
        a new one while fewer than `max_unlisted` rovers not in the trial are followed."""
        return rid in self.rovers or self._unlisted < self.max_unlisted

    def rover(self, rid: str) -> RoverView:
        """The view of a rover; a rover the trial does not list is added (and marked)."""
        rv = self.rovers.get(rid)
        if rv is None:
            rv = self.rovers[rid] = RoverView(rid, listed=False)
            self._unlisted += 1
        return rv

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def _admit(self, rid: str) -> bool:
        """`follows(rid)`; a refusal is counted `rover_cap`."""
        if self.follows(rid):
            return True
        self._count("rover_cap")
        return False

    def handle(self, msg: schema.Message, rx_ns: int) -> bool:
        """Apply one message received at rx_ns (ns since epoch, wall clock or recording time);
        False when it was not taken: a rover beyond `max_unlisted` (counted `rover_cap`)."""
        rid = getattr(msg, "rover", None)
        if isinstance(rid, str) and not self._admit(rid):
            return False
        if isinstance(msg, schema.Fix):
            self.add_fixes(msg.rover, [msg], rx_ns)
        elif isinstance(msg, schema.FixBatch):
            fixes: list[schema.Fix] = []
            for d in msg.fixes:
                try:
                    fixes.append(schema.from_dict(d, schema.Fix))
                except SchemaError as e:
                    self._count(f"fix_batch_item:{e.reason}")
            self.add_fixes(msg.rover, fixes, rx_ns)
        elif isinstance(msg, schema.LiveMetrics):
            self.on_live(msg)
            self.rover(msg.rover).live_rx_ns = rx_ns
        elif isinstance(msg, schema.FinalReport):
            self.on_final(msg)
        elif isinstance(msg, schema.RoverStatus):
            rv = self.rover(msg.rover)
            note_reconnects(rv.reconnected_ns, rv.status, msg)
            rv.status = msg
        elif isinstance(msg, schema.BaseStatus):
            self.on_base(msg, rx_ns)
        elif isinstance(msg, schema.EvaluatorStatus):
            self.evaluator = msg
        else:
            self._count(f"ignored:{msg.TYPE}")
        return True

    def add_fixes(self, rid: str, fixes: list[schema.Fix], rx_ns: int) -> bool:
        """Append fixes of a rover; the marker follows the newest by GNSS time. False when
        they were not taken: a rover beyond `max_unlisted` (counted `rover_cap`)."""
        if not fixes:
            return True
        if not self._admit(rid):
            return False
        rv = self.rover(rid)
        rv.track.append(fixes, self.frame, rx_ns)
        self._move_marker(rv, fixes, rx_ns)
        return True

    def _move_marker(self, rv: RoverView, fixes: list[schema.Fix], rx_ns: int) -> None:
        """The marker to the newest of these fixes by GNSS time, when it is the newest."""
        if rx_ns > 0:
            # a fix dated far past its arrival (a week-number rollover, a bad first fix) is
            # drawn but not followed: the marker would stay on it for good
            fixes = [f for f in fixes if f.t_gnss_ns <= rx_ns + MAX_AHEAD_NS]
            if not fixes:
                self._count("marker_time_ahead")
                return
        newest = max(fixes, key=lambda f: f.t_gnss_ns)
        prev = rv.last_fix
        if prev is not None and newest.t_gnss_ns < prev.t_gnss_ns:
            return  # a late or backfilled fix: drawn in the track, the marker stays
        rv.last_fix = newest
        rv.last_fix_rx_ns = rx_ns
        if newest.course_deg is not None:
            rv.heading_deg = newest.course_deg
        else:
            # No receiver course: point the marker along the last displacement (drawing only).
            tr = rv.track
            n = len(tr)
            if n >= 2:
                de = tr.east_m.view[n - 1] - tr.east_m.view[n - 2]
                dn = tr.north_m.view[n - 1] - tr.north_m.view[n - 2]
                if de * de + dn * dn > 0.01**2:
                    rv.heading_deg = math.degrees(math.atan2(de, dn)) % 360.0

    def on_live(self, m: schema.LiveMetrics) -> None:
        """Live metrics: the run state, per-fix errors, and run bookkeeping."""
        rv = self.rover(m.rover)
        rv.live = m
        if m.recent_seq is not None and m.recent_error_m is not None:
            rv.track.set_errors(m.recent_seq, m.recent_error_m)
        if m.last_seq is not None and m.error_m is not None:
            rv.track.set_errors([m.last_seq], [m.error_m])
        if m.state in ("running", "finished") and m.run > 0:
            ri = rv.run_info(m.run)
            if m.last_seq is not None:
                if ri.first_seq is None and m.state == "running":
                    ri.first_seq = m.last_seq
                ri.last_seq = m.last_seq
        if rv.pending is not None:
            action, _t = rv.pending
            if (action == "start" and m.state == "running") or (
                action == "stop" and m.state != "running"
            ):
                rv.pending = None

    def on_final(self, m: schema.FinalReport) -> None:
        """A finished run's report (listed, can be shown again)."""
        rv = self.rover(m.rover)
        ri = rv.run_info(m.run)
        new = ri.report is None
        ri.report = m.report
        ri.t_final_ns = m.t_pub_ns
        if new:
            self.finals.append((m.rover, m.run))

    def on_base(self, m: schema.BaseStatus, rx_ns: int) -> None:
        """Base status: state and antenna position (drawn where 1005/1006 puts it)."""
        bv = self.bases.get(m.base)
        if bv is None:
            bv = self.bases[m.base] = BaseView(m.base)
        note_reconnects(bv.reconnected_ns, bv.status, m)
        bv.status = m
        bv.rx_ns = rx_ns
        if m.antenna_lat_deg is not None and m.antenna_lon_deg is not None:
            e, n, _u = self.frame.to_enu([m.antenna_lat_deg], [m.antenna_lon_deg], None)
            bv.east_m, bv.north_m = float(e[0]), float(n[0])

    def trim(self, trail_s: float, *, slack: float = 0.125) -> dict[str, int]:
        """Forget each rover's fixes that arrived more than trail_s before its latest one
        (arrival, not GNSS time: a fix dated years ahead must not empty the track), once they
        are more than `slack` of what it keeps (so a trim moves a block, not a fix at a
        time); returns how many each rover lost (its indices moved down by as many)."""
        out: dict[str, int] = {}
        for rid, rv in self.rovers.items():
            tr = rv.track
            if len(tr) == 0:
                continue
            k = tr.arrived_before(int(tr.rx_ns.view[-1]) - int(trail_s * 1e9))
            if k > 0 and k >= max(256, slack * (len(tr) - k)):
                tr.drop_first(k)
                out[rid] = k
        return out

    def run_fix_range(self, rid: str, run: int) -> tuple[int, int] | None:
        """Index range [i0, i1) of a run's fixes in the rover's track: from the report's own
        time span when it carries one, else from the live messages' seq bookkeeping."""
        rv = self.rovers.get(rid)
        if rv is None or run not in rv.runs:
            return None
        ri = rv.runs[run]
        tr = rv.track
        rep = ri.report or {}
        t0 = _first_int(rep, ("t_start_ns", "start_t_ns", "t0_ns"))
        t1 = _first_int(rep, ("t_end_ns", "end_t_ns", "t1_ns"))
        if t0 is not None and t1 is not None and len(tr):
            t = tr.t_ns.view
            sel = np.flatnonzero((t >= t0) & (t <= t1))
            return (int(sel[0]), int(sel[-1]) + 1) if sel.size else None
        if ri.first_seq is None or ri.last_seq is None:
            return None
        i0 = tr.index_of(ri.first_seq)
        i1 = tr.index_of(ri.last_seq)
        if i0 is None or i1 is None or i1 < i0:
            return None
        return (i0, i1 + 1)


def _first_int(d: dict[str, Any], names: tuple[str, ...]) -> int | None:
    for k in names:
        v = d.get(k)
        if isinstance(v, int) and not isinstance(v, bool):
            return v
    return None


# ------------------------------------------------------------------------- track batching


@dataclass(frozen=True)
class NodeOp:
    """A scene change for a track: add a line-segment node, or remove one."""

    op: str  # "add" | "remove"
    name: str
    points: npt.NDArray[np.float32] | None = None
    colors: npt.NDArray[np.uint8] | None = None


@dataclass
class _Chunk:
    name: str
    #: rover -> index range [i0, i1) of its fixes in this node
    ranges: dict[str, tuple[int, int]]
    #: line segments the node draws
    segments: int = 0


def track_geometry(
    track: Track, i0: int, i1: int, tol_m: float, min_rank: int, limit_m: float, z_m: float
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]] | None:
    """Segments and colours drawing fixes [i0, i1) of a track (joined to the fix before i0,
    so consecutive nodes meet), simplified (geometry.simplify) to within tol_m of every fix
    and within an eighth of the colour scale (limit_m / 4 of the -limit..+limit scale) of
    every fix's error, keeping every change of colour class (quality transitions) and never
    joining fixes across a gap of GNSS time > GAP_S.
    Returns ((M, 2, 3) float32 points, (M, 2, 3) uint8 colours), or None when nothing to draw."""
    a = max(0, i0 - 1)
    if i1 - a < 2:
        return None
    e = track.east_m.view[a:i1]
    n = track.north_m.view[a:i1]
    t = track.t_ns.view[a:i1]
    q = track.quality.view[a:i1]
    err = track.display_errors(i1)[a:i1]
    evaluated = rank_of(q) >= min_rank
    rgb = geometry.track_colors(err, evaluated, limit_m)
    cls = np.where(~evaluated, 0, np.where(np.isfinite(err), 1, 2))
    keep = np.zeros(cls.shape[0], dtype=bool)
    keep[1:] = cls[1:] != cls[:-1]
    keep[:-1] |= keep[1:]
    gap = np.zeros(cls.shape[0], dtype=bool)
    gap[1:] = (np.diff(t) / 1e9) > GAP_S
    keep |= gap
    keep[:-1] |= gap[1:]
    idx = geometry.simplify(e, n, tol_m, keep, err, limit_m / 4.0)
    # no segment across a gap of GNSS time: both fixes around a gap are kept, so the segment
    # ending at a fix that follows a gap is the one that would cross it
    ok = ~gap[idx[1:]]
    pts = np.empty((idx.shape[0] - 1, 2, 3), dtype=np.float32)
    pts[:, 0, 0], pts[:, 0, 1] = e[idx[:-1]], n[idx[:-1]]
    pts[:, 1, 0], pts[:, 1, 1] = e[idx[1:]], n[idx[1:]]
    pts[:, :, 2] = z_m
    cols = np.empty((idx.shape[0] - 1, 2, 3), dtype=np.uint8)
    cols[:, 0], cols[:, 1] = rgb[idx[:-1]], rgb[idx[1:]]
    pts, cols = pts[ok], cols[ok]
    if pts.shape[0] == 0:
        return None
    return pts, cols


class TrackLayers:
    """Batches every rover's growing track into a bounded number of scene nodes, whatever the
    number of rovers: each flush adds ONE node holding the new segments of all rovers (level
    0; never a whole polyline again); when `fanout` nodes of a level exist they are merged into
    one node of the next level, each rover's part simplified to that level's tolerance
    (`tolerances_m`, geometry.track_tolerances) and recoloured with the errors known by then.
    Nodes stay <= fanout per level (the top level grows by one node per fanout^levels
    flushes), so the browser draws a few dozen nodes for 100 rovers; the bytes resent by
    merges shrink with the coarser tolerance of each level."""

    def __init__(
        self,
        prefix: str,
        *,
        fanout: int = 16,
        tolerances_m: tuple[float, ...] = (0.0, 0.02, 0.05, 0.2),
        z_m: float = 0.03,
    ) -> None:
        self.prefix = prefix
        self.fanout = fanout
        self.tolerances_m = tolerances_m
        self.z_m = z_m
        self.levels: list[list[_Chunk]] = [[] for _ in tolerances_m]
        #: rover -> fixes [0, n) of its track are in nodes
        self.drawn_upto: dict[str, int] = {}
        self._serial = 0
        self.bytes_sent = 0

    def _name(self, level: int) -> str:
        self._serial += 1
        return f"{self.prefix}/L{level}_{self._serial:06d}"

    def node_count(self) -> int:
        """Scene nodes currently used by the tracks."""
        return sum(len(lv) for lv in self.levels)

    def segment_count(self) -> int:
        """Line segments the browser draws for the tracks now."""
        return sum(c.segments for lv in self.levels for c in lv)

    def reset(self) -> list[NodeOp]:
        """Remove every node (before a rebuild, e.g. after a replay scrub)."""
        ops = [NodeOp("remove", c.name) for lv in self.levels for c in lv]
        self.levels = [[] for _ in self.tolerances_m]
        self.drawn_upto = {}
        return ops

    def _add(
        self,
        level: int,
        tracks: Mapping[str, Track],
        ranges: dict[str, tuple[int, int]],
        min_rank: int,
        limit_m: float,
    ) -> list[NodeOp]:
        name = self._name(level)
        chunk = _Chunk(name, ranges)
        self.levels[level].append(chunk)
        parts = []
        for rid, (i0, i1) in ranges.items():
            tr = tracks.get(rid)
            if tr is None:
                continue
            g = track_geometry(tr, i0, i1, self.tolerances_m[level], min_rank, limit_m, self.z_m)
            if g is not None:
                parts.append(g)
        if not parts:
            return []  # the chunk exists (covers its fixes) but draws nothing
        pts = np.concatenate([g[0] for g in parts])
        cols = np.concatenate([g[1] for g in parts])
        chunk.segments = int(pts.shape[0])
        self.bytes_sent += pts.nbytes + cols.nbytes
        return [NodeOp("add", name, pts, cols)]

    def update(
        self,
        tracks: Mapping[str, Track],
        upto: Mapping[str, int],
        min_rank: int,
        limit_m: float,
        *,
        min_new: int = 1,
    ) -> list[NodeOp]:
        """Scene ops to draw each rover's fixes up to index upto[rover] (exclusive): one new
        level-0 node for all new fixes (when there are at least min_new), then any merges."""
        ranges = {}
        for rid, u in upto.items():
            d = self.drawn_upto.get(rid, 0)
            if u > d:
                ranges[rid] = (d, u)
        if sum(b - a for a, b in ranges.values()) < max(1, min_new):
            return []
        ops = self._add(0, tracks, ranges, min_rank, limit_m)
        for rid, (_a, b) in ranges.items():
            self.drawn_upto[rid] = b
        for level in range(len(self.levels) - 1):
            lv = self.levels[level]
            if len(lv) < self.fanout:
                break
            merged: dict[str, tuple[int, int]] = {}
            for c in lv:
                for rid, (a, b) in c.ranges.items():
                    m = merged.get(rid)
                    merged[rid] = (a, b) if m is None else (min(m[0], a), max(m[1], b))
            ops += [NodeOp("remove", c.name) for c in lv]
            self.levels[level] = []
            ops += self._add(level + 1, tracks, merged, min_rank, limit_m)
        return ops

    def shift(self, rid: str, k: int) -> list[NodeOp]:
        """A rover's first k fixes were forgotten (`Track.drop_first`): its index ranges move
        down by k; a node left with nothing of any rover's is removed (what a node still
        draws of forgotten fixes goes at its next merge)."""
        ops: list[NodeOp] = []
        if rid in self.drawn_upto:
            self.drawn_upto[rid] = max(0, self.drawn_upto[rid] - k)
        for lv in self.levels:
            keep = []
            for c in lv:
                r = c.ranges.get(rid)
                if r is not None:
                    a, b = max(0, r[0] - k), max(0, r[1] - k)
                    if b > a:
                        c.ranges[rid] = (a, b)
                    else:
                        del c.ranges[rid]
                if c.ranges:
                    keep.append(c)
                else:
                    ops.append(NodeOp("remove", c.name))
            lv[:] = keep
        return ops

    def rebuild(self, tracks: Mapping[str, Track], min_rank: int, limit_m: float) -> list[NodeOp]:
        """Remove everything and draw every track whole as one node of the coarsest level."""
        ops = self.reset()
        ranges = {rid: (0, len(tr)) for rid, tr in tracks.items() if len(tr)}
        if ranges:
            ops += self._add(len(self.levels) - 1, tracks, ranges, min_rank, limit_m)
            self.drawn_upto = {rid: b for rid, (_a, b) in ranges.items()}
        return ops


def drawable_upto(track: Track, now_rx_ns: int, settle_s: float) -> int:
    """How many fixes to draw now: every fix up to the newest one whose error the evaluator
    has published, and every fix that arrived at least settle_s ago (drawn with the last known
    error, or as 'unknown' when the evaluator is silent), whichever reaches further."""
    n = len(track)
    if n == 0:
        return 0
    known = np.flatnonzero(np.isfinite(track.error_m.view))
    upto = int(known[-1]) + 1 if known.size else 0
    old = np.flatnonzero(track.rx_ns.view <= now_rx_ns - int(settle_s * 1e9))
    if old.size:
        upto = max(upto, int(old[-1]) + 1)
    return upto


def solution_name(code: int | None) -> str:
    """Report name of a GGA quality code, or "none"."""
    return "none" if code is None else name_of(code)
