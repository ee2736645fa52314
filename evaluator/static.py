"""The static single-point test (METRICS.md): arrivals at a target and their X/Y/total errors.

An arrival is a stationary episode: consecutive used fixes that are all within
`capture_radius_m` of the target and slower than `speed_threshold_mps` (receiver speed over
ground when the fix has it, else the displacement over >= 1 s, see `WindowSpeed`), lasting at
least `min_dwell_s` from its first to its last fix. Its position is the mean of its fixes.
The X (east), Y (north) and total (Euclidean) errors of the arrival positions are summarised
by max |x|, Ex, En, He (cloud model over the arrivals). The arrivals' total (radial) errors r
also give `radial_m`: CEP50 and R95 (numpy's linear 50th and 95th percentiles of r), DRMS =
sqrt(mean r^2) and 2DRMS = 2 DRMS.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from evaluator.cloud import cloud_model
from evaluator.kinematics import WindowSpeed
from navtest.trial import StaticSpec

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass
class Episode:
    """A stationary episode in progress or finished: sums for its mean position."""

    t_first_ns: int
    t_last_ns: int
    fixes: int
    sum_e: float
    sum_n: float

    def as_arrival(self, target: tuple[float, float]) -> dict[str, Any]:
        """JSON-ready arrival: times, fix count, mean position and its errors (m)."""
        e = self.sum_e / self.fixes
        n = self.sum_n / self.fixes
        dx, dy = e - target[0], n - target[1]
        return {
            "t_start_ns": self.t_first_ns,
            "t_end_ns": self.t_last_ns,
            "dwell_s": (self.t_last_ns - self.t_first_ns) * 1e-9,
            "fixes": self.fixes,
            "east_m": e,
            "north_m": n,
            "x_error_m": dx,
            "y_error_m": dy,
            "total_error_m": float(np.hypot(dx, dy)),
        }


class StaticCore:
    """Streaming static test over used fixes in ENU (fed by RunAccumulator)."""

    def __init__(self, spec: StaticSpec) -> None:
        self.spec = spec
        self.target = (float(spec.target_m[0]), float(spec.target_m[1]))
        self.min_dwell_ns = round(spec.min_dwell_s * 1e9)
        self._speed = WindowSpeed(1.0)
        self._open: Episode | None = None
        self.done: list[Episode] = []
        self.n_receiver_speed = 0
        self.n_used = 0

    def update(self, t_ns: I64, e: F64, n: F64, sog: F64) -> None:
        """Add used fixes (GNSS-time order): times (ns), ENU (m), receiver SOG (m/s or NaN)."""
        if t_ns.size == 0:
            return
        v_pos = self._speed.update(t_ns, e, n)
        has = np.isfinite(sog)
        self.n_receiver_speed += int(np.count_nonzero(has))
        self.n_used += int(t_ns.size)
        v = np.where(has, sog, v_pos)
        near = np.hypot(e - self.target[0], n - self.target[1]) <= self.spec.capture_radius_m
        still = near & (v < self.spec.speed_threshold_mps)
        # boundaries of maximal runs of `still`
        m = still.astype(np.int8)
        starts = np.flatnonzero(np.diff(np.concatenate([[0], m])) == 1)
        ends = np.flatnonzero(np.diff(np.concatenate([m, [0]])) == -1) + 1
        if self._open is not None and (starts.size == 0 or starts[0] != 0):
            self._close()
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            se, sn = float(np.sum(e[a:b])), float(np.sum(n[a:b]))
            if a == 0 and self._open is not None:
                ep = self._open
                ep.t_last_ns = int(t_ns[b - 1])
                ep.fixes += b - a
                ep.sum_e += se
                ep.sum_n += sn
            else:
                self._open = Episode(int(t_ns[a]), int(t_ns[b - 1]), b - a, se, sn)
            if b < t_ns.size:
                self._close()

    def _close(self) -> None:
        ep = self._open
        self._open = None
        if ep is not None and ep.t_last_ns - ep.t_first_ns >= self.min_dwell_ns:
            self.done.append(ep)

    def arrivals(self) -> list[Episode]:
        """Finished arrivals plus the open episode when it has already dwelt long enough."""
        out = list(self.done)
        ep = self._open
        if ep is not None and ep.t_last_ns - ep.t_first_ns >= self.min_dwell_ns:
            out.append(ep)
        return out

    def speed_source(self) -> str | None:
        """'receiver' (every used fix had SOG), 'positions' (none), 'mixed', None (no fixes)."""
        if self.n_used == 0:
            return None
        if self.n_receiver_speed == self.n_used:
            return "receiver"
        return "positions" if self.n_receiver_speed == 0 else "mixed"

    def result(self) -> dict[str, Any]:
        """The static part of a report item (target, arrivals and X/Y/total error stats)."""
        arr = [ep.as_arrival(self.target) for ep in self.arrivals()]

        def stats(key: str) -> dict[str, Any]:
            c = cloud_model(np.array([a[key] for a in arr], dtype=np.float64))
            return {
                "n": c["n"],
                "max": c["max_abs"],
                "ex": c["ex"],
                "en": c["en"],
                "he": c["he"],
                "he_clamped": c["he_clamped"],
                "he_abs": c["he_abs"],
            }

        r = np.array([a["total_error_m"] for a in arr], dtype=np.float64)
        radial: dict[str, Any] = {"n": int(r.size), "cep50": None, "r95": None, "drms": None,
                                  "drms2": None}  # fmt: skip
        if r.size:
            drms = float(np.sqrt(np.mean(r * r)))
            radial.update(
                cep50=float(np.percentile(r, 50)),
                r95=float(np.percentile(r, 95)),
                drms=drms,
                drms2=2.0 * drms,
            )

        return {
            "target_m": [self.target[0], self.target[1]],
            "capture_radius_m": self.spec.capture_radius_m,
            "speed_threshold_mps": self.spec.speed_threshold_mps,
            "min_dwell_s": self.spec.min_dwell_s,
            "speed_source": self.speed_source(),
            "arrivals": len(arr),
            "arrival_list": arr,
            "x_error_m": stats("x_error_m"),
            "y_error_m": stats("y_error_m"),
            "total_error_m": stats("total_error_m"),
            "radial_m": radial,
        }
