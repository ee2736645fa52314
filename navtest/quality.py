"""GNSS solution types. Codes are NMEA GGA quality indicators; ranks order them by accuracy."""

from __future__ import annotations

from enum import IntEnum

import numpy as np
import numpy.typing as npt


class Quality(IntEnum):
    """NMEA GGA fix quality codes (the value carried on the wire and in arrays)."""

    INVALID = 0
    SINGLE = 1
    DGPS = 2
    PPS = 3
    RTK_FIXED = 4
    RTK_FLOAT = 5
    DEAD_RECKONING = 6
    MANUAL = 7
    SIMULATION = 8


#: report names, in the order the report lists them
QUALITY_NAMES: dict[str, int] = {
    "rtk_fixed": Quality.RTK_FIXED,
    "rtk_float": Quality.RTK_FLOAT,
    "dgps": Quality.DGPS,
    "single": Quality.SINGLE,
    "invalid": Quality.INVALID,
}

# Accuracy rank of each GGA code (index = code). Higher is better. PPS counts as DGPS,
# dead reckoning / manual / simulation as invalid for accuracy purposes.
_RANK = np.array([0, 1, 2, 2, 4, 3, 0, 0, 0, 0], dtype=np.int8)
RANK_BY_NAME: dict[str, int] = {
    "invalid": 0,
    "single": 1,
    "dgps": 2,
    "rtk_float": 3,
    "rtk_fixed": 4,
}


def rank_of(codes: npt.NDArray[np.integer] | int) -> npt.NDArray[np.int8]:
    """Accuracy rank (0 invalid .. 4 RTK fixed) of GGA quality codes; unknown codes rank 0."""
    c = np.asarray(codes, dtype=np.int64)
    c = np.where((c >= 0) & (c < len(_RANK)), c, 0)
    return _RANK[c]


def name_of(code: int) -> str:
    """Report name of a GGA quality code ("rtk_fixed", "rtk_float", "dgps", "single", "invalid")."""
    r = int(rank_of(code))
    return {4: "rtk_fixed", 3: "rtk_float", 2: "dgps", 1: "single", 0: "invalid"}[r]


def count_by_quality(codes: npt.NDArray[np.integer]) -> dict[str, int]:
    """Counts per report name, every name present (zero when unseen)."""
    ranks = rank_of(codes)
    counts = np.bincount(ranks.astype(np.int64), minlength=5)
    return {
        "rtk_fixed": int(counts[4]),
        "rtk_float": int(counts[3]),
        "dgps": int(counts[2]),
        "single": int(counts[1]),
        "invalid": int(counts[0]),
    }
