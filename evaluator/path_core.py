"""The path core: streaming metrics of runs along planned paths (or of bare tracks), for any
number of runs at once.

`update_cores(cores, rows, counts)` adds the new fixes of several runs in one numpy pass over
all of them: the rows of run i are the next `counts[i]` rows of `rows`, its state is
`cores[i]`. The live evaluator hands it every rover due in a pass of its main loop (a few
fixes each: numpy costs per call, not per fix); an offline evaluation is a batch of one
(`PathCore.update`). Each figure has one implementation, the segmented one; the per-run
steps left are the ones with sequential state (the resampler's arc length, the sorted error
samples), each one call per run. The figures are defined in evaluator.metrics' doc and
docs/metrics.md.
"""

from __future__ import annotations

import copy
import math
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from evaluator.cloud import AbsAccumulator, CloudAccumulator, abs_add_many, cloud_add_many
from evaluator.kinematics import (
    MIN_STEP_M,
    Curvature,
    Resampler,
    StretchWindow,
    curvatures,
    resample_many,
    segments,
    stretch_windows,
    thin_many,
)
from evaluator.paths import Match, PathModel, bearing_deg, wrap_deg

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

#: receiver course over ground is ignored below this speed over ground (m/s): at a standstill
#: receivers report a course of noise (or hold the last one)
COG_MIN_SPEED_MPS = 0.01
#: speeds and bearings from positions are taken over at least this many seconds (s)
SPEED_WINDOW_S = 1.0
#: quality rank of rtk_fixed (navtest.quality.rank_of)
RANK_FIXED = 4
RANK_ORDER = (("rtk_fixed", 4), ("rtk_float", 3), ("dgps", 2), ("single", 1), ("invalid", 0))
NAME_OF_RANK = {r: name for name, r in RANK_ORDER}


def _f(x: float | None) -> float | None:
    """A JSON-safe float: None for None, NaN or infinity."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


class Rows(NamedTuple):
    """New fixes with a position of one or more runs, in GNSS-time order within each run:
    times (ns), ENU (m), SOG (m/s), COG (deg), quality rank (navtest.quality), whether each
    is used, and their match to the run's path (NaN rows for a run without a path)."""

    t_ns: I64
    east_m: F64
    north_m: F64
    speed_mps: F64
    course_deg: F64
    rank: npt.NDArray[np.int8]
    used: npt.NDArray[np.bool_]
    error_m: F64
    tangent_deg: F64
    s_m: F64

    def take(self, sel: Any) -> Rows:
        return Rows(*(a[sel] for a in self))


class PathCore:
    """Streaming metrics of a run along a planned path (or of a bare track when model is
    None).

    Fed the run's fixes that have a position and are not outliers, each marked used (at or
    above the quality threshold) or not: T, P_L (with its bridged part) and the availability
    figures span all of them; speeds, curvature, the cloud models and the distribution use
    the used ones; the per-quality errors each quality's own fixes."""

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
        self._prev: tuple[float, float, int, float, bool, bool] | None = None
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
        self._kept_last: tuple[float, float] | None = None
        self.curv_points = 0
        self.curv_rs = Curvature(MIN_STEP_M)
        self.resampler = Resampler(resample_m)
        self.err = CloudAccumulator()
        self.err_abs = AbsAccumulator()
        self.by_q: dict[int, AbsAccumulator] = {}
        #: the quality whose per-quality figures are `err_abs` itself (see `update_cores`)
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
        """Add fixes with a position of this run (`update_cores` of one); `match` is their
        match to the path (`model.match(e, n)`), computed here when None."""
        m = int(t_ns.size)
        if m == 0:
            return
        if self.model is not None and match is None:
            match = self.model.match(e, n)
        if match is None:
            match = Match(np.full(m, np.nan), np.full(m, np.nan), np.full(m, np.nan))
        rows = Rows(t_ns, e, n, sog, cog, rank, used, match.error_m, match.tangent_deg, match.s_m)
        update_cores([self], rows, [m])

    def heading_source(self) -> str | None:
        """'receiver', 'positions', 'mixed', or None without heading samples."""
        r, p = self.n_head_receiver, self.n_head_positions
        if r + p == 0:
            return None
        if p == 0:
            return "receiver"
        return "positions" if r == 0 else "mixed"

    def result(self, bin_width_m: float | None) -> dict[str, Any]:
        """The metric part of a run report item (see evaluator.metrics' doc)."""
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
            byq[NAME_OF_RANK[r]] = {k: st[k] for k in ("n", "mean_abs", "rms", "p95_abs", "max")}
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


def _after(x: npt.NDArray[Any], firsts: list[Any], starts: I64) -> npt.NDArray[Any]:
    """The row before each row of `x`: the previous row, or at the start of a run the value
    given for it (`firsts`)."""
    p = np.empty_like(x)
    p[1:] = x[:-1]
    p[starts] = firsts
    return p


def update_cores(cores: list[PathCore], rows: Rows, counts: list[int]) -> None:
    """Add the new fixes of several runs (`rows`: run i's are the next `counts[i]` >= 1
    rows; see module doc)."""
    t, e, n, sog, _cog, rank, used = rows[:7]
    starts, ends = segments(counts)
    st_l, en_l = starts.tolist(), ends.tolist()
    fixed = rank >= RANK_FIXED
    # ---- T, P_L over every fix with a position: each fix after the one before it (a run's
    # first after itself: a step of 0 m in 0 s)
    firsts = [c._prev is None for c in cores]
    e0, n0, t0 = e[starts].tolist(), n[starts].tolist(), t[starts].tolist()
    v0, u0 = sog[starts].tolist(), used[starts].tolist()
    prev = [
        c._prev if c._prev is not None else (e0[i], n0[i], t0[i], v0[i], u0[i], False)
        for i, c in enumerate(cores)
    ]
    pe = _after(e, [p[0] for p in prev], starts)
    pn = _after(n, [p[1] for p in prev], starts)
    pt = _after(t, [p[2] for p in prev], starts)
    pv = _after(sog, [p[3] for p in prev], starts)
    pu = _after(used, [p[4] for p in prev], starts)
    pf = _after(fixed, [p[5] for p in prev], starts)
    step = np.hypot(e - pe, n - pn)
    dt_ns = t - pt
    both = used & pu
    # a step touching an unused fix: the receiver speeds' trapezoid where it has them
    bi = np.flatnonzero(~both)
    bridge = np.zeros(t.size)
    if bi.size:
        trap = 0.5 * (sog[bi] + pv[bi]) * (dt_ns[bi] * 1e-9)
        bridge[bi] = np.where(np.isfinite(trap), trap, step[bi])
        step[bi] = bridge[bi]
    length = np.add.reduceat(step, starts).tolist()
    bridged = np.add.reduceat(bridge, starts).tolist()
    # receiver speeds over the same fixes as T and P_L (a speed over ground does not depend
    # on the RTK solution): P_L / T lies between their min and max up to the lengthening of
    # P_L by position noise (docs/metrics.md)
    fin = np.isfinite(sog)
    n_fin = np.add.reduceat(fin.view(np.int8), starts, dtype=np.int64).tolist()
    smax = np.fmax.reduceat(sog, starts).tolist()
    smin = np.fmin.reduceat(sog, starts).tolist()
    # ---- availability (every fix with a position); the time from a fixed fix to the next
    fixed_ns = np.add.reduceat(np.where(pf, dt_ns, 0), starts).tolist()
    # each run's first fixed fix, if it has one (between its start and end)
    fi = np.flatnonzero(fixed)
    ff_l = fi[np.minimum(fi.searchsorted(starts), fi.size - 1)].tolist() if fi.size else []
    n_used = np.add.reduceat(used.view(np.int8), starts, dtype=np.int64).tolist()
    rmin = np.minimum.reduceat(rank, starts).tolist()
    rmax = np.maximum.reduceat(rank, starts).tolist()
    t_last = t[ends - 1].tolist()
    for i, c in enumerate(cores):
        m = counts[i]
        if firsts[i]:
            c.t_first_ns = t0[i]
        c.length_m += length[i]
        c.length_bridged_m += bridged[i]
        c.n_pos += m
        c.t_last_ns = t_last[i]
        if n_fin[i] < m:
            c.sog_all = False
        if n_fin[i]:
            c.sog_max = max(c.sog_max, smax[i])
            c.sog_min = min(c.sog_min, smin[i])
        c._fixed_ns += fixed_ns[i]
        if c._t_first_fixed is None and ff_l and st_l[i] <= ff_l[i] < en_l[i]:
            c._t_first_fixed = int(t[ff_l[i]])
    change = np.flatnonzero(fixed != pf)
    if change.size:
        who = np.searchsorted(ends, change, side="right").tolist()
        for i, ci, fx_i, t_i in zip(
            change.tolist(), who, fixed[change].tolist(), t[change].tolist(), strict=True
        ):
            if firsts[ci] and i == st_l[ci]:
                continue  # the run's first fix changes nothing
            c = cores[ci]
            if fx_i:
                if c._loss_t is not None:
                    c.refix_s.append((t_i - c._loss_t) * 1e-9)
                c._loss_t = None
            else:  # the fix before was rtk_fixed: a loss begins
                c._loss_t = t_i
    # ---- errors of every fix by quality
    err = rows.error_m
    for i, c in enumerate(cores):
        if c.model is None:
            continue
        m = counts[i]
        r0 = rmin[i]
        one = r0 == rmax[i]
        all_used = n_used[i] == m
        if (
            one
            and all_used
            and c._byq_shared in (None, r0)
            and not (c._byq_shared is None and c.n_pos > m)
        ):
            # every fix so far used and of one quality: its figures are error_m's own
            # (`err_abs`), shared until another quality or an unused fix comes
            c._byq_shared = r0
            continue
        if c._byq_shared is not None:
            c.by_q[c._byq_shared] = copy.deepcopy(c.err_abs)
            c._byq_shared = None
        ei = err[st_l[i] : en_l[i]]
        ri = rank[st_l[i] : en_l[i]]
        for r in [r0] if one else np.unique(ri).tolist():
            acc = c.by_q.get(r)
            if acc is None:
                acc = c.by_q[r] = AbsAccumulator()
            acc.add(ei if one else ei[ri == r])
    # ---- the used fixes; a stretch of them ends at an unused one, and where GNSS time
    # goes back (a window needs time order)
    ui = np.flatnonzero(used)
    if ui.size:
        su = np.searchsorted(ends, ui, side="right")
        tu = t[ui]
        brk = np.empty(ui.size, dtype=bool)
        brk[0] = True
        np.less(tu[1:], tu[:-1], out=brk[1:])
        brk[1:] |= (ui[1:] - ui[:-1]) > 1
        head = np.empty(ui.size, dtype=bool)
        head[0] = True
        np.not_equal(su[1:], su[:-1], out=head[1:])
        fj = np.flatnonzero(head)
        for j, ci, u_j, t_j in zip(
            fj.tolist(), su[fj].tolist(), ui[fj].tolist(), tu[fj].tolist(), strict=True
        ):
            c = cores[ci]
            brk[j] = (
                c._gap
                or u_j > st_l[ci]
                or (c.t_last_used_ns is not None and t_j < c.t_last_used_ns)
            )
        last_u = ui[np.append(fj[1:] - 1, ui.size - 1)].tolist()
        active = su[fj].tolist()
        _use(
            [cores[ci] for ci in active],
            rows if ui.size == t.size else rows.take(ui),
            brk,
            [n_used[ci] for ci in active],
        )
        for ci, lu in zip(active, last_u, strict=True):
            cores[ci]._gap = lu < en_l[ci] - 1
    e1, n1, t1 = e[ends - 1].tolist(), n[ends - 1].tolist(), t_last
    v1, u1, f1 = sog[ends - 1].tolist(), used[ends - 1].tolist(), fixed[ends - 1].tolist()
    for i, c in enumerate(cores):
        if n_used[i] == 0:
            c._gap = True
        c._prev = (e1[i], n1[i], t1[i], v1[i], u1[i], f1[i])


def _use(cores: list[PathCore], rows: Rows, brk: npt.NDArray[np.bool_], counts: list[int]) -> None:
    """The used fixes of several runs (counts[i] >= 1 each), `brk[i]` where a stretch
    begins."""
    t, e, n, sog, cog = rows[:5]
    starts, ends = segments(counts)
    # speeds and bearings from positions over the window
    de, dn, dt_s, ok = stretch_windows([c._window for c in cores], t, e, n, brk, counts)
    disp = np.hypot(de, dn)
    okv = ok & (dt_s > 0)
    v = np.where(okv, disp / np.where(okv, dt_s, 1.0), np.nan)
    vmax = np.fmax.reduceat(v, starts).tolist()
    vmin = np.fmin.reduceat(v, starts).tolist()
    # raw curvature on the track thinned by distance from the previous kept point
    keep, kept_last = thin_many([c._kept_last for c in cores], e, n, counts, MIN_STEP_M)
    n_keep = np.add.reduceat(keep.view(np.int8), starts, dtype=np.int64).tolist()
    all_kept = sum(n_keep) == e.size
    curvatures(
        [c.curv for c in cores], e if all_kept else e[keep], n if all_kept else n[keep], n_keep
    )
    # the resampled track (one arc length per run, continued exactly across updates)
    rx, ry, n_rs = resample_many([c.resampler for c in cores], e, n, counts)
    curvatures([c.curv_rs for c in cores], rx, ry, n_rs)
    # course: receiver COG while moving, else the bearing over the speed window (a NaN speed
    # is not below the threshold: its course counts)
    use_cog = np.isfinite(cog) & ~(sog < COG_MIN_SPEED_MPS)
    course = np.where(use_cog, cog, np.nan)
    bi = np.flatnonzero(~use_cog & ok & (disp >= MIN_STEP_M))
    if bi.size:
        course[bi] = bearing_deg(de[bi], dn[bi])
    okc = np.isfinite(course)
    dev = wrap_deg(course - rows.tangent_deg)
    n_cog = np.add.reduceat(use_cog.view(np.int8), starts, dtype=np.int64).tolist()
    n_posc = np.add.reduceat((okc & ~use_cog).view(np.int8), starts, dtype=np.int64).tolist()
    n_okc = np.add.reduceat(okc.view(np.int8), starts, dtype=np.int64).tolist()
    last_err = rows.error_m[ends - 1].tolist()
    last_s = rows.s_m[ends - 1].tolist()
    t_last = t[ends - 1].tolist()
    # the errors and heading errors of the runs along a path, into their accumulators
    matched = [c.model is not None for c in cores]
    err, okh = rows.error_m, okc
    if not all(matched):
        on_path = np.asarray(matched).repeat(counts)
        err, okh = err[on_path], okc & on_path
    pc = [c for c, m in zip(cores, matched, strict=True) if m]
    m_counts = [k for k, m in zip(counts, matched, strict=True) if m]
    cloud_add_many([c.err for c in pc], err, m_counts)
    abs_add_many([c.err_abs for c in pc], err, m_counts)
    h_counts = [k for k, m in zip(n_okc, matched, strict=True) if m]
    cloud_add_many([c.head for c in pc], dev[okh], h_counts)
    for i, c in enumerate(cores):
        if n_keep[i]:
            c.curv_points += n_keep[i]
        c._kept_last = kept_last[i]
        if not math.isnan(vmax[i]):
            c.pos_max = max(c.pos_max, vmax[i])
            c.pos_min = min(c.pos_min, vmin[i])
        if matched[i]:
            c.n_head_positions += n_posc[i]
            c.n_head_receiver += n_cog[i]
            c.last_error_m = last_err[i]
            c.last_s_m = last_s[i]
        c.n_used += counts[i]
        c.t_last_used_ns = t_last[i]
