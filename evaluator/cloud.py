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

import math
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
SQRT_HALF_PI = math.sqrt(math.pi / 2.0)
#: the 1-2-5 series used for automatic bin widths
_SERIES = (1, 2, 5)
#: smallest automatic bin width (m): below a millimetre the table says nothing useful
MIN_AUTO_BIN_M = 0.001
#: runs up to this size absorb new samples directly (re-sorting a few thousand is ~10 us)
_SMALL_RUN = 2048


class SortedSamples:
    """A multiset of floats as sorted runs of roughly doubling sizes, each with prefix sums."""

    __slots__ = ("_prefix", "_runs", "n")

    def __init__(self) -> None:
        self._runs: list[F64] = []
        self._prefix: list[F64] = []
        self.n = 0

    def add(self, values: F64) -> None:
        """Add samples (any order); merges runs so that at most ~log2(n) remain."""
        if values.size == 0:
            return
        run = np.sort(np.asarray(values, dtype=np.float64))
        self.n += run.size
        # merge equal-sized runs (doubling sizes), and always fold small pieces into the last
        # run while it is small: few runs keep the queries cheap when samples come in ones
        while self._runs and (
            self._runs[-1].size <= run.size or self._runs[-1].size + run.size <= _SMALL_RUN
        ):
            last = self._runs.pop()
            self._prefix.pop()
            run = np.sort(np.concatenate([last, run]), kind="stable")
        self._runs.append(run)
        self._prefix.append(np.concatenate([[0.0], np.cumsum(run)]))

    def count_below(self, edges: F64) -> npt.NDArray[np.int64]:
        """Number of samples strictly less than each edge."""
        out = np.zeros(edges.shape[0], dtype=np.int64)
        for run in self._runs:
            out += np.searchsorted(run, edges, side="left")
        return out

    def sum_abs_dev(self, m: float) -> float:
        """sum |x - m| over every sample, from the prefix sums of each run."""
        total = 0.0
        for run, pre in zip(self._runs, self._prefix, strict=True):
            i = int(np.searchsorted(run, m, side="left"))
            below = m * i - pre[i]
            above = (pre[-1] - pre[i]) - m * (run.size - i)
            total += float(below + above)
        return total

    def values(self) -> F64:
        """Every sample, sorted (a copy)."""
        if not self._runs:
            return np.empty(0)
        return np.sort(np.concatenate(self._runs))


class CloudAccumulator:
    """Streaming cloud model + histogram of one sample stream (e.g. signed errors in m)."""

    __slots__ = ("_m2", "_mean", "max_abs", "n", "samples", "sum_abs")

    def __init__(self) -> None:
        self.samples = SortedSamples()
        self.n = 0
        self._mean = 0.0
        self._m2 = 0.0
        self.sum_abs = 0.0
        self.max_abs = -math.inf

    def add(self, x: F64) -> None:
        """Add samples (finite floats)."""
        k = int(x.size)
        if k == 0:
            return
        mean_b = float(x.sum()) / k
        d = x - mean_b
        # multiply-and-sum, not a BLAS dot: deterministic whatever the thread count
        m2_b = float((d * d).sum())
        # Chan et al.'s pairwise combination of (n, mean, M2): stable for any split
        n = self.n + k
        delta = mean_b - self._mean
        self._mean += delta * k / n
        self._m2 += m2_b + delta * delta * self.n * k / n
        self.n = n
        ax = np.abs(x)
        self.sum_abs += float(ax.sum())
        self.max_abs = max(self.max_abs, float(ax.max()))
        self.samples.add(x)

    def stats(self) -> dict[str, Any]:
        """{"n", "max_abs", "mean_abs", "ex", "en", "s2", "he", "he_clamped"}; figures None if n < 2."""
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
        }
        if n < 2:
            return out
        ex = self._mean
        en = SQRT_HALF_PI * self.samples.sum_abs_dev(ex) / n
        s2 = self._m2 / (n - 1)
        diff = s2 - en * en
        out.update(
            max_abs=self.max_abs,
            mean_abs=self.sum_abs / n,
            ex=ex,
            en=en,
            s2=s2,
            he=math.sqrt(diff) if diff >= 0.0 else 0.0,
            he_clamped=diff < 0.0,
        )
        return out

    def distribution(self, bin_width_m: float | None) -> dict[str, Any]:
        """The error distribution table: 9 bins of `bin_width_m` centred on 0 plus two tails.

        With `bin_width_m` None the width is automatic (`auto_bin_width(max|x|)`). Bins are
        half-open [lo, hi); "probability" has 11 values (below, 9 bins, above), None when empty.
        """
        source = "trial"
        if bin_width_m is None:
            source = "auto"
            bin_width_m = auto_bin_width(self.max_abs if self.n else 0.0)
        edges = bin_edges(bin_width_m)
        below = self.samples.count_below(edges)
        counts = np.diff(np.concatenate([[0], below, [self.n]]))
        prob: list[float | None]
        prob = [None] * 11 if self.n == 0 else [float(c) / self.n for c in counts]
        return {
            "bin_width_m": bin_width_m,
            "bin_width_source": source,
            "edges_m": [float(f"{e:.12g}") for e in edges],
            "counts": [int(c) for c in counts],
            "probability": prob,
        }


def bin_edges(width_m: float) -> F64:
    """The 10 edges -4.5w, -3.5w, ..., 4.5w of the 9 bins centred on zero."""
    return (np.arange(10, dtype=np.float64) - 4.5) * width_m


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
