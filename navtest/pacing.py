"""The pace of every simulator: ticks on a fixed period, each released by sleeping until due.

Simulated receivers put their epochs on the UTC grid as real ones do (a 5 Hz receiver outputs
at .0, .2, .4 ... s); test feeds tick from their own start. A process that stalled (suspended,
starved of CPU) resumes on the grid rather than bursting the ticks it missed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable


class Pacer:
    """Ticks every `period_s` seconds of `clock` (default the UTC clock `time.time`).

    `on_grid`: the first tick is the next multiple of the period (else: now). Each tick is
    released `delay_s` after its time (a receiver's output latency). When the next tick is
    more than `max_behind_s` overdue, the missed ones are skipped and ticking resumes on the
    grid. `sleep` may be an Event's `wait`, so that a stop wakes the pacer at once.
    """

    def __init__(
        self,
        period_s: float,
        *,
        delay_s: float = 0.0,
        max_behind_s: float = 1.0,
        on_grid: bool = True,
        clock: Callable[[], float] = time.time,
        sleep: Callable[[float], object] = time.sleep,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"pacing period {period_s} s: expected > 0")
        self.period_s = period_s
        self.delay_s = delay_s
        self.max_behind_s = max_behind_s
        self.on_grid = on_grid
        self.clock = clock
        self.sleep = sleep
        #: the time of the next tick (s on `clock`)
        self.next_s = 0.0
        self.restart()

    def _grid_after(self, t_s: float) -> float:
        return math.ceil(t_s / self.period_s) * self.period_s if self.on_grid else t_s

    def restart(self) -> None:
        """Tick next at the next grid point from now (or now, off the grid)."""
        self.next_s = self._grid_after(self.clock())

    def wait(self, timeout_s: float = math.inf) -> float | None:
        """Sleep until the next tick is due and return its time (s on `clock`); None when it
        is not due within `timeout_s` (after sleeping that long)."""
        wait_s = self.next_s + self.delay_s - self.clock()
        if wait_s > 0:
            if wait_s > timeout_s:
                self.sleep(timeout_s)
                return None
            self.sleep(wait_s)
        t = self.next_s
        self.next_s = t + self.period_s
        now = self.clock()
        if now - self.delay_s - self.next_s > self.max_behind_s:
            self.next_s = self._grid_after(now)
        return t
