"""Run metrics of METRICS.md: one definition, batch (`evaluate_run`) and streaming
(`RunAccumulator`).

`evaluate_run(fixes, rover, trial)` is exactly `RunAccumulator(rover, trial)` fed all the
fixes at once; feeding them in any chunks (down to one fix) gives the same report up to
floating-point summation order (~1e-12 relative), which a property test checks. Each fix is
processed once (vectorised per chunk, with a few carried points); the cloud-model samples sit
in sorted runs so a snapshot costs O(log^2 n), not a pass over the history.

Per run of a path rover (all in the trial ENU frame, metres, seconds, degrees):
- used fixes: quality rank >= trial.min_quality, finite lat/lon;
- length_m: sum of horizontal distances between consecutive used fixes;
- duration_s: GNSS time of the last used fix minus the first;
- speeds: receiver speed over ground when every used fix has it, else distance / time between
  consecutive used fixes; max and min over the used fixes; avg = length_m / duration_s;
- curvature_energy: mean k^2 of three-point curvature over consecutive used fixes, skipping
  points closer than MIN_STEP_M; curvature_energy_resampled: the same on the track resampled
  every `resample_m` metres of arc length;
- error_m: signed error to the planned path (see evaluator.paths) with max |e|, mean |e| and
  the cloud model Ex, En, He; distribution: 9 bins + 2 tails;
- heading_error_deg: course (receiver course over ground when the fix has it and is moving,
  else the bearing from the previous used fix) minus the path tangent at the matched point,
  wrapped to (-180, 180].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from evaluator.cloud import CloudAccumulator
from evaluator.kinematics import FEW, MIN_STEP_M, Curvature, Resampler
from evaluator.outliers import OutlierFilter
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
#: pending fixes are processed in one vectorised pass once this many have queued up
_PENDING_MAX = 4096

SCHEMA = "navtest.report/1"
_RANK_ORDER = (("rtk_fixed", 4), ("rtk_float", 3), ("dgps", 2), ("single", 1), ("invalid", 0))
_NAME_OF_RANK = {r: name for name, r in _RANK_ORDER}
#: rank of each GGA code, as navtest.quality.rank_of (index = code), for the few-fix path
_RANK_OF_CODE: tuple[int, ...] = tuple(int(r) for r in rank_of(np.arange(10)))


#: `RunAccumulator._flush`'s mask when every fix is used (never indexed with)
_ALL: npt.NDArray[np.bool_] = np.ones(0, dtype=bool)


def _take_match(mt: Match, sel: npt.NDArray[np.bool_]) -> Match:
    return Match(mt.error_m[sel], mt.tangent_deg[sel], mt.s_m[sel])


def _f(x: float | None) -> float | None:
    """A JSON-safe float: None for None, NaN or infinity."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


#: a chunk of fixes waiting in `RunAccumulator._pending`: columns and (east_m, north_m,
#: match) when the caller located them; or a list of row tuples and (east list, north list,
#: match) (`RunAccumulator.update_rows`)
_Pending = tuple[Any, Any]


def _as_columns(p: _Pending) -> tuple[FixArray, tuple[F64, F64, Match | None] | None]:
    """A pending chunk as columns (rows -> FixArray, ENU lists -> arrays)."""
    rows, loc = p
    if type(rows) is not list:
        return p
    e_l, n_l, mt = loc
    return FixArray.from_values(list(zip(*rows, strict=False))), (
        np.array(e_l, dtype=np.float64),
        np.array(n_l, dtype=np.float64),
        mt,
    )


class PathCore:
    """Streaming metrics of a run along a planned path (or of a bare track when path is None)."""

    def __init__(self, model: PathModel | None, resample_m: float) -> None:
        self.model = model
        self.resample_m = resample_m
        self.n_used = 0
        self.t_first_ns: int | None = None
        self.t_last_ns: int | None = None
        self._last_e = math.nan
        self._last_n = math.nan
        self.length_m = 0.0
        self.sog_all = True
        self.sog_max = -math.inf
        self.sog_min = math.inf
        self.pos_max = -math.inf
        self.pos_min = math.inf
        self.curv = Curvature(MIN_STEP_M)
        self.curv_rs = Curvature(MIN_STEP_M)
        self.resampler = Resampler(resample_m)
        self.err = CloudAccumulator()
        self.head = CloudAccumulator()
        self.n_head_receiver = 0
        self.n_head_positions = 0
        self.last_error_m: float | None = None
        self.last_s_m: float | None = None

    def update(
        self, t_ns: I64, e: F64, n: F64, sog: F64, cog: F64, match: Match | None = None
    ) -> None:
        """Add used fixes in GNSS-time order: times (ns), ENU (m), SOG (m/s), COG (deg), and
        optionally their match to the path (`model.match(e, n)`, when the caller has it)."""
        m = int(t_ns.size)
        if m == 0:
            return
        if m <= FEW:
            mt_few = None
            if self.model is not None:
                mt_few = match if match is not None else self.model.match(e, n)
            self._update_few(
                t_ns.tolist(), e.tolist(), n.tolist(), sog.tolist(), cog.tolist(), mt_few
            )
            return
        first = self.n_used == 0
        if first:
            self.t_first_ns = int(t_ns[0])
            pe = np.concatenate([[e[0]], e])
            pn = np.concatenate([[n[0]], n])
            pt = np.concatenate([[t_ns[0]], t_ns])
        else:
            assert self.t_last_ns is not None
            pe = np.concatenate([[self._last_e], e])
            pn = np.concatenate([[self._last_n], n])
            pt = np.concatenate([[self.t_last_ns], t_ns])
        de, dn = (pe[1:] - pe[:-1]), (pn[1:] - pn[:-1])
        step = np.hypot(de, dn)
        dt_s = (pt[1:] - pt[:-1]).astype(np.float64) * 1e-9
        has_prev = np.ones(m, dtype=bool)
        if first:
            has_prev[0] = False
        # the first fix's step is 0 (it is paired with itself), so the sum needs no mask
        self.length_m += float(step.sum())
        # speeds from positions: pairs of consecutive used fixes with a positive time step
        okv = has_prev & (dt_s > 0)
        if okv.any():
            v = step[okv] / dt_s[okv]
            self.pos_max = max(self.pos_max, float(v.max()))
            self.pos_min = min(self.pos_min, float(v.min()))
        fin = np.isfinite(sog)
        n_fin = int(np.count_nonzero(fin))
        if n_fin < m:
            self.sog_all = False
        if n_fin:
            sf = sog if n_fin == m else sog[fin]
            self.sog_max = max(self.sog_max, float(sf.max()))
            self.sog_min = min(self.sog_min, float(sf.min()))
        # curvature on the thinned track, and on the resampled one
        keep = (step >= MIN_STEP_M) | ~has_prev
        self.curv.update(e[keep], n[keep])
        rx, ry = self.resampler.update(e, n)
        self.curv_rs.update(rx, ry)
        if self.model is not None:
            mt = match if match is not None else self.model.match(e, n)
            self.err.add(mt.error_m)
            # course: receiver COG while moving, else the bearing from the previous used fix
            use_cog = np.isfinite(cog) & ~(np.isfinite(sog) & (sog < COG_MIN_SPEED_MPS))
            pos_ok = has_prev & (step >= MIN_STEP_M)
            course = np.where(use_cog, cog, np.where(pos_ok, bearing_deg(de, dn), np.nan))
            ok = np.isfinite(course)
            self.n_head_receiver += int(np.count_nonzero(use_cog))
            self.n_head_positions += int(np.count_nonzero(ok & ~use_cog))
            self.head.add(wrap_deg(course[ok] - mt.tangent_deg[ok]))
            self.last_error_m = float(mt.error_m[-1])
            self.last_s_m = float(mt.s_m[-1])
        self.n_used += m
        self.t_last_ns = int(t_ns[-1])
        self._last_e, self._last_n = float(e[-1]), float(n[-1])

    def _update_few(
        self,
        t_ns: Sequence[int],
        e: Sequence[float],
        n: Sequence[float],
        sog: Sequence[float],
        cog: Sequence[float],
        mt: Match | None,
    ) -> None:
        """`update` for a few fixes, in plain Python floats: the same per-fix definitions as
        the vectorised pass above (numpy's per-call overhead would dominate the arithmetic;
        the property tests feed single fixes and compare with the batch form). One loop
        does the steps, speeds, the thinned track's curvature (`Curvature.update_floats`'s
        triples and formula, inline: the same sums in the same order) and the course."""
        m = len(t_ns)
        first = self.n_used == 0
        if first:
            self.t_first_ns = t_ns[0]
            pe, pn, pt = e[0], n[0], t_ns[0]
        else:
            assert self.t_last_ns is not None
            pe, pn, pt = self._last_e, self._last_n, self.t_last_ns
        hyp = math.hypot
        isfin = math.isfinite
        # the thinned track's last two kept points, a then b (n_kept of them so far)
        cv = self.curv
        lim = cv.min_step_m
        n_kept = len(cv._kx)
        ax = ay = bx = by = 0.0
        if n_kept >= 2:
            ax, bx = cv._kx
            ay, by = cv._ky
        elif n_kept == 1:
            bx, by = cv._kx[0], cv._ky[0]
        k2, k_n = cv.sum_k2, cv.n
        pos_max, pos_min = self.pos_max, self.pos_min
        sog_max, sog_min, sog_all = self.sog_max, self.sog_min, self.sog_all
        on_path = self.model is not None and mt is not None
        tan: list[float] = mt.tangent_deg.tolist() if on_path and mt is not None else []
        head: list[float] = []
        n_rx = n_pos = 0
        length = 0.0
        for i in range(m):
            ei, ni, ti = e[i], n[i], t_ns[i]
            de, dn = ei - pe, ni - pn
            step = hyp(de, dn)
            length += step
            has_prev = i > 0 or not first
            if has_prev:
                dt_s = float(ti - pt) * 1e-9
                if dt_s > 0:
                    v = step / dt_s
                    if v > pos_max:
                        pos_max = v
                    if v < pos_min:
                        pos_min = v
            moved = has_prev and step >= MIN_STEP_M
            if moved or not has_prev:  # a kept point: the triple (a, b, this one)
                if n_kept >= 2:
                    ab = hyp(bx - ax, by - ay)
                    bc = hyp(ei - bx, ni - by)
                    ac = hyp(ei - ax, ni - ay)
                    if ab >= lim and bc >= lim and ac > 0:
                        k = 2.0 * ((bx - ax) * (ni - by) - (by - ay) * (ei - bx)) / (ab * bc * ac)
                        k2 += k * k
                        k_n += 1
                else:
                    n_kept += 1
                ax, ay, bx, by = bx, by, ei, ni
            sg = sog[i]
            if isfin(sg):
                if sg > sog_max:
                    sog_max = sg
                if sg < sog_min:
                    sog_min = sg
            else:
                sog_all = False
            if on_path:
                # course: receiver COG while moving, else the bearing from the previous fix
                c = cog[i]
                if isfin(c) and not (isfin(sg) and sg < COG_MIN_SPEED_MPS):
                    n_rx += 1
                elif moved:
                    b = math.degrees(math.atan2(de, dn))
                    c = b + 360.0 if b < 0.0 else b
                    n_pos += 1
                else:
                    c = math.nan
                if c == c:
                    x = c - tan[i]
                    head.append(x - 360.0 * math.ceil((x - 180.0) / 360.0))
            pe, pn, pt = ei, ni, ti
        self.length_m += length
        self.pos_max, self.pos_min = pos_max, pos_min
        self.sog_max, self.sog_min, self.sog_all = sog_max, sog_min, sog_all
        cv.sum_k2, cv.n = k2, k_n
        if n_kept >= 2:
            cv._kx, cv._ky = [ax, bx], [ay, by]
        elif n_kept == 1:
            cv._kx, cv._ky = [bx], [by]
        rx, ry = self.resampler.update_floats(e, n)
        if rx:
            self.curv_rs.update_floats(rx, ry)
        if on_path and mt is not None:
            err = mt.error_m.tolist()
            self.err.add_floats(err)
            self.n_head_receiver += n_rx
            self.n_head_positions += n_pos
            self.head.add_floats(head)
            self.last_error_m = err[-1]
            self.last_s_m = float(mt.s_m[-1])
        self.n_used += m
        self.t_last_ns = t_ns[-1]
        self._last_e, self._last_n = e[-1], n[-1]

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
        receiver = self.n_used > 0 and self.sog_all
        vmax, vmin = (self.sog_max, self.sog_min) if receiver else (self.pos_max, self.pos_min)
        avg = self.length_m / duration if duration else None
        speed_mps = {"max": _f(vmax), "min": _f(vmin), "avg": _f(avg)}
        speed_kmh = {k: (None if v is None else v * 3.6) for k, v in speed_mps.items()}
        out: dict[str, Any] = {
            "t_start_ns": self.t_first_ns,
            "t_end_ns": self.t_last_ns,
            "speed_source": "receiver" if receiver else "positions",
            "heading_source": self.heading_source(),
            "duration_s": duration,
            "length_m": self.length_m,
            "speed_kmh": speed_kmh,
            "speed_mps": speed_mps,
            "curvature_energy": self.curv.energy(),
            "curvature_energy_resampled": self.curv_rs.energy(),
            "curvature_resample_m": self.resample_m,
        }
        es = self.err.stats()
        out["error_m"] = {
            "n": es["n"],
            "max": es["max_abs"],
            "mean_abs": es["mean_abs"],
            "ex": es["ex"],
            "en": es["en"],
            "he": es["he"],
            "he_clamped": es["he_clamped"],
        }
        hs = self.head.stats()
        out["heading_error_deg"] = {
            "n": hs["n"],
            "max_abs": hs["max_abs"],
            "mean_abs": hs["mean_abs"],
            "ex": hs["ex"],
            "en": hs["en"],
            "he": hs["he"],
            "he_clamped": hs["he_clamped"],
        }
        out["distribution"] = self.err.distribution(bin_width_m)
        return out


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
        #: fixes given and not yet processed: columns (with the caller's ENU and match, or
        #: None), or row tuples with their ENU as lists (`update_rows`)
        self._pending: list[_Pending] = []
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
            self._pending.append((fixes, (east_m, north_m, match)))
        else:
            self._pending.append((fixes, None))
        self._n_pending += len(fixes)
        if self._n_pending >= _PENDING_MAX:
            self._flush()

    def update_rows(
        self,
        rows: list[tuple[Any, ...]],
        east_m: list[float],
        north_m: list[float],
        match: Match | None,
    ) -> None:
        """`update` for fixes as row tuples (FixArray's columns in order; anything after
        them is ignored) with their ENU (m) as lists and their path match (None without a
        path), as the live evaluator has them. A few at a time stay plain Python values all
        the way (no columns built for them); otherwise they become columns when flushed."""
        if not rows:
            return
        self._pending.append((rows, (east_m, north_m, match)))
        self._n_pending += len(rows)
        if self._n_pending >= _PENDING_MAX:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        pend = self._pending
        self._pending = []
        self._n_pending = 0
        if len(pend) == 1 and type(pend[0][0]) is list and len(pend[0][0]) <= FEW:
            self._flush_rows(*pend[0])
            return
        pend = [_as_columns(p) for p in pend]
        if len(pend) == 1:
            fx, loc = pend[0]
        else:
            fx = FixArray.concat([p[0] for p in pend])
            loc = None
            if all(p[1] is not None for p in pend):
                locs = [p[1] for p in pend if p[1] is not None]
                e_c = np.concatenate([x[0] for x in locs])
                n_c = np.concatenate([x[1] for x in locs])
                mts = [x[2] for x in locs]
                mt_c = None
                if all(x is not None for x in mts):
                    mt_c = Match(
                        np.concatenate([x.error_m for x in mts if x is not None]),
                        np.concatenate([x.tangent_deg for x in mts if x is not None]),
                        np.concatenate([x.s_m for x in mts if x is not None]),
                    )
                loc = (e_c, n_c, mt_c)
        k = len(fx)
        self.total += k
        if k <= FEW:
            used_l = self._book_few(fx)
            n_used = sum(used_l)
            # (the mask as an array only when it selects: numpy costs per call)
            used = _ALL if n_used == k else np.asarray(used_l, dtype=bool)
        else:
            used = self._book(fx)
            n_used = int(np.count_nonzero(used))
        self._use(fx, loc, used, n_used)

    def _flush_rows(self, rows: list[tuple[Any, ...]], loc: Any) -> None:
        """`_flush` of one `update_rows` chunk of a few fixes. When every one is used, has a
        finite position and (on a path) its match, and the rover is a path or track rover,
        in plain Python values, the columns never built; otherwise as columns (`_use`)."""
        cols = list(zip(*rows, strict=False))
        t_l = cols[0]
        k = len(rows)
        self.total += k
        used_l = self._book_lists(t_l, cols[4], cols[11], cols[1], cols[2])
        n_used = sum(used_l)
        e_l, n_l, mt = loc
        c = self._path
        if (
            n_used == k
            and c is not None
            and (mt is not None or self.model is None)
            and all(map(math.isfinite, e_l))
            and all(map(math.isfinite, n_l))
        ):
            c._update_few(t_l, e_l, n_l, cols[8], cols[9], mt if self.model is not None else None)
            self._last_e, self._last_n = e_l[-1], n_l[-1]
            return
        fx, loc_c = _as_columns((rows, loc))
        self._use(fx, loc_c, _ALL if n_used == k else np.asarray(used_l, dtype=bool), n_used)

    def _use(
        self,
        fx: FixArray,
        loc: tuple[F64, F64, Match | None] | None,
        used: npt.NDArray[np.bool_],
        n_used: int,
    ) -> None:
        """The used fixes of a booked chunk (`used`: their mask, `_ALL` when every one is)
        into the path or static core."""
        if n_used == 0:
            return
        every = n_used == len(fx)
        u = fx if every else fx.take(used)
        mt: Match | None = None
        if loc is not None:
            e, n = (loc[0], loc[1]) if every else (loc[0][used], loc[1][used])
            if loc[2] is not None and self.model is not None:
                mt = loc[2] if every else _take_match(loc[2], used)
        else:
            e, n, _up = self.frame.to_enu(u.lat_deg, u.lon_deg, u.h_m)
            e, n = np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64)
        if n_used <= FEW:
            finite = all(map(math.isfinite, e.tolist())) and all(map(math.isfinite, n.tolist()))
        else:
            finite = bool(np.isfinite(e).all() and np.isfinite(n).all())
        if not finite:
            # a position pyproj cannot place (never seen with valid lat/lon): left out, counted
            ok = np.isfinite(e) & np.isfinite(n)
            self.bad_positions += int(np.count_nonzero(~ok))
            u, e, n = u.take(ok), e[ok], n[ok]
            mt = None if mt is None else _take_match(mt, ok)
            if len(u) == 0:
                return
        if self._path is not None:
            self._path.update(u.t_ns, e, n, u.speed_mps, u.course_deg, mt)
        if self._static is not None:
            self._static.update(u.t_ns, e, n, u.speed_mps)
        self._last_e, self._last_n = float(e[-1]), float(n[-1])

    def _book(self, fx: FixArray) -> npt.NDArray[np.bool_]:
        """Counts by quality, sequence gaps and time order of new fixes; returns the used mask."""
        ranks = rank_of(fx.quality)
        counts = np.bincount(ranks, minlength=5).tolist()
        for name, r in _RANK_ORDER:
            self._by_q[name] += counts[r]
        seq = fx.seq[fx.seq >= 0]
        if seq.size:
            chain = np.concatenate([[self._prev_seq], seq]) if self._prev_seq is not None else seq
            self.seq_gaps += int(np.sum(np.maximum((chain[1:] - chain[:-1]) - 1, 0)))
            self._prev_seq = int(seq[-1])
            self._last_seq = int(seq[-1])
        # the streaming form cannot reorder: count fixes that go back in GNSS time (the live
        # evaluator and build_report sort first) so the report says the figures are suspect
        t = fx.t_ns
        back = int(np.count_nonzero(t[1:] < t[:-1]))
        if self._last_t_ns is not None and t[0] < self._last_t_ns:
            back += 1
        self.out_of_order += back
        self._last_t_ns = int(t[-1])
        lat, lon = fx.lat_deg, fx.lon_deg
        has_pos = (ranks >= 1) & (np.abs(lat) <= 90.0) & (lon >= -180.0) & (lon <= 360.0)
        fine = self.outliers.update(t, lat, lon, has_pos) == 0
        used: npt.NDArray[np.bool_] = has_pos & fine & (ranks >= self.min_rank)
        return used

    def _book_few(self, fx: FixArray) -> list[bool]:
        """`_book` for a few fixes, in plain Python (same counts, same used rule)."""
        return self._book_lists(
            fx.t_ns.tolist(),
            fx.quality.tolist(),
            fx.seq.tolist(),
            fx.lat_deg.tolist(),
            fx.lon_deg.tolist(),
        )

    def _book_lists(
        self,
        t_ns: Sequence[int],
        quality: Sequence[int],
        seq: Sequence[int],
        lat_deg: Sequence[float],
        lon_deg: Sequence[float],
    ) -> list[bool]:
        """`_book_few` on plain values, column by column."""
        by_q = self._by_q
        min_rank = self.min_rank
        used: list[bool] = []
        last_t = self._last_t_ns
        prev_seq = self._prev_seq
        judge = self.outliers.update_lists
        for t, q, sq, lat, lon in zip(t_ns, quality, seq, lat_deg, lon_deg, strict=True):
            r = _RANK_OF_CODE[q] if 0 <= q < len(_RANK_OF_CODE) else 0
            by_q[_NAME_OF_RANK[r]] += 1
            if sq >= 0:
                if prev_seq is not None and sq - prev_seq > 1:
                    self.seq_gaps += sq - prev_seq - 1
                prev_seq = sq
                self._last_seq = sq
            if last_t is not None and t < last_t:
                self.out_of_order += 1
            last_t = t
            has_pos = r >= 1 and abs(lat) <= 90.0 and -180.0 <= lon <= 360.0
            used.append(has_pos and judge((t,), (lat,), (lon,))[0] == 0 and r >= min_rank)
        self._prev_seq = prev_seq
        self._last_t_ns = last_t
        return used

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
