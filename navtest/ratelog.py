"""Count-and-rate-limit logging: one helper for every "this happened again" log line.

A stream from the network can repeat one fault thousands of times a second (a flood of
controls, garbage on a key, an unknown rover per message); logging each costs more than
rejecting it and buries the log. `RateLog.hit` counts every occurrence by kind and writes at
most one line per kind per `period_s`, saying how many like it were not written since. The
counts are the caller's to publish (a status's counters); this module only keeps the log
readable and cheap.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from typing import Any

#: kinds remembered at most (kinds come from code, but a caller may build them from input:
#: past this many, new kinds share one line limit under "(other)")
MAX_KINDS = 1024


class RateLog:
    """Per-kind counters and at most one log line per kind every `period_s` seconds."""

    def __init__(self, logger: logging.Logger, period_s: float = 5.0, prefix: str = "") -> None:
        self.log = logger
        self.period_s = period_s
        #: prepended (with ": ") to every line, e.g. the rover id
        self.prefix = prefix
        #: every occurrence by kind since the start
        self.counts: Counter[str] = Counter()
        self._last_t: dict[str, float] = {}
        self._skipped: Counter[str] = Counter()

    def hit(
        self, kind: str, level: int, msg: str, *args: Any, exc_info: BaseException | None = None
    ) -> bool:
        """Count one occurrence of `kind`; log `msg % args` when the kind's last line is
        `period_s` or more ago (with how many were not logged since; `exc_info`: with that
        exception's traceback). Returns whether it logged."""
        self.counts[kind] += 1
        key = kind if kind in self._last_t or len(self._last_t) < MAX_KINDS else "(other)"
        now = time.monotonic()
        if now - self._last_t.get(key, -math.inf) < self.period_s:
            self._skipped[key] += 1
            return False
        self._last_t[key] = now
        n = self._skipped.pop(key, 0)
        if n:
            msg += f" ({n} more like it)"
        if self.prefix:  # (an argument, not part of the format: ids are data)
            self.log.log(level, "%s: " + msg, self.prefix, *args, exc_info=exc_info)
        else:
            self.log.log(level, msg, *args, exc_info=exc_info)
        return True


class TokenBucket:
    """A rate limit: `rate_per_s` on average, bursts of up to `burst` (monotonic clock)."""

    def __init__(self, rate_per_s: float, burst: float) -> None:
        self.rate = rate_per_s
        self.burst = burst
        self.tokens = burst
        self.t: float | None = None

    def take(self, now: float) -> bool:
        """Whether one more event may pass at `now` (monotonic s); takes a token if so."""
        if self.t is None:
            self.t = now
        elif now > self.t:
            self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
            self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False
