"""navtest.pacing.Pacer on a fake clock: the UTC grid, the output delay, timeouts, stalls."""

from __future__ import annotations

import math

import pytest

from navtest.pacing import Pacer


class Clock:
    def __init__(self, t_s: float) -> None:
        self.t_s = t_s
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.t_s

    def sleep(self, s: float) -> None:
        self.slept.append(round(s, 9))
        self.t_s += s


def test_ticks_on_the_grid_after_the_delay() -> None:
    c = Clock(100.05)
    p = Pacer(0.2, delay_s=0.03, clock=c, sleep=c.sleep)
    assert p.wait() == pytest.approx(100.2)
    assert c.t_s == pytest.approx(100.23)
    assert p.wait() == pytest.approx(100.4) and c.t_s == pytest.approx(100.43)


def test_timeout_returns_none_after_sleeping_that_long() -> None:
    c = Clock(10.0)
    p = Pacer(1.0, clock=c, sleep=c.sleep)
    assert p.wait(0.1) == 10.0  # on a grid point: due now
    assert p.wait(0.1) is None and c.t_s == pytest.approx(10.1)
    assert p.wait(5.0) == 11.0


def test_a_stall_resumes_on_the_grid_or_bursts_within_max_behind() -> None:
    c = Clock(0.0)
    p = Pacer(0.1, max_behind_s=1.0, clock=c, sleep=c.sleep)
    assert p.wait() == 0.0
    c.t_s = 0.55  # 0.45 s late: within max_behind_s, the missed ticks come one by one
    assert [p.wait() for _ in range(3)] == pytest.approx([0.1, 0.2, 0.3])
    c.t_s = 5.05  # suspended for seconds: skip to the grid
    t = p.wait()
    assert t == pytest.approx(0.4)  # the one already due is released...
    assert p.next_s == pytest.approx(5.1)  # ...then ticking resumes on the grid
    strict = Pacer(1.0, max_behind_s=0.0, clock=c, sleep=c.sleep)
    c.t_s = 9.5
    assert strict.wait() == pytest.approx(6.0) and strict.next_s == pytest.approx(10.0)


def test_off_grid_starts_now_and_rejects_a_bad_period() -> None:
    c = Clock(3.3)
    p = Pacer(0.5, on_grid=False, max_behind_s=math.inf, clock=c, sleep=c.sleep)
    assert p.wait() == 3.3 and p.wait() == pytest.approx(3.8)
    with pytest.raises(ValueError, match="period"):
        Pacer(0.0)
