"""Message records and epoch assembly: decoded sentences/frames in, one fix per epoch out.

Every parser (NMEA's parse_lines, UBX NAV-PVT) produces *records*: one row per useful message with the fields it carries and NaN / -1 for the rest.
`assemble` groups consecutive records of the same UTC time of day into epochs, merges their
fields by a fixed priority, places the epochs on calendar days, and returns a FixArray.
StreamDecoder (which the file readers run too) calls it on each run of completed epochs with
the carried `DayState`, so any chunking gives the same fixes (tested for random chunkings).

Records within SAME_EPOCH_MS (4 ms) of the previous record's time count as the same time.

Merge rules (first record of a kind in an epoch wins over later duplicates):
  position lat/lon: NAV-PVT > GGA > RMC;  height: NAV-PVT (ellipsoidal) > GGA (MSL + geoid sep)
  quality: NAV-PVT > GGA > RMC mode;  sats: NAV-PVT > GGA;  hdop: GGA;  h_acc_m: NAV-PVT > GST
  speed_mps / course_deg: NAV-PVT > RMC > VTG;  corr_age_s: GGA;  date: NAV-PVT > RMC
An epoch is a fix when it holds a GGA, RMC or NAV-PVT record (a GGA with quality 0 and no
position is an invalid fix, kept and counted); GST/VTG alone make none. A record without a time
(VTG) joins the epoch open before it; one before any timed record is dropped.

Days: an epoch with its own date (RMC ddmmyy, NAV-PVT with validDate) sets the day; one without
continues from the previous epoch's day, moving to the next day when the time of day goes
backwards by more than 12 h (midnight). Epochs before the first dated one are placed backwards
from it; when nothing in the log carries a date, day 0 (1970-01-01) is used and a note says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from navtest.fixes import COLUMNS as FIX_COLUMNS
from navtest.fixes import FixArray

# record kinds
K_GGA = 1
K_RMC = 2
K_VTG = 3
K_GST = 4
K_PVT = 5
KIND_NAMES = {K_GGA: "GGA", K_RMC: "RMC", K_VTG: "VTG", K_GST: "GST", K_PVT: "UBX-NAV-PVT"}

NS_PER_DAY = 86_400_000_000_000
MS_PER_DAY = 86_400_000
HALF_DAY_MS = 43_200_000
#: records whose times of day differ by at most this much belong to one epoch
SAME_EPOCH_MS = 4
NO_TIME = np.iinfo(np.int64).min

#: record columns in tuple order, with dtype and missing value: the message's time, then the
#: fix columns a message measures (navtest.fixes.COLUMNS but t_ns and seq; a missing quality
#: is -1 here, as 0 is a fix saying "invalid"), then where the message stood
REC_COLUMNS: tuple[tuple[str, type[np.generic], float | int], ...] = (
    ("kind", np.int8, 0),
    ("tod_ms", np.int64, -1),  # UTC time of day, ms; -1 = none (VTG)
    ("day", np.int64, -1),  # own date as days since 1970-01-01; -1 = none
    ("t_ns", np.int64, NO_TIME),  # exact UTC time (NAV-PVT); NO_TIME = none
    *(
        (name, dt, -1 if name == "quality" else fill)
        for name, (dt, fill) in FIX_COLUMNS.items()
        if name not in ("t_ns", "seq")
    ),
    ("offset", np.int64, -1),  # byte offset of the message in its input
)
REC_NAMES = tuple(c[0] for c in REC_COLUMNS)

Records = dict[str, npt.NDArray[Any]]

# Per fix column: record kinds in priority order.
_PRIORITY: dict[str, tuple[int, ...]] = {
    "lat_deg": (K_PVT, K_GGA, K_RMC),
    "lon_deg": (K_PVT, K_GGA, K_RMC),
    "h_m": (K_PVT, K_GGA),
    "quality": (K_PVT, K_GGA, K_RMC),
    "sats": (K_PVT, K_GGA),
    "hdop": (K_GGA,),
    "h_acc_m": (K_PVT, K_GST),
    "speed_mps": (K_PVT, K_RMC, K_VTG),
    "course_deg": (K_PVT, K_RMC, K_VTG),
    "corr_age_s": (K_GGA,),
}
_POSITION_KINDS = (K_GGA, K_RMC, K_PVT)


def empty_records(n: int = 0) -> Records:
    """A record table of n rows, every column missing."""
    return {name: np.full(n, fill, dtype=dt) for name, dt, fill in REC_COLUMNS}


def records_from_dicts(rows: list[dict[str, Any]]) -> Records:
    """A record table of rows given as {column: value} (missing columns: missing values)."""
    out = empty_records(len(rows))
    for name in REC_NAMES:
        if rows and name in rows[0]:
            out[name] = np.asarray([r[name] for r in rows], dtype=out[name].dtype)
    return out


def concat_records(parts: list[Records]) -> Records:
    """Concatenate record tables in order."""
    if not parts:
        return empty_records(0)
    return {name: np.concatenate([p[name] for p in parts]) for name in REC_NAMES}


def take_records(recs: Records, index: npt.NDArray[Any] | slice) -> Records:
    """Rows of a record table selected by an index array or mask."""
    return {k: v[index] for k, v in recs.items()}


@dataclass
class DayState:
    """What epoch assembly carries from one call to the next.

    day: days since 1970-01-01 of the last epoch (None before any is placed);
    last_tod_ms: its time of day; dated: whether any real date has been seen (False while
    running on the 1970-01-01 fallback).
    """

    day: int | None = None
    last_tod_ms: int | None = None
    dated: bool = False


def days_from_civil(
    y: npt.NDArray[np.int64], m: npt.NDArray[np.int64], d: npt.NDArray[np.int64]
) -> npt.NDArray[np.int64]:
    """Days since 1970-01-01 of proleptic Gregorian dates (H. Hinnant's algorithm), vectorised."""
    y = y - (m <= 2)
    era = np.floor_divide(y, 400)
    yoe = y - era * 400
    mp = (m + 9) % 12
    doy = (153 * mp + 2) // 5 + d - 1
    doe = yoe * 365 + yoe // 4 - yoe // 100 + doy
    return np.asarray(era * 146097 + doe - 719468, dtype=np.int64)


def day_of(y: int, m: int, d: int) -> int:
    """Days since 1970-01-01 of one date (`days_from_civil` on Python ints: no numpy call)."""
    y -= m <= 2
    era = y // 400
    yoe = y - era * 400
    doy = (153 * ((m + 9) % 12) + 2) // 5 + d - 1
    return era * 146097 + yoe * 365 + yoe // 4 - yoe // 100 + doy - 719468


def epoch_starts(recs: Records, prev_tod_ms: int | None = None) -> npt.NDArray[np.bool_]:
    """Mask of records that open a new epoch (a timed record whose time differs from the
    previous timed record's; `prev_tod_ms` is the time of an epoch still open before them)."""
    tod = recs["tod_ms"]
    timed = tod >= 0
    idx = np.flatnonzero(timed)
    start = np.zeros(tod.shape[0], dtype=bool)
    if idx.size == 0:
        return start
    t = tod[idx]
    prev = np.empty_like(t)
    prev[0] = 0 if prev_tod_ms is None else prev_tod_ms
    prev[1:] = t[:-1]
    # Same epoch when within SAME_EPOCH_MS (across midnight too): NAV-PVT's time carries
    # `nano` (up to about a ms off the GGA of the same epoch); epochs at up to 100 Hz are
    # 10 ms apart, so they stay distinct.
    diff = np.mod(t - prev, MS_PER_DAY)
    start[idx] = (diff > SAME_EPOCH_MS) & (diff < MS_PER_DAY - SAME_EPOCH_MS)
    if prev_tod_ms is None:
        # with nothing open before, the first timed record always opens an epoch (whatever
        # its time: comparing it with a made-up previous time could merge it away)
        start[idx[0]] = True
    return start


def assemble(
    recs: Records, state: DayState | None = None, *, fallback_day: int = 0
) -> tuple[FixArray, DayState, bool]:
    """One fix per epoch of `recs` (see module doc for the rules).

    `recs` must hold whole epochs (the caller has seen the record opening the next epoch or
    the end of the input). Returns (fixes, new state, used_fallback) where used_fallback is
    True when some epochs were placed on `fallback_day` because no date was known.
    """
    st = DayState() if state is None else DayState(state.day, state.last_tod_ms, state.dated)
    n = recs["kind"].shape[0]
    if n == 0:
        return FixArray.empty(0), st, False
    starts = epoch_starts(recs)
    eid = np.cumsum(starts) - 1
    keep = eid >= 0  # records before the first timed one have no epoch
    kind = recs["kind"]
    n_ep = int(eid[-1]) + 1 if n else 0
    if n_ep == 0:
        return FixArray.empty(0), st, False
    start_idx = np.flatnonzero(starts)
    tod = recs["tod_ms"][start_idx]

    is_fix = np.zeros(n_ep, dtype=bool)
    for k in _POSITION_KINDS:
        sel = keep & (kind == k)
        is_fix[eid[sel]] = True

    def first_per_epoch(
        col: str, kinds: tuple[int, ...], missing_ok: npt.NDArray[np.bool_] | None = None
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """(epoch ids, record indices) of the first record per epoch carrying `col`, by
        kind priority."""
        out_e: list[npt.NDArray[np.int64]] = []
        out_i: list[npt.NDArray[np.int64]] = []
        filled = np.zeros(n_ep, dtype=bool)
        v = recs[col]
        if v.dtype.kind == "f":
            present = ~np.isnan(v)
        elif col == "t_ns":
            present = v != NO_TIME
        else:
            present = v >= 0
        for k in kinds:
            rows = np.flatnonzero(keep & (kind == k) & present)
            if rows.size == 0:
                continue
            e = eid[rows]
            first = np.ones(rows.size, dtype=bool)
            first[1:] = e[1:] != e[:-1]  # eid is non-decreasing: first of each run
            rows, e = rows[first], e[first]
            new = ~filled[e]
            rows, e = rows[new], e[new]
            filled[e] = True
            out_e.append(e)
            out_i.append(rows)
        if not out_e:
            return np.empty(0, np.int64), np.empty(0, np.int64)
        return np.concatenate(out_e), np.concatenate(out_i)

    cols: dict[str, npt.NDArray[Any]] = {}
    for col, kinds in _PRIORITY.items():
        dt, fill = FIX_COLUMNS[col]
        a = np.full(n_ep, fill, dtype=dt)
        e, i = first_per_epoch(col, kinds)
        a[e] = recs[col][i]
        cols[col] = a

    own_day = np.full(n_ep, -1, dtype=np.int64)
    e, i = first_per_epoch("day", (K_PVT, K_RMC))
    own_day[e] = recs["day"][i]
    exact = np.full(n_ep, NO_TIME, dtype=np.int64)
    e, i = first_per_epoch("t_ns", (K_PVT,))
    exact[e] = recs["t_ns"][i]

    # Midnight: the time of day going backwards by more than 12 h means the next day.
    roll = np.zeros(n_ep, dtype=np.int64)
    roll[1:] = tod[1:] < tod[:-1] - HALF_DAY_MS
    if st.last_tod_ms is not None:
        roll[0] = tod[0] < st.last_tod_ms - HALF_DAY_MS
    cum = np.cumsum(roll)
    dated = own_day >= 0
    day = np.empty(n_ep, dtype=np.int64)
    used_fallback = False
    if dated.any():
        anchor = np.where(dated, np.arange(n_ep), -1)
        anchor = np.maximum.accumulate(anchor)
        has = anchor >= 0
        a = anchor[has]
        day[has] = own_day[a] + cum[has] - cum[a]
        first = int(np.flatnonzero(dated)[0])
        if first > 0:
            if st.day is not None:
                day[:first] = st.day + cum[:first]
            else:
                day[:first] = own_day[first] - (cum[first] - cum[:first])
        st.dated = True
    elif st.day is not None:
        day[:] = st.day + cum
    else:
        day[:] = fallback_day + cum - cum[0]
        used_fallback = True

    t_ns = day * NS_PER_DAY + tod * 1_000_000
    t_ns = np.where(exact != NO_TIME, exact, t_ns)
    st.day = int(day[-1])
    st.last_tod_ms = int(tod[-1])

    sel = np.flatnonzero(is_fix)
    fixes = FixArray.from_columns(t_ns=t_ns[sel], **{k: v[sel] for k, v in cols.items()})
    return fixes, st, used_fallback
