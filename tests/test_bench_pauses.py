"""bench/pauses.py: the machine-pause probe's maths (the floor a zero-cost handler would see),
its interval bookkeeping, and one short real run of the probe."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
import pauses


def _simulated_quantile(d_ms: list[float], window_ms: float, q: float) -> float:
    """The same quantile by brute force: events on a fine uniform grid, pauses laid end to
    end from the start of the window, each event waiting out the rest of its pause."""
    t = np.arange(0.0, window_ms, 0.01) + 0.005
    wait = np.zeros_like(t)
    s = 0.0
    for d in d_ms:
        m = (t >= s) & (t < s + d)
        wait[m] = s + d - t[m]
        s += d
    return float(np.quantile(wait, q))


def test_floor_of_one_pause_is_closed_form() -> None:
    # one pause of d in T: P(wait > x) = (d - x) / T, so the q-quantile is d - (1 - q) T
    assert abs(pauses.floor_ms(np.array([100.0]), 10_000.0, 0.99) - 0.0) < 1e-9  # 1 % exactly
    assert abs(pauses.floor_ms(np.array([150.0]), 10_000.0, 0.99) - 50.0) < 1e-6
    assert abs(pauses.floor_ms(np.array([150.0]), 10_000.0, 0.999) - 140.0) < 1e-6
    assert pauses.floor_ms(np.array([]), 10_000.0, 0.99) == 0.0
    assert pauses.floor_ms(np.array([5.0, 5.0]), 10_000.0, 0.99) == 0.0


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(0.5, 200.0), min_size=1, max_size=12),
    st.sampled_from([0.9, 0.99, 0.999]),
)
def test_floor_equals_brute_force(d: list[float], q: float) -> None:
    window = 3 * sum(d) + 100.0
    want = _simulated_quantile(d, window, q)
    got = pauses.floor_ms(np.array(d), window, q)
    assert abs(got - want) < 0.05


def test_intersection_and_hits() -> None:
    a = [(0, 10), (20, 30), (40, 50)]
    b = [(5, 25), (45, 60)]
    assert pauses._intersect(a, b) == [(5, 10), (20, 25), (45, 50)]
    assert pauses._intersect(a, []) == []
    p = pauses.PauseProbe(threshold_ms=0.0, enabled=False)
    p.per_cpu = [{"cpu": 0, "fifo": True, "gaps": a}, {"cpu": 1, "fifo": True, "gaps": b}]
    assert p.vm_pauses(0, 100) == [(5, 10), (20, 25), (45, 50)]
    assert p.vm_pauses(7, 46) == [(7, 10), (20, 25), (45, 46)]  # clipped to the window
    hit = p.hit(np.array([0, 11, 11, 26, 49]), np.array([4, 19, 21, 44, 70]), 0, 100)
    assert hit.tolist() == [False, False, True, False, True]
    rep = p.report(0, 100, targets_ms=(1e-6,))
    assert rep["vm_pauses"] == 3 and rep["cpu_paused_ms"] == {"0": 0.0, "1": 0.0}
    # events (latency ms, receipt ns): late ones split by whether a pause was on their path
    att = p.attribute([4e-6, 8e-6, 2e-6, 9e-6], [4, 19, 60, 49], 0, 100, 5e-6)
    assert att["late_events"] == 2  # 8e-6 ms (path 11..19, no pause) and 9e-6 ms (40..49)
    assert att["late_events_with_vm_pause"] == 1  # the one over 45..50
    assert att["p99_no_vm_pause_ms"] == pytest.approx(np.percentile([4e-6, 8e-6, 2e-6], 99))
    assert att["vm_pauses"] == rep["vm_pauses"]
    # a process pinned to CPU 1 also stops whenever CPU 1 alone does (b's stalls, which hold
    # a's: the union is taken before looking for the first stall ending after each start)
    assert pauses._union(a, b) == [(0, 30), (40, 60)]
    hit1 = p.hit(np.array([0, 11, 11, 26, 49]), np.array([4, 19, 21, 44, 70]), 0, 100, (1,))
    assert hit1.tolist() == [False, True, True, False, True]
    assert p.cpu_stalls(1, 0, 50) == [(5, 25), (45, 50)] and p.cpu_stalls(7, 0, 50) == []
    att1 = p.attribute([4e-6, 8e-6, 2e-6, 9e-6], [4, 19, 60, 49], 0, 100, 5e-6, (1,))
    assert att1["late_events_with_vm_pause"] == 2  # 11..19 lies in CPU 1's stall 5..25
    assert pauses.PauseProbe(enabled=False, cpus={1, 0}).cpus == [0, 1]
    # the stalls a process pinned to CPU 1 sees, and its queued floor over them
    # (the whole-VM pauses, all inside CPU 1's own stalls here)
    assert p.stalls(0, 100, (1,)) == [(5, 25), (45, 60)]
    assert p.stalls(0, 100) == p.vm_pauses(0, 100)
    assert p.queued_floor(0, 100, 0.0, (1,), 0.5) == pauses.queued_floor_ms(
        [(5, 25), (45, 60)], 0, 100, 0.0, 0.5
    )
    # pauses >= min_ms on the path or ending within before_ns before it (their backlog)
    q = pauses.PauseProbe(threshold_ms=0.0, enabled=False)
    ms = 1_000_000
    q.per_cpu = [
        {"cpu": 0, "fifo": True, "gaps": [(100 * ms, 120 * ms), (300 * ms, 302 * ms)]},
        {"cpu": 1, "fifo": True, "gaps": [(100 * ms, 120 * ms), (300 * ms, 302 * ms)]},
    ]
    start = np.array([110, 150, 150, 400, 700]) * ms
    end = start + 5 * ms
    calm = ~q.hit(start, end, 0, 1000 * ms, before_ns=100 * ms, min_ms=10.0)
    # on the pause; 30 ms after it; (same); 98 ms after a 2 ms pause (too short); well after
    assert calm.tolist() == [False, False, False, True, True]
    assert (~q.hit(start, end, 0, 1000 * ms, before_ns=10 * ms, min_ms=10.0)).tolist() == [
        False, True, True, True, True]  # fmt: skip


def _fifo_queue_waits(
    stalls_ms: list[tuple[float, float]],
    window_ms: float,
    load: float,
    every_ms: float,
    upstream_ms: list[tuple[float, float]] = (),  # type: ignore[assignment]
) -> np.ndarray:
    """The waits (ms) of a first-come-first-served queue simulated event by event: one event
    every `every_ms`, each needing load x every_ms of CPU, the CPU standing still in
    `stalls_ms`; an event sent in one of `upstream_ms` reaches the queue at its end. Events
    not done by the window's end are left out."""

    def advance(t: float, work: float) -> float:
        """When the server, free from t, has done `work` (ms) of it."""
        for s, e in stalls_ms:
            if e <= t:
                continue
            if t + work <= s:
                break
            if t < s:
                work -= s - t
            t = e
        return t + work

    cost = load * every_ms
    waits = []
    free = 0.0
    for k in range(int(window_ms / every_ms)):
        arrive = k * every_ms
        reach = next((e for s, e in upstream_ms if s <= arrive < e), arrive)
        # at least a sliver of progress, as the model's 1 ns: arriving in a stall waits it out
        free = advance(max(free, reach), max(cost, 1e-6))
        if free <= window_ms:
            waits.append(free - arrive)
    return np.array(waits)


def test_queued_floor_of_stalls_apart_is_the_floor_of_a_shorter_window() -> None:
    # P(wait > x) = sum max(0, d - x) / ((1 - load) T): one stall of 200 ms in 10 s
    ms = 1_000_000
    st1 = [(1000 * ms, 1200 * ms)]
    for load, want in ((0.0, 100.0), (0.5, 150.0), (0.85, 185.0)):
        got = pauses.queued_floor_ms(st1, 0, 10_000 * ms, load, 0.99)
        assert got == pytest.approx(want, abs=0.3), load
    assert pauses.queued_floor_ms([], 0, 10_000 * ms, 0.9, 0.99) == pytest.approx(0.0, abs=0.2)
    # the busiest handler within 150 ms there: 200 - 0.01 (1 - load) 10,000 <= 150 -> 0.5
    ml = pauses.max_load_ms(st1, 0, 10_000 * ms, 150.0, 0.99)
    assert ml is not None and 0.48 <= ml <= 0.5
    assert pauses.max_load_ms(st1, 0, 10_000 * ms, 50.0, 0.99) is None  # zero-cost: 100 ms
    assert pauses.max_load_ms(st1, 0, 10_000 * ms, 500.0, 0.99) == 0.99
    with pytest.raises(ValueError, match=r"load 1\.0"):
        pauses.queued_floor_ms(st1, 0, 10_000 * ms, 1.0, 0.99)


def _merged(spots: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Stalls (ms) at fractions of 3 s with these lengths, sorted and disjoint."""
    merged: list[tuple[float, float]] = []
    for s, e in sorted((3000.0 * a, 3000.0 * a + d) for a, d in spots):
        if merged and s <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], e))
        else:
            merged.append((s, e))
    return merged


def _ns(stalls_ms: list[tuple[float, float]]) -> list[tuple[int, int]]:
    return [(round(s * 1e6), round(e * 1e6)) for s, e in stalls_ms]


_STALLS = st.lists(st.tuples(st.floats(0.0, 1.0), st.floats(3.0, 150.0)), max_size=6)


@settings(max_examples=30, deadline=None)
@given(_STALLS.filter(bool), _STALLS, st.floats(0.0, 0.9), st.sampled_from([0.9, 0.99]))
def test_queued_waits_equal_an_event_by_event_queue(
    spots: list[tuple[float, float]],
    up_spots: list[tuple[float, float]],
    load: float,
    q: float,
) -> None:
    # stalls anywhere (overlapping backlogs included) in a 4 s window, with and without stalls
    # upstream, against a queue simulated one event per 0.5 ms
    window_ms = 4000.0
    merged, up = _merged(spots), _merged(up_spots)
    want = _fifo_queue_waits(merged, window_ms, load, 0.5, up)
    got = pauses.queued_waits_ms(_ns(merged), 0, round(window_ms * 1e6), load, _ns(up))
    assert abs(float(np.quantile(got, q)) - float(np.quantile(want, q))) < 1.0
    assert abs(got.max() - want.max()) < 1.0
    # and the zero-cost floor of `floor_ms` is its load-0 case
    if load == 0.0 and not up:
        d = np.array([e - s for s, e in merged])
        assert abs(float(np.quantile(got, q)) - pauses.floor_ms(d, window_ms, q)) < 0.5


def test_slow_spells_from_the_timed_work() -> None:
    ms = 1_000_000
    # a sample every 10 ms of 40 us of work; 30-60 ms ran at a third of the speed, and the
    # sample at 100 ms overlapped a stall (so it measured the stall, and is left out)
    work = [(t * ms, 40_000) for t in range(0, 200, 10)]
    for i in (3, 4, 5):
        work[i] = (work[i][0], 120_000)
    work[10] = (100 * ms, 5 * ms)
    p = pauses.PauseProbe(enabled=False)
    p.per_cpu = [{"cpu": 0, "fifo": True, "gaps": [(100 * ms + 1, 104 * ms)], "work": work},
                 {"cpu": 1, "fifo": True, "gaps": [], "work": [(0, 40_000)] * 3}]  # fmt: skip
    sl = p.slow(0, 0, 200 * ms)
    assert sl["slow_pct"] == pytest.approx(100 * 3 / 19, abs=0.01)
    assert sl["longest_ms"] == 30.0 and sl["speed_p10"] < 0.5
    assert sl["work_us"] == 40.0
    assert p.slow(0, 0, 30 * ms) == {
        "slow_pct": 0.0, "longest_ms": 0.0, "speed_p10": 1.0, "work_us": 40.0
    }  # fmt: skip
    assert p.slow(1, 0, 10 * ms)["slow_pct"] == 0.0
    assert p.slow(7, 0, 10 * ms)["slow_pct"] == 0.0  # a CPU not probed
    line = pauses.describe_slow({"0": sl, "1": p.slow(1, 0, 10 * ms)}, " of the window")
    assert (
        "CPU 0 15.8 % of the window (longest 30 ms, speed p10 0.33; its timed work 40.0 us)" in line
    )
    assert line.startswith("ran slow without standing still (the probe's timed work > 1.6 x")


def test_probe_runs_and_reports() -> None:
    with pauses.PauseProbe() as probe:
        t0 = time.time_ns()
        time.sleep(1.0)
        t1 = time.time_ns()
    rep = probe.report(t0, t1, targets_ms=(10.0, 50.0))
    assert len(probe.per_cpu) == len(probe.cpus)
    assert all(len(d["work"]) >= 20 for d in probe.per_cpu)  # a sample every ~10 ms
    assert 0.9 <= rep["window_s"] <= 1.5
    assert 0.0 <= rep["vm_paused_pct"] <= 100.0
    assert set(rep) >= {"floor_p99_ms", "share_over_10ms_pct", "share_over_50ms_pct"}
    line = pauses.describe(rep, 10.0)
    assert "zero-cost handler" in line
