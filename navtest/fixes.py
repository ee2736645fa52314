"""Columnar fixes: the one in-memory form every parser produces and the engine consumes.

Times are int64 nanoseconds since the Unix epoch (UTC, GNSS time converted to UTC as the
receiver reports it). Angles in degrees, distances in metres, speeds in m/s. Missing optional
values are NaN (floats) or -1 (integers).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
I8 = npt.NDArray[np.int8]
I16 = npt.NDArray[np.int16]

# column name -> dtype, fill value for "missing"
COLUMNS: dict[str, tuple[type[np.generic], float | int]] = {
    "t_ns": (np.int64, 0),
    "lat_deg": (np.float64, np.nan),
    "lon_deg": (np.float64, np.nan),
    "h_m": (np.float64, np.nan),
    "quality": (np.int8, 0),
    "sats": (np.int16, -1),
    "hdop": (np.float64, np.nan),
    "h_acc_m": (np.float64, np.nan),
    "speed_mps": (np.float64, np.nan),
    "course_deg": (np.float64, np.nan),
    "corr_age_s": (np.float64, np.nan),
    "seq": (np.int64, -1),
}
#: the column names in order: FixArray's fields (its positional arguments)
COLUMN_NAMES: tuple[str, ...] = tuple(COLUMNS)


@dataclass(frozen=True, slots=True)
class FixArray:
    """N fixes as parallel arrays (see module doc for units). Instances are immutable views."""

    t_ns: I64
    lat_deg: F64
    lon_deg: F64
    h_m: F64
    quality: I8
    sats: I16
    hdop: F64
    h_acc_m: F64
    speed_mps: F64
    course_deg: F64
    corr_age_s: F64
    seq: I64

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @staticmethod
    def empty(n: int = 0) -> FixArray:
        """n fixes with every column at its missing value."""
        cols = {k: np.full(n, fill, dtype=dt) for k, (dt, fill) in COLUMNS.items()}
        return FixArray(**cols)

    @staticmethod
    def from_columns(**cols: Any) -> FixArray:
        """Build from any subset of columns (array-likes of equal length); the rest are missing."""
        n = None
        for v in cols.values():
            n = len(v)
            break
        if n is None:
            return FixArray.empty(0)
        out: dict[str, Any] = {}
        for k, (dt, fill) in COLUMNS.items():
            if k in cols and cols[k] is not None:
                a = np.asarray(cols[k], dtype=dt)
                if a.shape != (n,):
                    raise ValueError(f"column {k!r} has shape {a.shape}, expected ({n},)")
                out[k] = a
            else:
                out[k] = np.full(n, fill, dtype=dt)
        unknown = set(cols) - set(COLUMNS)
        if unknown:
            raise ValueError(f"unknown fix columns {sorted(unknown)}; expected {list(COLUMNS)}")
        return FixArray(**out)

    @staticmethod
    def from_records(records: Iterable[Mapping[str, Any]]) -> FixArray:
        """Build from dict-like fixes (missing keys or None become missing values)."""
        recs = list(records)
        cols: dict[str, list[Any]] = {k: [] for k in COLUMNS}
        for r in recs:
            for k, (_dt, fill) in COLUMNS.items():
                v = r.get(k)
                cols[k].append(fill if v is None else v)
        return FixArray.from_columns(**cols) if recs else FixArray.empty(0)

    @staticmethod
    def from_values(cols: Sequence[Sequence[Any]]) -> FixArray:
        """Build from plain values, one sequence per column in `COLUMNS` order, e.g.
        `list(zip(*rows))` of row tuples (sequences after the last column are ignored)."""
        return FixArray(
            *[
                np.array(c, dtype=dt)
                for c, (dt, _f) in zip(cols[: len(COLUMNS)], COLUMNS.values(), strict=True)
            ]
        )

    def columns(self) -> dict[str, np.ndarray[Any, Any]]:
        """The arrays by column name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def take(self, index: slice | npt.NDArray[np.bool_] | npt.NDArray[np.integer]) -> FixArray:
        """A new FixArray with the rows selected by a boolean mask, slice or index array (a
        slice gives views of these arrays, not copies)."""
        return FixArray(*[getattr(self, k)[index] for k in COLUMN_NAMES])

    def sorted_by_time(self) -> FixArray:
        """Stable sort by t_ns."""
        order = np.argsort(self.t_ns, kind="stable")
        return self.take(order)

    @staticmethod
    def concat(parts: Sequence[FixArray]) -> FixArray:
        """Concatenate fix arrays in order."""
        if not parts:
            return FixArray.empty(0)
        return FixArray(*[np.concatenate([getattr(p, k) for p in parts]) for k in COLUMN_NAMES])

    def record(self, i: int) -> dict[str, Any]:
        """Row i as a plain dict (missing values as None)."""
        out: dict[str, Any] = {}
        for k, v in self.columns().items():
            x = v[i].item()
            if (isinstance(x, float) and x != x) or (k in ("sats", "seq") and x == -1):
                out[k] = None
            else:
                out[k] = x
        return out


class FixBuilder:
    """Append-friendly growable column store; `freeze()` gives a FixArray. Amortised O(1)."""

    def __init__(self, capacity: int = 1024) -> None:
        self._n = 0
        self._cap = max(16, capacity)
        self._cols = {k: np.full(self._cap, fill, dtype=dt) for k, (dt, fill) in COLUMNS.items()}

    def __len__(self) -> int:
        return self._n

    def _grow(self, need: int) -> None:
        cap = self._cap
        while cap < need:
            cap *= 2
        if cap != self._cap:
            for k, (dt, fill) in COLUMNS.items():
                a = np.full(cap, fill, dtype=dt)
                a[: self._n] = self._cols[k][: self._n]
                self._cols[k] = a
            self._cap = cap

    def append(self, **values: Any) -> None:
        """Append one fix; absent or None columns stay missing."""
        if self._n >= self._cap:
            self._grow(self._n + 1)
        i = self._n
        for k, v in values.items():
            if v is not None:
                self._cols[k][i] = v
        self._n += 1

    def extend(self, fixes: FixArray) -> None:
        """Append every row of a FixArray."""
        m = len(fixes)
        self._grow(self._n + m)
        for k in COLUMNS:
            self._cols[k][self._n : self._n + m] = getattr(fixes, k)
        self._n += m

    def freeze(self) -> FixArray:
        """A FixArray copy of what was appended so far."""
        return FixArray(**{k: v[: self._n].copy() for k, v in self._cols.items()})
