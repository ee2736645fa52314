"""navtest.ratelog: count-and-rate-limit logging and the token bucket behind rate limits."""

from __future__ import annotations

import logging

import pytest

from navtest import ratelog
from navtest.ratelog import RateLog, TokenBucket


def test_ratelog_counts_every_hit_and_logs_one_line_per_kind_and_period(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    clock = [100.0]
    monkeypatch.setattr(ratelog.time, "monotonic", lambda: clock[0])
    rl = RateLog(logging.getLogger("t.ratelog"), 5.0, prefix="r%1")
    with caplog.at_level(logging.INFO, logger="t.ratelog"):
        for i in range(1000):
            rl.hit("bad", logging.WARNING, "bad thing %d", i)
            rl.hit("other", logging.INFO, "other thing")
        clock[0] += 5.0
        assert rl.hit("bad", logging.WARNING, "bad thing %d", 1000)
    assert rl.counts == {"bad": 1001, "other": 1000}
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        "r%1: bad thing 0",
        "r%1: other thing",
        "r%1: bad thing 1000 (999 more like it)",
    ]


def test_ratelog_kinds_are_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ratelog.time, "monotonic", lambda: 1.0)
    rl = RateLog(logging.getLogger("t.ratelog2"), 5.0)
    logged = sum(rl.hit(f"k{i}", logging.DEBUG, "x") for i in range(5000))
    assert logged == ratelog.MAX_KINDS + 1 and len(rl._last_t) == ratelog.MAX_KINDS + 1


def test_token_bucket_bursts_then_keeps_its_rate() -> None:
    b = TokenBucket(rate_per_s=10.0, burst=5)
    assert sum(b.take(0.0) for _ in range(100)) == 5
    assert sum(b.take(0.5) for _ in range(100)) == 5  # 0.5 s at 10/s, capped at the burst
    assert sum(b.take(0.65) for _ in range(100)) == 1
    assert not b.take(0.65)
