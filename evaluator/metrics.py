"""Run metrics of METRICS.md: one definition, batch (`evaluate_run`) and streaming
(`RunAccumulator`).

`evaluate_run(fixes, rover, trial)` is exactly `RunAccumulator(rover, trial)` fed all the
fixes at once; feeding them in any chunks (down to one fix) gives the same report up to
floating-point summation order (~1e-12 relative), which a property test checks. Each fix is
processed once (vectorised per chunk, with a few carried points); the cloud-model samples sit
in sorted runs so a snapshot costs O(log^2 n), not a pass over the history.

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

import copy
import math
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from evaluator.cloud import AbsAccumulator, CloudAccumulator
from evaluator.kinematics import MIN_STEP_M, Curvature, Resampler, StretchWindow, thin_by_kept
from evaluator.outliers import OutlierFilter, has_position
from evaluator.paths import Match, PathModel, bearing_deg, path_model, wrap_deg
from evaluator.static import StaticCore
from navtest.fixes import FixArray
from navtest.quality import rank_of
from navtest.trial import RoverSpec, Trial

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

#: arc-length spacing (m) of the resampled track for `curvature_energy_resampled`
DEFAULT_RESAMPLE_M = 0.5
#: receiver course over ground is ignored below this speed over ground (m/s): at a standstill
#: receivers report a course of noise (or hold the last one)
COG_MIN_SPEED_MPS = 0.01
#: speeds and bearings from positions are taken over at least this many seconds (s)
SPEED_WINDOW_S = 1.0
#: quality rank of rtk_fixed (navtest.quality.rank_of)
_RANK_FIXED = 4
#: pending fixes are processed in one vectorised pass once this many have queued up
_PENDING_MAX = 4096

SCHEMA = "navtest.report/1"
_RANK_ORDER = (("rtk_fixed", 4), ("rtk_float", 3), ("dgps", 2), ("single", 1), ("invalid", 0))
_NAME_OF_RANK = {r: name for name, r in _RANK_ORDER}
_NOT_FIXED = np.zeros(1, dtype=bool)


class _Prev(NamedTuple):
    """The previous fix with a position (arrays of one)."""

    east_m: F64
    north_m: F64
    t_ns: I64
    speed_mps: F64
    used: npt.NDArray[np.bool_]
    fixed: npt.NDArray[np.bool_]


def _take_match(mt: Match, sel: npt.NDArray[Any]) -> Match:
    return Match(mt.error_m[sel], mt.tangent_deg[sel], mt.s_m[sel])


def _f(x: float | None) -> float | None:
    """A JSON-safe float: None for None, NaN or infinity."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


#: fixes with their ENU east and north (m) and path match, when the caller located them
#: (see `RunAccumulator.update`)
class Located(NamedTuple):
    """Fixes' ENU east and north (m, trial frame) and their match to the rover's path (None
    without a path), when the caller computed them."""

    east_m: F64
    north_m: F64
    match: Match | None


class PathCore:
    """Streaming metrics of a run along a planned path (or of a bare track when path is None).

    Fed the run's fixes that have a position and are not outliers (`update`), each marked used
    (at or above the quality threshold) or not: T, P_L (with its bridged part) and the
    availability figures span all of them; speeds, curvature, the cloud models and the
    distribution use the used ones; the per-quality errors each quality's own fixes."""

    def __init__(self, model: PathModel | None, resample_m: float) -> None:
        self.model = model
        self.resample_m = resample_m
        self.n_used = 0
        self.n_pos = 0
        #: first and last fix with a position (T), and the last used one
        self.t_first_ns: int | None = None
        self.t_last_ns: int | None = None
        self.t_last_used_ns: int | None = None
        #: the previous fix with a position: east, north, time, receiver speed, used, fixed
        #: (arrays of one)
        self._prev: _Prev | None = None
        #: an unused fix came after the latest used one (the next used fix starts a stretch)
        self._gap = False
        self.length_m = 0.0
        self.length_bridged_m = 0.0
        self.sog_all = True
        self.sog_max = -math.inf
        self.sog_min = math.inf
        self.pos_max = -math.inf
        self.pos_min = math.inf
        self._window = StretchWindow(SPEED_WINDOW_S)
        self.curv = Curvature(MIN_STEP_M)
        self._kept_last: tuple[F64, F64] | None = None
        self.curv_points = 0
        self.curv_rs = Curvature(MIN_STEP_M)
        self.resampler = Resampler(resample_m)
        self.err = CloudAccumulator()
        self.err_abs = AbsAccumulator()
        self.by_q: dict[int, AbsAccumulator] = {}
        #: the quality whose per-quality figures are `err_abs` itself (see `update`)
        self._byq_shared: int | None = None
        self.head = CloudAccumulator(circular=True)
        self.n_head_receiver = 0
        self.n_head_positions = 0
        self.last_error_m: float | None = None
        self.last_s_m: float | None = None
        # availability: time (ns) at rtk_fixed, first fixed fix, start of the open loss
        self._fixed_ns = 0
        self._t_first_fixed: int | None = None
        self._loss_t: int | None = None
        self.refix_s: list[float] = []

    def update(
        self,
        t_ns: I64,
        e: F64,
        n: F64,
        sog: F64,
        cog: F64,
        rank: npt.NDArray[np.int8],
        used: npt.NDArray[np.bool_],
        match: Match | None = None,
    ) -> None:
        """Add fixes with a position in GNSS-time order: times (ns), ENU (m), SOG (m/s), COG
        (deg), quality rank (navtest.quality), whether each is used, and optionally their
        match to the path (`model.match(e, n)`, when the caller has it)."""
        m = int(t_ns.size)
        if m == 0:
            return
        if self.model is not None and match is None:
            match = self.model.match(e, n)
        fixed = rank >= _RANK_FIXED
        # ---- T, P_L over every fix with a position: each fix after the one before it (the
        # run's first after itself: a step of 0 m in 0 s)
        first = self._prev is None
        q: _Prev
        if self._prev is None:
            self.t_first_ns = int(t_ns[0])
            q = _Prev(e[:1], n[:1], t_ns[:1], sog[:1], used[:1], _NOT_FIXED)
        else:
            q = self._prev
        ee = np.concatenate((q.east_m, e))
        nn = np.concatenate((q.north_m, n))
        tt = np.concatenate((q.t_ns, t_ns))
        uu = np.concatenate((q.used, used))
        dist = np.hypot(ee[1:] - ee[:-1], nn[1:] - nn[:-1])
        dt_ns = tt[1:] - tt[:-1]
        both = uu[1:] & uu[:-1]
        if np.count_nonzero(both) == m:  # steps between used fixes only: their distances
            self.length_m += float(np.add.reduce(dist))
        else:
            vv = np.concatenate((q.speed_mps, sog))
            trap = 0.5 * (vv[1:] + vv[:-1]) * (dt_ns * 1e-9)
            step = np.where(both, dist, np.where(np.isfinite(trap), trap, dist))
            self.length_m += float(np.add.reduce(step))
            self.length_bridged_m += float(np.add.reduce(step[~both]))
        self.n_pos += m
        self.t_last_ns = int(t_ns[-1])
        # receiver speeds over the same fixes as T and P_L (a speed over ground does not
        # depend on the RTK solution): P_L / T lies between their min and max up to the
        # lengthening of P_L by position noise (docs/metrics.md)
        fin = np.isfinite(sog)
        n_fin = int(np.count_nonzero(fin))
        if n_fin < m:
            self.sog_all = False
        if n_fin:
            sf = sog if n_fin == m else sog[fin]
            self.sog_max = max(self.sog_max, float(np.maximum.reduce(sf)))
            self.sog_min = min(self.sog_min, float(np.minimum.reduce(sf)))
        # ---- availability (every fix with a position); the time from a fixed fix to the next
        ff = np.concatenate((q.fixed, fixed))
        pf = ff[:-1]
        self._fixed_ns += int(np.add.reduce(dt_ns[pf]))
        if self._t_first_fixed is None and np.count_nonzero(fixed):
            self._t_first_fixed = int(t_ns[int(np.argmax(fixed))])
        change = (fixed != pf).nonzero()[0]
        if first and change.size and change[0] == 0:
            change = change[1:]  # the run's first fix changes nothing
        for i in change.tolist():
            if fixed[i]:
                if self._loss_t is not None:
                    self.refix_s.append((int(t_ns[i]) - self._loss_t) * 1e-9)
                self._loss_t = None
            else:  # the fix before was rtk_fixed: a loss begins
                self._loss_t = int(t_ns[i])
        all_used = np.count_nonzero(used) == m
        # ---- errors of every fix by quality
        if match is not None:
            r0 = int(rank[0])
            one = np.count_nonzero(rank == r0) == m
            if (
                one
                and all_used
                and self._byq_shared in (None, r0)
                and not (self._byq_shared is None and self.n_pos > m)
            ):
                # every fix so far used and of one quality: its figures are error_m's own
                # (`err_abs`), shared until another quality or an unused fix comes
                self._byq_shared = r0
            else:
                if self._byq_shared is not None:
                    self.by_q[self._byq_shared] = copy.deepcopy(self.err_abs)
                    self._byq_shared = None
                for r in [r0] if one else np.unique(rank).tolist():
                    acc = self.by_q.get(r)
                    if acc is None:
                        acc = self.by_q[r] = AbsAccumulator()
                    acc.add(match.error_m if one else match.error_m[rank == r])
        # ---- the used fixes; a stretch of them ends at an unused one, and where GNSS time
        # goes back (a window needs time order)
        ui = None if all_used else used.nonzero()[0]
        k = m if ui is None else int(ui.size)
        if k:
            sel: slice | npt.NDArray[np.intp] = slice(None) if ui is None else ui
            tu = t_ns[sel]
            brk = np.empty(k, dtype=bool)
            brk[0] = (
                self._gap
                or (ui is not None and ui[0] > 0)
                or (self.t_last_used_ns is not None and int(tu[0]) < self.t_last_used_ns)
            )
            np.less(tu[1:], tu[:-1], out=brk[1:])
            if ui is not None:
                brk[1:] |= (ui[1:] - ui[:-1]) > 1
            mt = match if match is None or ui is None else _take_match(match, ui)
            self._use(tu, e[sel], n[sel], sog[sel], cog[sel], brk, mt)
            self._gap = ui is not None and bool(ui[-1] < m - 1)
        else:
            self._gap = True
        self._prev = _Prev(e[-1:], n[-1:], t_ns[-1:], sog[-1:], used[-1:], fixed[-1:])

    def _use(
        self, t_ns: I64, e: F64, n: F64, sog: F64, cog: F64, brk: npt.NDArray[np.bool_],
        mt: Match | None,
    ) -> None:  # fmt: skip
        m = int(t_ns.size)
        # speeds and bearings from positions over the window
        de, dn, dt_s, ok = self._window.update(t_ns, e, n, brk)
        disp = np.hypot(de, dn)
        okv = ok & (dt_s > 0)
        if np.count_nonzero(okv):
            v = disp[okv] / dt_s[okv]
            self.pos_max = max(self.pos_max, float(np.maximum.reduce(v)))
            self.pos_min = min(self.pos_min, float(np.minimum.reduce(v)))
        # raw curvature on the track thinned by distance from the previous kept point
        keep = thin_by_kept(e, n, self._kept_last, MIN_STEP_M)
        ke, kn = (e, n) if np.count_nonzero(keep) == m else (e[keep], n[keep])
        if ke.size:
            self.curv.update(ke, kn)
            self.curv_points += int(ke.size)
            self._kept_last = (ke[-1:], kn[-1:])
        rx, ry = self.resampler.update(e, n)
        self.curv_rs.update(rx, ry)
        if mt is not None:
            self.err.add(mt.error_m)
            self.err_abs.add(mt.error_m)
            # course: receiver COG while moving, else the bearing over the speed window
            # (a NaN speed is not below the threshold: its course counts)
            use_cog = np.isfinite(cog) & ~(sog < COG_MIN_SPEED_MPS)
            n_cog = int(np.count_nonzero(use_cog))
            if n_cog == m:  # (no bearing needed)
                dev = cog - mt.tangent_deg
            else:
                pos_ok = ok & (disp >= MIN_STEP_M)
                course = np.where(use_cog, cog, np.where(pos_ok, bearing_deg(de, dn), np.nan))
                okc = np.isfinite(course)
                self.n_head_positions += int(np.count_nonzero(okc & ~use_cog))
                dev = course[okc] - mt.tangent_deg[okc]
            self.n_head_receiver += n_cog
            self.head.add(wrap_deg(dev))
            self.last_error_m = float(mt.error_m[-1])
            self.last_s_m = float(mt.s_m[-1])
        self.n_used += m
        self.t_last_used_ns = int(t_ns[-1])

    def heading_source(self) -> str | None:
        """'receiver', 'positions', 'mixed', or None without heading samples."""
        r, p = self.n_head_receiver, self.n_head_positions
        if r + p == 0:
            return None
        if p == 0:
            return "receiver"
        return "positions" if r == 0 else "mixed"

    def result(self, bin_width_m: float | None) -> dict[str, Any]:
        """The metric part of a run report item (see module doc)."""
        duration = None
        if self.t_first_ns is not None and self.t_last_ns is not None:
            duration = (self.t_last_ns - self.t_first_ns) * 1e-9
        receiver = self.n_pos > 0 and self.sog_all
        vmax, vmin = (self.sog_max, self.sog_min) if receiver else (self.pos_max, self.pos_min)
        avg = self.length_m / duration if duration else None
        speed_mps = {"max": _f(vmax), "min": _f(vmin), "avg": _f(avg)}
        speed_kmh = {k: (None if v is None else v * 3.6) for k, v in speed_mps.items()}
        ttf = None
        if self._t_first_fixed is not None and self.t_first_ns is not None:
            ttf = (self._t_first_fixed - self.t_first_ns) * 1e-9
        out: dict[str, Any] = {
            "t_start_ns": self.t_first_ns,
            "t_end_ns": self.t_last_ns,
            "speed_source": "receiver" if receiver else "positions",
            "speed_window_s": SPEED_WINDOW_S,
            "heading_source": self.heading_source(),
            "duration_s": duration,
            "length_m": self.length_m,
            "length_bridged_m": self.length_bridged_m,
            "speed_kmh": speed_kmh,
            "speed_mps": speed_mps,
            "curvature_energy": self.curv.energy(),
            "curvature_points": self.curv_points,
            "curvature_energy_resampled": self.curv_rs.energy(),
            "curvature_resample_m": self.resample_m,
            "availability": {
                "fixed_share": (
                    self._fixed_ns / (self.t_last_ns - self.t_first_ns)
                    if self.t_first_ns is not None
                    and self.t_last_ns is not None
                    and self.t_last_ns > self.t_first_ns
                    else None
                ),
                "time_to_first_fixed_s": ttf,
                "refix_s": list(self.refix_s),
            },
        }
        es = self.err.stats()
        ea = self.err_abs.stats()
        out["error_m"] = {
            "n": es["n"],
            "max": es["max_abs"],
            "mean_abs": es["mean_abs"],
            "rms": ea["rms"] if es["n"] >= 2 else None,
            "p50_abs": ea["p50_abs"] if es["n"] >= 2 else None,
            "p95_abs": ea["p95_abs"] if es["n"] >= 2 else None,
            "ex": es["ex"],
            "en": es["en"],
            "he": es["he"],
            "he_clamped": es["he_clamped"],
            "he_abs": es["he_abs"],
        }
        byq: dict[str, Any] = {}
        accs = dict(self.by_q)
        if self._byq_shared is not None:
            accs[self._byq_shared] = self.err_abs
        for r in sorted(accs, reverse=True):
            if r <= 0:
                continue
            st = accs[r].stats()
            byq[_NAME_OF_RANK[r]] = {k: st[k] for k in ("n", "mean_abs", "rms", "p95_abs", "max")}
        out["by_quality_error_m"] = byq
        hs = self.head.stats()
        out["heading_error_deg"] = {
            "n": hs["n"],
            "max_abs": hs["max_abs"],
            "mean_abs": hs["mean_abs"],
            "ex": hs["ex"],
            "en": hs["en"],
            "he": hs["he"],
            "he_clamped": hs["he_clamped"],
            "he_abs": hs["he_abs"],
        }
        out["distribution"] = self.err.distribution(bin_width_m)
        return out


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
        if not self._pending:
            return
        pend = self._pending
        self._pending = []
        self._n_pending = 0
        fx, loc = pend[0] if len(pend) == 1 else _concat(pend)
        self.total += len(fx)
        rank, valid, used = self._book(fx)
        self._use(fx, loc, rank, valid, used)

    def _use(
        self,
        fx: FixArray,
        loc: Located | None,
        rank: npt.NDArray[np.int8],
        valid: npt.NDArray[np.bool_],
        used: npt.NDArray[np.bool_],
    ) -> None:
        """The booked chunk's fixes with a position that are not outliers (`valid`), marked
        `used`, into the path core; the used ones into the static core."""
        if np.count_nonzero(valid) < len(fx):
            vi = valid.nonzero()[0]
            if vi.size == 0:
                return
            fx, rank, used = fx.take(vi), rank[vi], used[vi]
            if loc is not None:
                mt = None if loc.match is None else _take_match(loc.match, vi)
                loc = Located(loc.east_m[vi], loc.north_m[vi], mt)
        if loc is not None:
            e, n = loc.east_m, loc.north_m
            mt = loc.match if self.model is not None else None
        else:
            e, n, _up = self.frame.to_enu(fx.lat_deg, fx.lon_deg, fx.h_m)
            e, n = np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64)
            mt = None
        ok = np.isfinite(e) & np.isfinite(n)
        if np.count_nonzero(ok) < ok.size:
            # a position pyproj cannot place (never seen with valid lat/lon): left out, counted
            self.bad_positions += int(np.count_nonzero(~ok & used))
            fx, e, n, rank, used = fx.take(ok), e[ok], n[ok], rank[ok], used[ok]
            mt = None if mt is None else _take_match(mt, ok)
            if len(fx) == 0:
                return
        if self._path is not None:
            self._path.update(fx.t_ns, e, n, fx.speed_mps, fx.course_deg, rank, used, mt)
        if not np.count_nonzero(used):
            return
        if self._static is not None:
            si = used.nonzero()[0]
            us = fx.take(si)
            self._static.update(us.t_ns, e[si], n[si], us.speed_mps)
        last = len(used) - 1 - int(np.argmax(used[::-1]))
        self._last_e, self._last_n = float(e[last]), float(n[last])

    def _book(
        self, fx: FixArray
    ) -> tuple[npt.NDArray[np.int8], npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
        """Counts by quality, sequence gaps, time order and outliers of new fixes; returns
        their quality ranks (navtest.quality) and the masks of the fixes with a position that
        are not outliers, and of the used ones."""
        ranks = rank_of(fx.quality)
        counts = np.bincount(ranks, minlength=5).tolist()
        for name, r in _RANK_ORDER:
            self._by_q[name] += counts[r]
        seq = fx.seq
        if np.count_nonzero(seq >= 0) < seq.size:
            seq = seq[seq >= 0]
        if seq.size:
            gaps = int(np.add.reduce(np.maximum(seq[1:] - seq[:-1] - 1, 0)))
            if self._prev_seq is not None:
                gaps += max(int(seq[0]) - self._prev_seq - 1, 0)
            self.seq_gaps += gaps
            self._prev_seq = self._last_seq = int(seq[-1])
        # the streaming form cannot reorder: count fixes that go back in GNSS time (the live
        # evaluator and build_report sort first) so the report says the figures are suspect
        t = fx.t_ns
        back = int(np.count_nonzero(t[1:] < t[:-1]))
        if self._last_t_ns is not None and t[0] < self._last_t_ns:
            back += 1
        self.out_of_order += back
        self._last_t_ns = int(t[-1])
        lat, lon = fx.lat_deg, fx.lon_deg
        has_pos = has_position(ranks, lat, lon)
        valid = has_pos & (self.outliers.update(t, lat, lon, has_pos) == 0)
        used: npt.NDArray[np.bool_] = valid & (ranks >= self.min_rank)
        return ranks, valid, used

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
