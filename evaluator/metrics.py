"""Run metrics of METRICS.md: one definition, batch (`evaluate_run`) and streaming
(`RunAccumulator`).

`evaluate_run(fixes, rover, trial)` is exactly `RunAccumulator(rover, trial)` fed all the
fixes at once; feeding them in any chunks (down to one fix) gives the same report up to
floating-point summation order (~1e-12 relative), which a property test checks. Each fix is
processed once (vectorised per chunk, with a few carried points); the cloud-model samples sit
in sorted runs so a snapshot costs O(log^2 n), not a pass over the history. Several runs'
pending fixes are processed in one pass (`flush_many`; an accumulator alone is a batch of
one): the booking here, the path metrics in evaluator.path_core.

Per run of a path rover (all in the trial ENU frame, metres, seconds, degrees; the exact
definitions are in docs/metrics.md):
- fixes with a position: quality not invalid, lat/lon finite and in range, not an outlier
  (evaluator.outliers); used fixes: those at or above trial.min_quality;
- duration_s T: first to last fix with a position, whatever its quality; length_m P_L over
  the same span, steps touching an unused fix bridged with the receiver speeds' trapezoid
  (length_bridged_m);
- speeds: receiver speed over ground when every fix with a position has it (max and min over
  those fixes), else the displacement over >= 1 s within a stretch of consecutive used
  fixes; avg = length_m / duration_s;
- curvature_energy: mean k^2 of three-point curvature over the used fixes thinned by distance
  from the previous kept point (curvature_points of them); curvature_energy_resampled: the
  same on the track resampled every `resample_m` metres of arc length;
- error_m: signed error to the planned path (see evaluator.paths): max |e|, mean |e|, RMS,
  50th/95th percentiles of |e| and the cloud model Ex, En, He, He_abs; distribution: 9 bins +
  2 tails; by_quality_error_m: |e| statistics per solution type over all fixes with a
  position; availability: share of T at rtk_fixed, time to first fixed, re-fix times;
- heading_error_deg: course (receiver course over ground when the fix has it and is moving,
  else the bearing over the speed window) minus the path tangent at the matched point,
  wrapped to (-180, 180], its cloud figures about the circular mean.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from evaluator.kinematics import segments
from evaluator.outliers import OutlierFilter, has_position, outlier_codes
from evaluator.path_core import RANK_ORDER, PathCore, Rows, update_cores
from evaluator.paths import Match, path_model
from evaluator.static import StaticCore
from navtest.fixes import FixArray
from navtest.quality import rank_of
from navtest.trial import RoverSpec, Trial

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

#: arc-length spacing (m) of the resampled track for `curvature_energy_resampled`
DEFAULT_RESAMPLE_M = 0.5
#: pending fixes are processed in one vectorised pass once this many have queued up
_PENDING_MAX = 4096

SCHEMA = "navtest.report/1"


#: fixes with their ENU east and north (m) and path match, when the caller located them
#: (see `RunAccumulator.update`)
class Located(NamedTuple):
    """Fixes' ENU east and north (m, trial frame) and their match to the rover's path (None
    without a path), when the caller computed them."""

    east_m: F64
    north_m: F64
    match: Match | None


def _concat(
    pend: list[tuple[FixArray, Located | None]],
) -> tuple[FixArray, Located | None]:
    """Pending chunks as one: their fixes, and their ENU and match when every chunk has them."""
    fx = FixArray.concat([p[0] for p in pend])
    locs = [p[1] for p in pend if p[1] is not None]
    if len(locs) < len(pend):
        return fx, None
    mts = [x.match for x in locs if x.match is not None]
    mt = None
    if len(mts) == len(locs):
        mt = Match(
            np.concatenate([m.error_m for m in mts]),
            np.concatenate([m.tangent_deg for m in mts]),
            np.concatenate([m.s_m for m in mts]),
        )
    east = np.concatenate([x.east_m for x in locs])
    return fx, Located(east, np.concatenate([x.north_m for x in locs]), mt)


class RunAccumulator:
    """Streaming evaluation of one run of one rover; `snapshot()` == `evaluate_run` so far.

    `update(fixes)` takes fixes in GNSS-time order, any chunk size. Work is deferred until a
    snapshot, an accessor, or 4096 pending fixes, then done in one vectorised pass, so feeding
    single fixes stays cheap. A path rover gives a report["runs"] item, a static rover a
    report["static"] item, a rover with neither (unknown to the trial) a track-only runs item.
    """

    def __init__(
        self,
        rover: RoverSpec,
        trial: Trial,
        *,
        run: int = 1,
        resample_m: float = DEFAULT_RESAMPLE_M,
        bin_width_m: float | None = None,
        min_quality: str | None = None,
    ) -> None:
        self.rover = rover
        self.trial = trial
        self.run = run
        self.min_quality = min_quality or trial.min_quality
        from navtest.quality import RANK_BY_NAME

        self.min_rank = RANK_BY_NAME[self.min_quality]
        self.bin_width_m = bin_width_m if bin_width_m is not None else trial.bin_width_m
        self.frame = trial.frame()
        self.model = path_model(rover.path) if rover.path is not None else None
        self._path_desc: dict[str, Any] | None = None
        self.kind = "static" if rover.static is not None else "path"
        self._path = PathCore(self.model, resample_m) if rover.static is None else None
        self._static = StaticCore(rover.static) if rover.static is not None else None
        #: fixes given and not yet processed, with the caller's ENU and match (or None)
        self._pending: list[tuple[FixArray, Located | None]] = []
        self._n_pending = 0
        self.total = 0
        self._by_q = {"rtk_fixed": 0, "rtk_float": 0, "dgps": 0, "single": 0, "invalid": 0}
        self._last_t_ns: int | None = None
        self._last_seq: int | None = None
        self._last_e: float | None = None
        self._last_n: float | None = None
        self.seq_gaps = 0
        self._prev_seq: int | None = None
        self.out_of_order = 0
        self.bad_positions = 0
        #: the outlier rule (evaluator.outliers) over this run's fixes with a position
        self.outliers = OutlierFilter()
        #: what a `flush_many` of several accumulators raised (this one's state may be
        #: incomplete since): raised by every read (see `flush_many`)
        self.broken: Exception | None = None

    # ---------------------------------------------------------------- feeding
    def update(
        self,
        fixes: FixArray,
        east_m: F64 | None = None,
        north_m: F64 | None = None,
        match: Match | None = None,
    ) -> None:
        """Queue fixes (GNSS-time order after any already given).

        A caller that already converted these fixes to the trial's ENU frame (`east_m`,
        `north_m`, m, one per fix, from `trial.frame().to_enu`) and matched them to the
        rover's path (`match`, from the same path model) may pass them: the accumulator then
        skips that work. They must be exactly what it would compute itself."""
        if len(fixes) == 0:
            return
        if east_m is not None and north_m is not None:
            self._pending.append((fixes, Located(east_m, north_m, match)))
        else:
            self._pending.append((fixes, None))
        self._n_pending += len(fixes)
        if self._n_pending >= _PENDING_MAX:
            self._flush()

    def _flush(self) -> None:
        if self.broken is not None:
            raise self.broken
        flush_many([self])

    # ---------------------------------------------------------------- reading
    @property
    def last_error_m(self) -> float | None:
        """Signed error (m) of the latest used fix against the planned path (None if none)."""
        self._flush()
        return self._path.last_error_m if self._path is not None else None

    @property
    def last_t_ns(self) -> int | None:
        """GNSS time (ns) of the latest fix given (used or not)."""
        self._flush()
        return self._last_t_ns

    @property
    def last_seq(self) -> int | None:
        """Sequence number of the latest fix that had one."""
        self._flush()
        return self._last_seq

    @property
    def last_point_m(self) -> tuple[float, float] | None:
        """ENU (east_m, north_m) of the latest used fix."""
        self._flush()
        if self._last_e is None or self._last_n is None:
            return None
        return (self._last_e, self._last_n)

    @property
    def n_used(self) -> int:
        """Fixes used so far (at or above the quality threshold)."""
        self._flush()
        if self._path is not None:
            return self._path.n_used
        assert self._static is not None
        return self._static.n_used

    def snapshot(self) -> dict[str, Any]:
        """The report item of the fixes so far (runs item, or static item for static rovers)."""
        self._flush()
        by_q = dict(self._by_q)
        used = self._path.n_used if self._path is not None else 0
        if self._static is not None:
            used = self._static.n_used
        fixes = {
            "total": self.total,
            "used": used,
            "left_out": self.total - used,
            "min_quality": self.min_quality,
            "by_quality": by_q,
            "seq_gaps": self.seq_gaps,
        }
        fixes["out_of_order"] = self.out_of_order
        fixes["outliers"] = dict(self.outliers.counts)
        notes: list[str] = []
        if self.model is None and self._static is None:
            notes.append("rover not in the trial file: track metrics only, no path errors")
        if used == 0:
            notes.append(f"no fix at or above min_quality {self.min_quality}")
        if self.seq_gaps:
            notes.append(f"{self.seq_gaps} fixes missing by sequence number")
        if self.out_of_order:
            notes.append(
                f"{self.out_of_order} fixes went back in GNSS time (given out of order): "
                "speeds, length and curvature assume time order"
            )
        n_out = self.outliers.total
        if n_out:
            why = ", ".join(f"{k} {v}" for k, v in self.outliers.counts.items() if v)
            notes.append(
                f"{n_out} outlier fixes left out of every metric ({why}): a position no "
                "vehicle can reach or a GNSS time far outside the run"
            )
        if self.bad_positions:
            notes.append(f"{self.bad_positions} fixes with positions outside the frame left out")
        item: dict[str, Any] = {"rover": self.rover.id, "run": self.run}
        if self._static is not None:
            item["fixes"] = fixes
            item.update(self._static.result())
            item["notes"] = notes
            return item
        assert self._path is not None
        if self._path_desc is None and self.model is not None:
            self._path_desc = self.model.describe()
        item["path"] = dict(self._path_desc) if self._path_desc is not None else None
        item["fixes"] = fixes
        item.update(self._path.result(self.bin_width_m))
        item["notes"] = notes
        return item


def flush_many(accs: Sequence[RunAccumulator]) -> None:
    """Process the pending fixes of several accumulators (runs of different rovers) in one
    vectorised pass over all of them: booking, then the path cores (evaluator.path_core)
    and static cores. `RunAccumulator` flushes itself as a batch of one; the live evaluator
    calls this with every rover whose live metrics are due, a few fixes each, where numpy's
    cost per call would otherwise be paid per rover.

    A failure (a bug: the steps are pure numpy on validated fixes) is raised when the batch
    is one accumulator; in a larger batch it is kept in every accumulator of it (`broken`),
    whose reads raise it from then on, so that each caller learns it for its own run
    (evaluator.live_runs rebuilds such a run from its fixes, alone)."""
    busy = [a for a in accs if a._pending and a.broken is None]
    if not busy:
        return
    chunks: list[tuple[FixArray, Located | None]] = []
    for a in busy:
        pend = a._pending
        a._pending = []
        a._n_pending = 0
        chunks.append(pend[0] if len(pend) == 1 else _concat(pend))
    counts = [len(c[0]) for c in chunks]
    fx = chunks[0][0] if len(chunks) == 1 else FixArray.concat([c[0] for c in chunks])
    try:
        rank, valid, used = _book_many(busy, fx, counts)
        _use_many(busy, chunks, fx, rank, valid, used, counts)
    except Exception as e:
        if len(busy) == 1:
            raise
        for a in busy:
            a.broken = e


def _book_many(
    accs: list[RunAccumulator], fx: FixArray, counts: list[int]
) -> tuple[npt.NDArray[np.int8], npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """Counts by quality, sequence gaps, time order and outliers of the new fixes of each
    accumulator (the next `counts[i]` >= 1 rows of `fx`); returns their quality ranks
    (navtest.quality) and the masks of the fixes with a position that are not outliers, and
    of the used ones."""
    n_acc = len(accs)
    starts, ends = segments(counts)
    seg = np.arange(n_acc).repeat(counts)
    ranks = rank_of(fx.quality)
    by_q = np.bincount(seg * 5 + ranks, minlength=5 * n_acc).reshape(n_acc, 5).tolist()
    # sequence gaps over the fixes that have a seq, within each accumulator's
    seq = fx.seq
    has = seq >= 0
    s, g = (seq, seg) if np.count_nonzero(has) == seq.size else (seq[has], seg[has])
    same = g[1:] == g[:-1]
    step = np.where(same, np.maximum(s[1:] - s[:-1] - 1, 0), 0)
    gaps = np.bincount(g[1:], weights=step, minlength=n_acc).tolist()
    head = np.flatnonzero(np.concatenate(([True], ~same))) if s.size else np.zeros(0, np.int64)
    tail = np.concatenate((head[1:] - 1, [s.size - 1])) if s.size else head
    seq_of = dict(
        zip(g[head].tolist(), zip(s[head].tolist(), s[tail].tolist(), strict=True), strict=True)
    )
    # the streaming form cannot reorder: count fixes that go back in GNSS time (the live
    # evaluator and build_report sort first) so the report says the figures are suspect
    t = fx.t_ns
    back = np.flatnonzero((t[1:] < t[:-1]) & (seg[1:] == seg[:-1]))
    n_back = np.bincount(seg[1:][back], minlength=n_acc).tolist()
    t_first, t_last = t[starts].tolist(), t[ends - 1].tolist()
    lat, lon = fx.lat_deg, fx.lon_deg
    has_pos = has_position(ranks, lat, lon)
    codes = outlier_codes([a.outliers for a in accs], t, lat, lon, has_pos, counts)
    for i, a in enumerate(accs):
        for name, r in RANK_ORDER:
            a._by_q[name] += by_q[i][r]
        if i in seq_of:
            first, last = seq_of[i]
            gap = int(gaps[i])
            if a._prev_seq is not None:
                gap += max(first - a._prev_seq - 1, 0)
            a.seq_gaps += gap
            a._prev_seq = a._last_seq = last
        ob = n_back[i]
        if a._last_t_ns is not None and t_first[i] < a._last_t_ns:
            ob += 1
        a.out_of_order += ob
        a._last_t_ns = t_last[i]
        a.total += counts[i]
    valid = has_pos & (codes == 0)
    min_rank = np.asarray([a.min_rank for a in accs], dtype=np.int8).repeat(counts)
    used: npt.NDArray[np.bool_] = valid & (ranks >= min_rank)
    return ranks, valid, used


def _use_many(
    accs: list[RunAccumulator],
    chunks: list[tuple[FixArray, Located | None]],
    fx: FixArray,
    rank: npt.NDArray[np.int8],
    valid: npt.NDArray[np.bool_],
    used: npt.NDArray[np.bool_],
    counts: list[int],
) -> None:
    """The booked fixes with a position that are not outliers (`valid`), marked `used`, into
    the path cores (all in one `update_cores`); the used ones into the static cores."""
    n_acc = len(accs)
    # ENU and path match of every fix: the caller's where given (they must be what this
    # computes), else the frame's here; a match to compute is NaN until then
    es: list[F64] = []
    ns: list[F64] = []
    ms: list[tuple[F64, F64, F64]] = []
    todo: list[int] = []
    for i, (a, (f, loc)) in enumerate(zip(accs, chunks, strict=True)):
        if loc is not None:
            es.append(loc.east_m)
            ns.append(loc.north_m)
        else:
            e_i, n_i, _u = a.frame.to_enu(f.lat_deg, f.lon_deg, f.h_m)
            es.append(np.asarray(e_i, dtype=np.float64))
            ns.append(np.asarray(n_i, dtype=np.float64))
        mt = loc.match if loc is not None else None
        if mt is None or a.model is None:
            ms.append(tuple(np.full(counts[i], np.nan) for _ in range(3)))  # type: ignore[arg-type]
            if a.model is not None:
                todo.append(i)
        else:
            ms.append((mt.error_m, mt.tangent_deg, mt.s_m))
    one = n_acc == 1
    e = es[0] if one else np.concatenate(es)
    n = ns[0] if one else np.concatenate(ns)
    err, tan, s_m = ms[0] if one else tuple(np.concatenate([m[k] for m in ms]) for k in range(3))
    starts, _ends = segments(counts)
    seg = np.arange(n_acc).repeat(counts)
    # a position pyproj cannot place (never seen with valid lat/lon): left out, counted
    placed = np.isfinite(e) & np.isfinite(n)
    keep = valid & placed
    if np.count_nonzero(keep) < keep.size:
        unplaced = np.bincount(seg[valid & ~placed & used], minlength=n_acc).tolist()
        for a, k in zip(accs, unplaced, strict=True):
            a.bad_positions += k
    rows = Rows(fx.t_ns, e, n, fx.speed_mps, fx.course_deg, rank, used, err, tan, s_m)
    kept = np.add.reduceat(keep.view(np.int8), starts, dtype=np.int64).tolist()
    if sum(kept) < keep.size:
        rows = rows.take(keep)
    r_starts, r_ends = segments(kept)
    rs_l, re_l = r_starts.tolist(), r_ends.tolist()
    for i in todo:  # matched here, on the fixes kept
        a, b = rs_l[i], re_l[i]
        if b > a:
            model = accs[i].model
            assert model is not None
            mt = model.match(rows.east_m[a:b], rows.north_m[a:b])
            # (into the NaN arrays made above, or their copies: never the caller's)
            rows.error_m[a:b], rows.tangent_deg[a:b] = mt.error_m, mt.tangent_deg
            rows.s_m[a:b] = mt.s_m
    paths = [i for i in range(n_acc) if kept[i] and accs[i]._path is not None]
    if paths:
        prow = rows
        if len(paths) < sum(1 for k in kept if k):
            is_path = np.asarray([accs[i]._path is not None for i in range(n_acc)]).repeat(kept)
            prow = rows.take(is_path)
        cores = [accs[i]._path for i in paths]
        update_cores(cores, prow, [kept[i] for i in paths])  # type: ignore[arg-type]
    # the used fixes: static cores, and each run's latest used position
    ui = np.flatnonzero(rows.used)
    if ui.size == 0:
        return
    last = np.searchsorted(ui, r_ends) - 1
    for i, a in enumerate(accs):
        ra, rb = rs_l[i], re_l[i]
        li = int(last[i])
        if rb == ra or li < 0 or ui[li] < ra:
            continue  # no used fix of this run
        if a._static is not None:
            si = ui[np.searchsorted(ui, ra) : li + 1]
            a._static.update(rows.t_ns[si], rows.east_m[si], rows.north_m[si], rows.speed_mps[si])
        j = int(ui[li])
        a._last_e, a._last_n = float(rows.east_m[j]), float(rows.north_m[j])


def evaluate_run(
    fixes: FixArray,
    rover: RoverSpec,
    trial: Trial,
    *,
    run: int = 1,
    resample_m: float = DEFAULT_RESAMPLE_M,
    bin_width_m: float | None = None,
    min_quality: str | None = None,
) -> dict[str, Any]:
    """Evaluate one run: a path rover -> one report["runs"] item, a static rover -> one
    report["static"] item (see module doc for every figure and its units)."""
    acc = RunAccumulator(
        rover,
        trial,
        run=run,
        resample_m=resample_m,
        bin_width_m=bin_width_m,
        min_quality=min_quality,
    )
    acc.update(fixes)
    return acc.snapshot()
