"""The normal cloud model (backward cloud generator) and the error distribution table.

Batch and streaming share one definition: a `CloudAccumulator` holds the samples as a
log-structured set of sorted numpy runs with prefix sums (like an LSM tree), so that
sum |x - m| for any m (the exact En about a moving Ex) and histogram counts for any edges are
O(log^2 n) queries, and adding k samples costs O(k log n) amortised. The batch function
`cloud_model(x)` is the accumulator fed once.

Formulas (METRICS.md): Ex = mean(x); En = sqrt(pi/2) * mean|x - Ex|;
S^2 = sum((x - Ex)^2) / (n - 1); He = sqrt(S^2 - En^2), reported as 0 with
`he_clamped = True` when S^2 < En^2; every figure None (JSON null) when n < 2.
"""

from __future__ import annotations

import bisect
import functools
import itertools
import math
from typing import Any

import numpy as np
import numpy.typing as npt

from evaluator.kinematics import segments

F64 = npt.NDArray[np.float64]
SQRT_HALF_PI = math.sqrt(math.pi / 2.0)
#: the 1-2-5 series used for automatic bin widths
_SERIES = (1, 2, 5)
#: smallest automatic bin width (m): below a millimetre the table says nothing useful
MIN_AUTO_BIN_M = 0.001
#: runs up to this size absorb new samples directly (re-sorting a few thousand is ~10 us)
_SMALL_RUN = 2048
#: samples kept as a sorted Python list before they join the numpy runs
_TAIL_MAX = 256
#: each SortedSamples' tail and small-run sizes are spread over +-25 % of the above, or rovers
#: started together all merge in one live step (test_sorted_samples_fed_in_step_do_not_merge_*)
_INSTANCES = itertools.count()
_GOLDEN = 0.6180339887498949


def spread_fraction(k: int) -> float:
    """A number in [0, 1) for the k-th instance of something, spread evenly over any number of
    instances (the golden-ratio sequence)."""
    return (k * _GOLDEN) % 1.0


def spread_factor(k: int) -> float:
    """A factor in [0.75, 1.25) for the k-th instance of something, spread evenly over any
    number of instances (`spread_fraction`): sizes that trigger merges, scaled by it, make
    instances fed in step merge at different moments."""
    return 0.75 + 0.5 * spread_fraction(k)


class SortedSamples:
    """A multiset of floats as sorted runs of roughly doubling sizes, each with prefix sums,
    plus a small sorted tail of plain Python floats.

    The tail takes samples that come a few at a time (the live service adds 1-5 per update):
    inserting into a short list and querying it in Python costs a few microseconds, where a
    numpy re-sort + prefix sum of a run costs tens. It is folded into the runs once it holds
    about `_TAIL_MAX` samples, and large additions go straight to the runs. The exact tail and
    small-run sizes differ per instance (see `_INSTANCES`) so that many accumulators fed in
    step do not all merge at once; query results do not depend on them.
    """

    __slots__ = ("_at", "_lin", "_merged", "_prefix", "_runs", "_small_run", "_tail",
                 "_tail_lo", "_tail_lo_n", "_tail_m", "_tail_max", "_tail_sum", "n")  # fmt: skip

    def __init__(self) -> None:
        self._runs: list[F64] = []
        self._prefix: list[F64] = []
        #: per run, the index `sum_abs_dev` last found for its m: the mean moves little
        #: between queries, so checking the two neighbours usually spares the search
        self._at: list[int] = []
        #: sum |x - m| over the runs is linear in m between two consecutive samples of the
        #: runs: (lo, hi, a, b) with sum = a * m + b for lo < m <= hi, from the last query
        #: (the running mean moves little: most queries fall in the same interval). None
        #: after the runs change
        self._lin: tuple[float, float, int, float] | None = None
        self._tail: list[float] = []
        #: every sample of the runs as one sorted array, built by the first `kth` and kept
        #: up to date by every run added after it (None until then)
        self._merged: F64 | None = None
        #: the tail's sum, and where the last `sum_abs_dev` split it: the `_tail_lo_n` samples
        #: below `_tail_m` (a prefix of the sorted tail) and their sum, kept up to date as
        #: samples come, so a query sums only the samples between the last m and the new one
        #: (m, the running mean, moves little) instead of the whole tail
        self._tail_sum = 0.0
        self._tail_m = 0.0
        self._tail_lo_n = 0
        self._tail_lo = 0.0
        self.n = 0
        f = spread_factor(next(_INSTANCES))
        self._tail_max = int(_TAIL_MAX * f)
        self._small_run = int(_SMALL_RUN * f)

    def add(self, values: F64) -> None:
        """Add samples (any order); merges runs so that at most ~log2(n) remain."""
        k = int(values.size)
        if k == 0:
            return
        if k + len(self._tail) <= self._tail_max:
            self._to_tail(values.tolist())
            return
        tail = self._tail
        if tail:
            values = np.concatenate([np.asarray(tail, dtype=np.float64), values])
            self.n -= len(tail)
            self._tail = []
            self._tail_sum = self._tail_lo = 0.0
            self._tail_lo_n = 0
        self._add_run(values)

    def _to_tail(self, values: list[float]) -> None:
        tail, m = self._tail, self._tail_m
        s = self._tail_sum
        for v in values:
            # (insort puts v after its equals: a v below m lands in the prefix below m, any
            # other v after it)
            bisect.insort(tail, v)
            s += v
            if v < m:
                self._tail_lo_n += 1
                self._tail_lo += v
        self._tail_sum = s
        self.n += len(values)

    def _add_run(self, values: F64) -> None:
        run = np.sort(np.asarray(values, dtype=np.float64))
        self.n += run.size
        merged = self._merged
        if merged is not None:
            # the new samples merged into the one sorted array `kth` reads: a copy, not the
            # re-sort of every sample the next `kth` would otherwise pay (O(n) per fold of
            # the tail, not O(n log n): a run of hours folds thousands of times)
            self._merged = np.insert(merged, merged.searchsorted(run, side="right"), run)
        # merge equal-sized runs (doubling sizes), and always fold small pieces into the last
        # run while it is small: few runs keep the queries cheap when samples come in ones
        while self._runs and (
            self._runs[-1].size <= run.size or self._runs[-1].size + run.size <= self._small_run
        ):
            last = self._runs.pop()
            self._prefix.pop()
            self._at.pop()
            run = np.sort(np.concatenate([last, run]), kind="stable")
        self._runs.append(run)
        self._prefix.append(np.concatenate([[0.0], np.cumsum(run)]))
        self._at.append(0)
        self._lin = None

    def count_below_list(self, edges: list[float]) -> list[int]:
        """Number of samples strictly less than each edge (plain ints)."""
        tail = self._tail
        out = [bisect.bisect_left(tail, e) for e in edges] if tail else [0] * len(edges)
        if self._runs:
            arr = np.asarray(edges, dtype=np.float64)
            acc = np.zeros(arr.shape[0], dtype=np.int64)
            for run in self._runs:
                acc += run.searchsorted(arr, side="left")
            out = [a + b for a, b in zip(out, acc.tolist(), strict=True)]
        return out

    def count_below(self, edges: F64) -> npt.NDArray[np.int64]:
        """Number of samples strictly less than each edge."""
        return np.asarray(self.count_below_list(edges.tolist()), dtype=np.int64)

    def sum_abs_dev(self, m: float) -> float:
        """sum |x - m| over every sample, from the prefix sums of each run.

        A run with i samples below m (prefix sum p_i, total P, size k) adds
        (m i - p_i) + ((P - p_i) - m (k - i)) = m (2 i - k) + (P - 2 p_i); summed over the
        runs, a m + b, the same for every m up to the next sample of a run (`_lin`)."""
        total = 0.0
        lin = self._lin
        if lin is not None and lin[0] < m <= lin[1]:
            total = lin[2] * m + lin[3]
        elif self._runs:
            a, b = 0, 0.0
            lo, hi = -math.inf, math.inf
            at = self._at
            for j, (run, pre) in enumerate(zip(self._runs, self._prefix, strict=True)):
                # i = number of samples < m (searchsorted "left"); ndarray methods and .item():
                # no numpy scalars, no wrapper overhead per run
                i = at[j]
                size = run.size
                below_ok = i == 0 or run.item(i - 1) < m
                if not (below_ok and (i == size or run.item(i) >= m)):
                    i = int(run.searchsorted(m, side="left"))
                    at[j] = i
                a += 2 * i - size
                b += pre.item(-1) - 2.0 * pre.item(i)
                if i > 0:
                    lo = max(lo, run.item(i - 1))
                if i < size:
                    hi = min(hi, run.item(i))
            self._lin = (lo, hi, a, b)
            total = a * m + b
        tail = self._tail
        if tail:
            # the samples below m are tail[:i]; those below the last m were tail[:j], summed
            i = bisect.bisect_left(tail, m)
            j = self._tail_lo_n
            lo = self._tail_lo + sum(tail[j:i]) if i >= j else self._tail_lo - sum(tail[i:j])
            self._tail_m, self._tail_lo_n, self._tail_lo = m, i, lo
            hi = self._tail_sum - lo
            total += (m * i - lo) + (hi - m * (len(tail) - i))
        return total

    def count_sum_below(self, v: float, inclusive: bool = False) -> tuple[int, float]:
        """(number, sum) of the samples below v (at or below v when `inclusive`)."""
        side: Any = "right" if inclusive else "left"
        cnt, tot = 0, 0.0
        for run, pre in zip(self._runs, self._prefix, strict=True):
            i = int(run.searchsorted(v, side=side))
            cnt += i
            tot += pre.item(i)
        tail = self._tail
        if tail:
            i = bisect.bisect_right(tail, v) if inclusive else bisect.bisect_left(tail, v)
            cnt += i
            tot += sum(tail[:i])
        return cnt, tot

    def bounds(self) -> tuple[float, float]:
        """The smallest and the largest sample ((inf, -inf) when empty)."""
        tail = self._tail
        lo = min([r.item(0) for r in self._runs], default=math.inf)
        hi = max([r.item(-1) for r in self._runs], default=-math.inf)
        if tail:
            lo, hi = min(lo, tail[0]), max(hi, tail[-1])
        return lo, hi

    def total(self) -> float:
        """The sum of every sample."""
        return sum(pre.item(-1) for pre in self._prefix) + self._tail_sum

    def kth(self, k: int) -> float:
        """The k-th smallest sample (0-based)."""
        return self.kth_and_next(k)[0]

    def kth_and_next(self, k: int) -> tuple[float, float]:
        """The k-th and (k+1)-th smallest samples (0-based; the second inf when k is the
        last): the runs merged once into one sorted array (kept up to date as runs are added,
        every ~`_TAIL_MAX` samples), then the k-th of two sorted sequences (that array and
        the short tail) by a binary search over how many tail samples come first:
        O(log tail) once merged; the next is the smaller of the two that follow."""
        if not 0 <= k < self.n:
            raise IndexError(f"rank {k} outside 0..{self.n - 1}")
        a = self._merged
        if a is None:
            a = self._merged = np.sort(np.concatenate(self._runs)) if self._runs else np.empty(0)
        b = self._tail
        na, nb = int(a.size), len(b)
        want = k + 1  # the answer is the largest of the `want` smallest samples
        lo, hi = max(0, want - na), min(want, nb)
        while True:
            j = (lo + hi) // 2  # tail samples among the `want` smallest
            i = want - j
            if j > 0 and i < na and b[j - 1] > a.item(i):
                hi = j - 1
            elif i > 0 and j < nb and a.item(i - 1) > b[j]:
                lo = j + 1
            else:
                x = a.item(i - 1) if i > 0 else -math.inf
                y = b[j - 1] if j > 0 else -math.inf
                nx = a.item(i) if i < na else math.inf
                ny = b[j] if j < nb else math.inf
                return float(max(x, y)), float(min(nx, ny))

    def quantile(self, q: float) -> float | None:
        """numpy's default (linear) percentile q in [0, 1] of the samples; None when empty."""
        n = self.n
        if n == 0:
            return None
        pos = q * (n - 1)
        i = math.floor(pos)
        f = pos - i
        a, b = self.kth_and_next(i)
        if f == 0.0 or i + 1 >= n:
            return a
        # numpy's lerp: exact at both ends
        return b - (b - a) * (1.0 - f) if f >= 0.5 else a + (b - a) * f

    def values(self) -> F64:
        """Every sample, sorted (a copy)."""
        if not self._runs and not self._tail:
            return np.empty(0)
        return np.sort(np.concatenate([*self._runs, np.asarray(self._tail, dtype=np.float64)]))


class CloudAccumulator:
    """Streaming cloud model + histogram of one sample stream (e.g. signed errors in m)."""

    __slots__ = ("_cos", "_hist", "_hist_edges", "_hist_w", "_m2", "_mean", "_origin", "_sin",
                 "circular", "max_abs", "n", "samples", "sum_abs")  # fmt: skip

    def __init__(self, circular: bool = False) -> None:
        #: samples are angles in degrees, wrapped to (-180, 180]: `stats` takes them about
        #: their circular mean (see `stats`)
        self.circular = circular
        self._sin = 0.0
        self._cos = 0.0
        #: the samples are kept less their first one (`_origin`): sums of |x - m| from prefix
        #: sums then lose no digits when the samples sit far from 0 but close together
        self.samples = SortedSamples()
        self._origin: float | None = None
        self.n = 0
        self._mean = 0.0
        self._m2 = 0.0
        self.sum_abs = 0.0
        self.max_abs = -math.inf
        # the distribution table's 11 counts for the bin width last asked for, kept up to date
        # as samples come (a live service asks for the same width at every snapshot); another
        # width is counted afresh from the sorted samples
        self._hist_w: float | None = None
        self._hist_edges: F64 = np.empty(0)
        self._hist: npt.NDArray[np.int64] = np.zeros(11, dtype=np.int64)

    def add(self, x: F64) -> None:
        """Add samples (finite floats): `cloud_add_many` of this one."""
        cloud_add_many([self], x, [int(x.size)])

    def _combine(self, k: int, mean_b: float, m2_b: float, sum_abs: float, max_abs: float) -> None:
        # Chan et al.'s pairwise combination of (n, mean, M2): stable for any split
        n = self.n + k
        delta = mean_b - self._mean
        self._mean += delta * k / n
        self._m2 += m2_b + delta * delta * self.n * k / n
        self.n = n
        self.sum_abs += sum_abs
        if max_abs > self.max_abs:
            self.max_abs = max_abs

    def stats(self) -> dict[str, Any]:
        """{"n", "max_abs", "mean_abs", "ex", "en", "s2", "he", "he_clamped", "he_abs"};
        figures None if n < 2.

        For a circular accumulator (angles in degrees in (-180, 180]) Ex, En, S^2 and He are
        those of the samples unwrapped about their circular mean c = atan2(sum sin, sum cos):
        d' = c + wrap(d - c), and Ex is wrapped to (-180, 180]. Samples within 180 degrees of
        c are unchanged, so for small spreads these are the plain figures exactly; the rest
        (a prefix or a suffix of the sorted samples) move by 360, which the prefix sums give
        without a pass over the samples."""
        n = self.n
        out: dict[str, Any] = {
            "n": n,
            "max_abs": None,
            "mean_abs": None,
            "ex": None,
            "en": None,
            "s2": None,
            "he": None,
            "he_clamped": False,
            "he_abs": None,
        }
        if n < 2:
            return out
        ex = self._mean
        m2 = self._m2
        # (the samples' structure holds x - o: means and thresholds are moved by o for it)
        o = self._origin if self._origin is not None else 0.0
        en_sum: float | None = None
        if self.circular:
            c = math.degrees(math.atan2(self._sin, self._cos))
            sm = self.samples
            # (none beyond the threshold, the usual case, is read off the extremes)
            lo, hi = sm.bounds()
            k, s_a = 0, 0.0
            if c >= 0.0:
                thr, delta = c - 180.0 - o, 360.0
                if lo <= thr:
                    k, s_a = sm.count_sum_below(thr, inclusive=True)
            else:
                thr, delta = c + 180.0 - o, -360.0
                if hi > thr:
                    k_le, s_le = sm.count_sum_below(thr, inclusive=True)
                    k, s_a = n - k_le, sm.total() - s_le
            if k:
                # the shifted set A: d' = d + delta there; mean, M2 and sum |d' - m| follow
                mu = ex + delta * k / n
                m2 = m2 + 2.0 * delta * (s_a - k * (ex - o)) + delta * delta * k * (n - k) / n
                below = delta > 0.0
                part_mu = self._abs_dev_part(mu - o, thr, below)
                part_sh = self._abs_dev_part(mu - o - delta, thr, below)
                en_sum = sm.sum_abs_dev(mu - o) - part_mu + part_sh
                ex = mu
        if en_sum is None:
            en_sum = self.samples.sum_abs_dev(ex - o)
        en = SQRT_HALF_PI * en_sum / n
        s2 = max(m2, 0.0) / (n - 1)
        diff = s2 - en * en
        if self.circular:
            ex = ex - 360.0 * math.ceil((ex - 180.0) / 360.0)
        out.update(
            max_abs=self.max_abs,
            mean_abs=self.sum_abs / n,
            ex=ex,
            en=en,
            s2=s2,
            he=math.sqrt(diff) if diff >= 0.0 else 0.0,
            he_clamped=diff < 0.0,
            he_abs=math.sqrt(abs(diff)),
        )
        return out

    def _abs_dev_part(self, m: float, thr: float, below: bool) -> float:
        """sum |x - m| over the samples x <= thr (`below`) or x > thr (not `below`)."""
        sm = self.samples
        c_a, s_a = sm.count_sum_below(thr, inclusive=True)
        c_b, s_b = sm.count_sum_below(min(thr, m), inclusive=True)
        part = (m * c_b - s_b) + ((s_a - s_b) - m * (c_a - c_b))
        return part if below else sm.sum_abs_dev(m) - part

    def distribution(self, bin_width_m: float | None) -> dict[str, Any]:
        """The error distribution table: 9 bins of `bin_width_m` centred on 0 plus two tails.

        With `bin_width_m` None the width is automatic (`auto_bin_width(max|x|)`). Bins are
        half-open [lo, hi); "probability" has 11 values (below, 9 bins, above), None when empty.
        """
        source = "trial"
        if bin_width_m is None:
            source = "auto"
            bin_width_m = auto_bin_width(self.max_abs if self.n else 0.0)
        edges, edges_m = _edges(bin_width_m)
        n = self.n
        if bin_width_m != self._hist_w:
            o = self._origin if self._origin is not None else 0.0
            self._hist_edges = np.array(edges) - o
            cum = np.array([0, *self.samples.count_below_list(self._hist_edges.tolist()), n])
            self._hist = cum[1:] - cum[:-1]
            self._hist_w = bin_width_m
        counts: list[int] = self._hist.tolist()
        prob: list[float | None]
        prob = [None] * 11 if n == 0 else [float(c) / n for c in counts]
        return {
            "bin_width_m": bin_width_m,
            "bin_width_source": source,
            "edges_m": list(edges_m),
            "counts": counts,
            "probability": prob,
        }


class AbsAccumulator:
    """Streaming statistics of |x| testers quote beside the cloud model: n, mean |x|, RMS,
    the 50th and 95th percentiles of |x| (numpy's default linear rule) and max |x|."""

    __slots__ = ("_cached", "max_abs", "n", "samples", "sum_abs", "sum_sq")

    def __init__(self) -> None:
        #: the last `stats()` and the sample count it was for (live snapshots repeat)
        self._cached: tuple[int, dict[str, Any]] | None = None
        self.samples = SortedSamples()
        self.n = 0
        self.sum_abs = 0.0
        self.sum_sq = 0.0
        self.max_abs = -math.inf

    def add(self, x: F64) -> None:
        """Add samples (finite floats; their absolute values are kept): `abs_add_many` of
        this one."""
        abs_add_many([self], x, [int(x.size)])

    def stats(self) -> dict[str, Any]:
        """{"n", "mean_abs", "rms", "p50_abs", "p95_abs", "max"}; figures None when n == 0."""
        n = self.n
        if n == 0:
            return {"n": 0, "mean_abs": None, "rms": None, "p50_abs": None, "p95_abs": None,
                    "max": None}  # fmt: skip
        if self._cached is not None and self._cached[0] == n:
            return dict(self._cached[1])
        out = {
            "n": n,
            "mean_abs": self.sum_abs / n,
            "rms": math.sqrt(self.sum_sq / n),
            "p50_abs": self.samples.quantile(0.50),
            "p95_abs": self.samples.quantile(0.95),
            "max": self.max_abs,
        }
        self._cached = (n, out)
        return dict(out)


def _nonempty(counts: list[int]) -> tuple[list[int], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Of consecutive segments of these sizes: the indices of the non-empty ones, their
    sizes and where they start."""
    cnt = np.asarray(counts, dtype=np.int64)
    nz = np.flatnonzero(cnt)
    return nz.tolist(), cnt[nz], segments(counts)[0][nz]


def cloud_add_many(accs: list[CloudAccumulator], x: F64, counts: list[int]) -> None:
    """Add samples (finite floats) to several accumulators at once: accumulator i's are the
    next `counts[i]` values of `x` (one numpy pass for the sums of all; each keeps its own
    sorted samples)."""
    if x.size == 0:
        return
    nz, cnt, starts = _nonempty(counts)
    seg = np.arange(len(nz)).repeat(cnt)
    k_l = cnt.tolist()
    sums = np.add.reduceat(x, starts)
    mean_b = sums / cnt
    d = x - mean_b[seg]
    # multiply-and-sum, not a BLAS dot: deterministic whatever the thread count
    m2_b = np.add.reduceat(d * d, starts).tolist()
    ax = np.abs(x)
    s_abs = np.add.reduceat(ax, starts).tolist()
    m_abs = np.maximum.reduceat(ax, starts).tolist()
    mean_l = mean_b.tolist()
    group = [accs[i] for i in nz]
    if any(a.circular for a in group):
        r = np.radians(x)
        sins = np.add.reduceat(np.sin(r), starts).tolist()
        coss = np.add.reduceat(np.cos(r), starts).tolist()
    firsts = x[starts].tolist()
    for a, f in zip(group, firsts, strict=True):
        if a._origin is None:
            a._origin = f
            a._hist_edges = a._hist_edges - f
    xs = x - np.asarray([a._origin for a in group]).repeat(cnt)
    hist = [j for j, a in enumerate(group) if a._hist_w is not None]
    counts_h: list[list[int]] = []
    if hist:
        # bin of x = number of edges <= x (bins are half-open [lo, hi))
        edges = np.stack([group[j]._hist_edges for j in hist])
        slot = np.full(len(group), -1)
        slot[hist] = np.arange(len(hist))
        rs = slot[seg]
        rows = np.flatnonzero(rs >= 0)
        which, xr = rs[rows], xs[rows]
        bins = np.zeros(rows.size, dtype=np.int64)
        for col in edges.T:  # (10 edges: no sample x edge matrix)
            bins += col[which] <= xr
        counts_h = (
            np.bincount(rs[rows] * 11 + bins, minlength=11 * len(hist)).reshape(-1, 11).tolist()
        )
    st_l = starts.tolist()
    at_h = dict(zip(hist, counts_h, strict=True))
    for j, a in enumerate(group):
        a._combine(k_l[j], mean_l[j], m2_b[j], s_abs[j], m_abs[j])
        if a.circular:
            a._sin += sins[j]
            a._cos += coss[j]
        a.samples.add(xs[st_l[j] : st_l[j] + k_l[j]])
        if j in at_h:
            a._hist += np.asarray(at_h[j], dtype=np.int64)


def abs_add_many(accs: list[AbsAccumulator], x: F64, counts: list[int]) -> None:
    """`AbsAccumulator.add` of several accumulators at once (accumulator i's samples are the
    next `counts[i]` values of `x`)."""
    if x.size == 0:
        return
    nz, cnt, starts = _nonempty(counts)
    ax = np.abs(x)
    s_abs = np.add.reduceat(ax, starts).tolist()
    s_sq = np.add.reduceat(ax * ax, starts).tolist()
    m_abs = np.maximum.reduceat(ax, starts).tolist()
    st_l, k_l = starts.tolist(), cnt.tolist()
    for j, i in enumerate(nz):
        a = accs[i]
        a.n += k_l[j]
        a.sum_abs += s_abs[j]
        a.sum_sq += s_sq[j]
        a.max_abs = max(a.max_abs, m_abs[j])
        a.samples.add(ax[st_l[j] : st_l[j] + k_l[j]])


@functools.lru_cache(maxsize=64)
def _edges(width_m: float) -> tuple[list[float], tuple[float, ...]]:
    """The bin edges of `bin_edges(width_m)` as floats, and as printed (12 digits), cached:
    a live service asks for the same few widths thousands of times a second."""
    edges = bin_edges(width_m).tolist()
    return edges, tuple(float(f"{e:.12g}") for e in edges)


def bin_edges(width_m: float) -> F64:
    """The 10 edges -4.5w, -3.5w, ..., 4.5w of the 9 bins centred on zero."""
    return (np.arange(10, dtype=np.float64) - 4.5) * width_m


@functools.lru_cache(maxsize=4096)
def auto_bin_width(max_abs: float) -> float:
    """Smallest width of the 1-2-5 series (..., 0.01, 0.02, 0.05, 0.1, ...) with 4.5 w >= max_abs.

    So every error falls inside the 9 bins and the table keeps the paper's form (max error
    0.031 m -> 0.01 m; 3.939 m -> 1 m). Never below 1 mm; 1 mm when there are no errors.
    """
    target = max(max_abs / 4.5, MIN_AUTO_BIN_M) if math.isfinite(max_abs) else MIN_AUTO_BIN_M
    exp = math.floor(math.log10(target)) - 1
    while True:
        for m in _SERIES:
            # decimal string -> float gives the exact nearest double of e.g. 0.02
            w = float(f"{m}e{exp}")
            if w * 4.5 >= max_abs * (1.0 - 1e-12) and w >= MIN_AUTO_BIN_M * (1 - 1e-12):
                return w
        exp += 1


def cloud_model(x: npt.ArrayLike) -> dict[str, Any]:
    """Batch cloud model of samples `x` (see module doc): the streaming form fed once."""
    acc = CloudAccumulator()
    arr = np.asarray(x, dtype=np.float64)
    acc.add(arr[np.isfinite(arr)])
    return acc.stats()
