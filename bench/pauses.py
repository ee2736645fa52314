"""This machine's own stalls: moments when its virtual CPUs do not run at all.

This VM's host deschedules its vCPUs now and then, for tens of milliseconds and more. Inside the
VM nothing can see it coming and no process can avoid it. A latency benchmark on this machine
measures those pauses as well as our code, so each benchmark that reports a tail latency runs a
probe beside itself and reports what the machine alone would have cost an ideal, zero-cost
handler in the same window.

The probe: one process per CPU, pinned to that CPU and run SCHED_FIFO (as root; otherwise at
normal priority, which the probe reports), sleeping 1 ms in a loop and noting every wake-up more
than `threshold` late. A SCHED_FIFO task pinned to a CPU is run by the guest's scheduler the
moment its timer fires, so a late wake-up means that vCPU was not running. The moments when
*every* CPU is late at once are pauses of the whole VM: nothing in it runs.

What a pause costs (`floor_ms`): an event (a fix, a correction) arriving at a uniformly random
moment of the window waits out the rest of any whole-VM pause it falls into. Over pauses of
lengths d_i in a window T, P(wait > x) = sum_i max(0, d_i - x) / T; the quantile q of that wait
is the latency floor of this machine in that window. It is a lower bound: it leaves out pauses of
single vCPUs and the work that piles up behind each pause.

Both are in `queued_floor_ms`: the same events at a server that stands still whenever its own
CPU does (`PauseProbe.stalls`: the whole-VM pauses and that CPU's own) and is busy `load` of
the time, serving first come, first served. Each stall of d leaves a backlog of load x d that
drains at 1 - load of the speed: for stalls apart from one another, P(wait > x) =
sum_i max(0, d_i - x) / ((1 - load) T), the floor of a window (1 - load) times as long. So a
handler at 85 % load is held past a target ~7 times as often as a zero-cost one.

Use: `with PauseProbe() as probe: ...`, then `probe.report(t0_ns, t1_ns)` or, for events with
their latencies, `probe.attribute(...)`; all times
`time.time_ns()` (the clock the benchmarks' latency logs use). Run alone:
`.venv/bin/python bench/bench_machine.py`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

THRESHOLD_MS = 3.0
SLEEP_S = 0.001
#: every this many wake-ups the probe also times a fixed piece of work (~40 us), to see the
#: CPU run slower without standing still (the host sharing the core, its clock lowered): a
#: server on such a CPU falls behind as surely as in a stall, and no wake-up is late
WORK_EVERY = 10
WORK_N = 1500
#: a work sample this many times its CPU's median marks a slow spell (`PauseProbe.slow`)
SLOW_FACTOR = 1.6
#: `PauseProbe.slow` of a window without work samples
_NOT_SLOW = {"slow_pct": 0.0, "longest_ms": 0.0, "speed_p10": 1.0, "work_us": 0.0}


def _probe_main(cpu: int, out: str, threshold_ms: float) -> int:
    """One CPU's probe (a process of its own: no GIL shared with anything)."""
    os.sched_setaffinity(0, {cpu})
    fifo = True
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except (PermissionError, OSError):
        fifo = False
    stop = False

    def on_term(_s: int, _f: Any) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    late_ns = int((SLEEP_S * 1e3 + threshold_ms) * 1e6)
    sleep_ns = int(SLEEP_S * 1e9)
    gaps: list[tuple[int, int]] = []
    work: list[tuple[int, int]] = []  # (time.time_ns() at its start, its duration ns)
    t_start = time.time_ns()
    t = t_start
    k = 0
    clock = time.perf_counter_ns
    while not stop:
        time.sleep(SLEEP_S)
        t2 = time.time_ns()
        if t2 - t > late_ns:
            gaps.append((t + sleep_ns, t2))
        k += 1
        if k % WORK_EVERY == 0:
            w0 = clock()
            x = 0
            for i in range(WORK_N):
                x += i
            work.append((t2, clock() - w0))
        t = t2
    Path(out).write_text(
        json.dumps(
            {"cpu": cpu, "fifo": fifo, "t0_ns": t_start, "t1_ns": t, "gaps": gaps, "work": work}
        )
    )
    return 0


def end_procs(procs: list[subprocess.Popen[bytes]], timeout_s: float = 30.0) -> None:
    """End child processes the benchmark started: SIGTERM to each still running, then wait;
    one that has not ended after `timeout_s` is killed."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def _intersect(a: list[tuple[int, int]], b: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Intervals covered by both sorted interval lists."""
    out: list[tuple[int, int]] = []
    i = j = 0
    while i < len(a) and j < len(b):
        s = max(a[i][0], b[j][0])
        e = min(a[i][1], b[j][1])
        if e > s:
            out.append((s, e))
        if a[i][1] < b[j][1]:
            i += 1
        else:
            j += 1
    return out


def _union(a: list[tuple[int, int]], b: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Intervals covered by either list, sorted and disjoint."""
    out: list[tuple[int, int]] = []
    for s, e in sorted(a + b):
        if out and s <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], e))
        else:
            out.append((s, e))
    return out


def floor_ms(durations_ms: np.ndarray, window_ms: float, q: float) -> float:
    """The q-quantile of the wait of a uniformly timed event in a window with these pauses."""
    d = np.asarray(durations_ms, dtype=float)
    tail = (1.0 - q) * window_ms
    if d.size == 0 or window_ms <= 0 or float(d.sum()) <= tail:
        return 0.0
    lo, hi = 0.0, float(d.max())
    for _ in range(60):  # P(wait > x) falls with x: bisect for P = 1 - q
        mid = 0.5 * (lo + hi)
        if float(np.maximum(d - mid, 0.0).sum()) > tail:
            lo = mid
        else:
            hi = mid
    return hi


def queued_waits_ms(
    stalls: list[tuple[int, int]],
    t0_ns: int,
    t1_ns: int,
    load: float,
    upstream: list[tuple[int, int]] | None = None,
    step_ns: int = 100_000,
) -> np.ndarray:
    """The waits (ms) of events arriving uniformly over [t0, t1] at a server that works
    through them first come, first served, whose CPU stands still during `stalls` (sorted,
    disjoint) and runs at full speed otherwise, and which is busy `load` of the time (CPU s
    of work per s, arriving evenly: the fluid model of a queue).

    An event waits for the work ahead of it (the backlog when it arrives) and for the server
    to make progress at all: arriving in a stall, it waits out the rest of the stall. So with
    `load` 0 this is the zero-cost floor of `floor_ms`, for any one CPU's stalls; with a load,
    each stall of d also leaves a backlog of `load` x d, which drains at 1 - `load` of the
    speed, so the waits after it fall back to zero only about d x `load` / (1 - `load`) after
    it ends.

    `upstream`: stalls of a zero-cost stage the events pass first (the CPU of their senders
    and of the router between): an event arriving in one reaches the server at its end,
    together with every other event held there. Events whose wait runs past the end of the
    window are left out (their wait is not known). Grid of `step_ns` (0.1 ms)."""
    if not 0.0 <= load < 1.0:
        raise ValueError(f"load {load!r}: expected a busy share in [0, 1)")
    n = max(1, (t1_ns - t0_ns) // step_ns)
    g = t0_ns + step_ns * np.arange(n + 1, dtype=np.int64)
    # stalled time in [t0, g] at every grid point, then the service given by each point
    stalled = np.zeros(n + 1, dtype=np.float64)
    for s, e in stalls:
        s, e = max(s, t0_ns), min(e, t1_ns)
        if e > s:
            stalled += np.clip(g - s, 0, e - s)
    served = (g - t0_ns).astype(np.float64) - stalled
    # when each event reaches the server (non-decreasing), and the work arrived by each point
    reach = g.copy()
    for s, e in upstream or ():
        reach[(g >= s) & (g < e)] = e
    work = load * step_ns
    arrived = work * np.searchsorted(reach, g, side="right").astype(np.float64)
    # work done by each point: the service less the backlog (the free walk work-in minus
    # service, reflected at zero: Lindley), which is the service plus the walk's lowest point
    departed = served + np.minimum(np.minimum.accumulate(arrived - served), 0.0)
    # event k is done once the work up to its own has departed (to 1 ns: rounding), and the
    # server has made some progress (1 ns) since it arrived
    k_at = np.minimum(np.searchsorted(g, reach, side="left"), n)
    own = work * np.arange(1, n + 2, dtype=np.float64)
    done_at = np.maximum(
        np.searchsorted(departed, own - 1.0, side="left"),
        np.searchsorted(served, served[k_at] + 1.0, side="left"),
    )
    ok = done_at <= n
    return (g[np.minimum(done_at, n)][ok] - g[ok]).astype(np.float64) / 1e6


def queued_floor_ms(
    stalls: list[tuple[int, int]],
    t0_ns: int,
    t1_ns: int,
    load: float,
    q: float,
    upstream: list[tuple[int, int]] | None = None,
) -> float:
    """The q-quantile of `queued_waits_ms`: the latency no first-come-first-served handler of
    that load on that CPU can beat in that window."""
    w = queued_waits_ms(stalls, t0_ns, t1_ns, load, upstream)
    return float(np.quantile(w, q)) if w.size else 0.0


def max_load_ms(
    stalls: list[tuple[int, int]],
    t0_ns: int,
    t1_ns: int,
    target_ms: float,
    q: float,
    upstream: list[tuple[int, int]] | None = None,
) -> float | None:
    """The highest load (to 1 %) at which `queued_floor_ms` stays within `target_ms`: the
    busiest first-come-first-served handler that could meet the target in that window. None
    when not even a zero-cost one can."""

    def fits(load: float) -> bool:
        return queued_floor_ms(stalls, t0_ns, t1_ns, load, q, upstream) <= target_ms

    if not fits(0.0):
        return None
    lo, hi = 0.0, 0.99  # the p99 grows with the load: bisect for where it crosses the target
    if fits(hi):
        return hi
    while hi - lo > 0.01:
        mid = 0.5 * (lo + hi)
        if fits(mid):
            lo = mid
        else:
            hi = mid
    return lo


class PauseProbe:
    """Probes on every CPU this process may use, for the life of the `with` block."""

    def __init__(
        self,
        threshold_ms: float = THRESHOLD_MS,
        enabled: bool = True,
        cpus: set[int] | None = None,
    ) -> None:
        self.threshold_ms = threshold_ms
        #: off (`--no-probe` of the benchmarks): no probe runs, and every figure is empty
        self.enabled = enabled
        self._dir = Path(tempfile.mkdtemp(prefix="navtest-pauses-"))
        self._procs: list[subprocess.Popen[bytes]] = []
        #: the CPUs probed: by default those this process may use (a benchmark that pins
        #: itself away from the CPU under test passes every CPU of the machine)
        self.cpus = sorted(cpus if cpus is not None else os.sched_getaffinity(0))
        self.per_cpu: list[dict[str, Any]] = []

    def __enter__(self) -> PauseProbe:
        for cpu in self.cpus if self.enabled else ():
            self._procs.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        __file__,
                        "--probe",
                        str(cpu),
                        str(self._dir / f"cpu{cpu}.json"),
                        str(self.threshold_ms),
                    ]
                )
            )
        if self.enabled:
            time.sleep(0.3)
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        if not self._procs:
            return
        end_procs(self._procs, 10.0)
        self._procs = []
        self.per_cpu = []
        for cpu in self.cpus:
            f = self._dir / f"cpu{cpu}.json"
            if f.exists():
                d = json.loads(f.read_text())
                d["gaps"] = [tuple(g) for g in d["gaps"]]
                self.per_cpu.append(d)

    def vm_pauses(self, t0_ns: int, t1_ns: int) -> list[tuple[int, int]]:
        """Moments in [t0, t1] when every CPU was paused (the whole VM stood still)."""
        if not self.per_cpu:
            return []
        common = self.per_cpu[0]["gaps"]
        for d in self.per_cpu[1:]:
            common = _intersect(common, d["gaps"])
        out = []
        for s, e in common:
            s, e = max(s, t0_ns), min(e, t1_ns)
            if e - s >= self.threshold_ms * 1e6:
                out.append((s, e))
        return out

    def cpu_stalls(self, cpu: int, t0_ns: int, t1_ns: int) -> list[tuple[int, int]]:
        """Moments in [t0, t1] when this one CPU did not run (the others may have)."""
        for d in self.per_cpu:
            if d["cpu"] == cpu:
                return [(max(s, t0_ns), min(e, t1_ns)) for s, e in d["gaps"]
                        if e > t0_ns and s < t1_ns]  # fmt: skip
        return []

    def report(self, t0_ns: int, t1_ns: int, targets_ms: tuple[float, ...] = ()) -> dict[str, Any]:
        """Figures for the window [t0, t1]: whole-VM pauses and this machine's latency floor."""
        window_ms = (t1_ns - t0_ns) / 1e6
        vm = self.vm_pauses(t0_ns, t1_ns)
        d = np.array([(e - s) / 1e6 for s, e in vm])
        per_cpu = {}
        per_cpu_longest = {}
        for c in self.per_cpu:
            g = self.cpu_stalls(c["cpu"], t0_ns, t1_ns)
            per_cpu[str(c["cpu"])] = round(sum(e - s for s, e in g) / 1e6, 1)
            per_cpu_longest[str(c["cpu"])] = round(max((e - s for s, e in g), default=0) / 1e6, 1)
        rep: dict[str, Any] = {
            "window_s": round(window_ms / 1e3, 1),
            "probe_sched_fifo": all(c.get("fifo") for c in self.per_cpu),
            "vm_pauses": int(d.size),
            "vm_paused_ms": round(float(d.sum()), 1) if d.size else 0.0,
            "vm_paused_pct": round(100.0 * float(d.sum()) / window_ms, 2) if d.size else 0.0,
            "vm_longest_ms": round(float(d.max()), 1) if d.size else 0.0,
            "vm_pauses_over_10ms": int((d > 10).sum()),
            "vm_pauses_over_50ms": int((d > 50).sum()),
            "cpu_paused_ms": per_cpu,
            "cpu_longest_ms": per_cpu_longest,
            "floor_p99_ms": round(floor_ms(d, window_ms, 0.99), 1),
            "floor_p999_ms": round(floor_ms(d, window_ms, 0.999), 1),
        }
        for t in targets_ms:
            # share of uniformly timed events that the pauses alone hold back longer than t
            rep[f"share_over_{t:g}ms_pct"] = (
                round(100.0 * float(np.maximum(d - t, 0).sum()) / window_ms, 2) if d.size else 0.0
            )
        return rep

    def slow(self, cpu: int, t0_ns: int, t1_ns: int) -> dict[str, float]:
        """How much of [t0, t1] this CPU ran slow without standing still: the probe's timed
        work took over `SLOW_FACTOR` times its median on that CPU (the probe runs SCHED_FIFO,
        so nothing in the VM can have delayed it; samples in a stall are left out, as the
        stalls count them). Each sample stands for the `WORK_EVERY` ms after it.
        {"slow_pct", "longest_ms" (a run of slow samples), "speed_p10" (the 10th percentile
        of median / duration: 1.0 at full speed), "work_us" (the work's median in [t0, t1]:
        compared across windows, how fast the CPU ran in each, which no share within one
        window shows when the whole window ran slow)}."""
        for d in self.per_cpu:
            if d["cpu"] != cpu or not d.get("work"):
                continue
            w = np.asarray(d["work"], dtype=np.int64).reshape(-1, 2)
            med = float(np.median(w[:, 1]))
            sel = w[(w[:, 0] >= t0_ns) & (w[:, 0] < t1_ns)]
            gaps = np.asarray(d["gaps"], dtype=np.int64).reshape(-1, 2)
            if len(gaps) and len(sel):
                # a sample whose work overlapped a stall measured the stall, not the speed
                s0, s1 = sel[:, 0], sel[:, 0] + sel[:, 1]
                hit = np.zeros(len(sel), dtype=bool)
                for a, b in gaps:
                    hit |= (s0 < b) & (s1 > a)
                sel = sel[~hit]
            if not len(sel):
                return dict(_NOT_SLOW)
            slow = sel[:, 1] > SLOW_FACTOR * med
            longest = run = 0
            for x in slow.tolist():
                run = run + 1 if x else 0
                longest = max(longest, run)
            step_ms = WORK_EVERY * SLEEP_S * 1e3
            return {
                "slow_pct": round(100.0 * float(slow.mean()), 2),
                "longest_ms": longest * step_ms,
                "speed_p10": round(float(np.percentile(med / sel[:, 1], 10)), 2),
                "work_us": round(float(np.median(sel[:, 1])) / 1e3, 1),
            }
        return dict(_NOT_SLOW)

    def stalls(self, t0_ns: int, t1_ns: int, cpus: tuple[int, ...] = ()) -> list[tuple[int, int]]:
        """The whole-VM pauses of [t0, t1], joined with the stalls of `cpus` (sorted, disjoint):
        when a process pinned to `cpus` cannot run."""
        vm = self.vm_pauses(t0_ns, t1_ns)
        for c in cpus:
            vm = _union(vm, self.cpu_stalls(c, t0_ns, t1_ns))
        return vm

    def _model_stalls(
        self, t0_ns: int, t1_ns: int, cpus: tuple[int, ...], upstream_cpus: tuple[int, ...]
    ) -> tuple[list[tuple[int, int]], list[tuple[int, int]] | None]:
        """The queueing model's stalls: the server's (`stalls` of `cpus`), and upstream those
        of `upstream_cpus` (None without any)."""
        up = self.stalls(t0_ns, t1_ns, upstream_cpus) if upstream_cpus else None
        return self.stalls(t0_ns, t1_ns, cpus), up

    def queued_floor(
        self,
        t0_ns: int,
        t1_ns: int,
        load: float,
        cpus: tuple[int, ...] = (),
        q: float = 0.99,
        upstream_cpus: tuple[int, ...] = (),
    ) -> float:
        """`queued_floor_ms` over the stalls a process on `cpus` sees (`stalls`), for events
        that first pass processes on `upstream_cpus` (their senders, pinned there: the stalls
        of those CPUs hold them back)."""
        st, up = self._model_stalls(t0_ns, t1_ns, cpus, upstream_cpus)
        return queued_floor_ms(st, t0_ns, t1_ns, load, q, up)

    def max_load(
        self,
        t0_ns: int,
        t1_ns: int,
        target_ms: float,
        cpus: tuple[int, ...] = (),
        q: float = 0.99,
        upstream_cpus: tuple[int, ...] = (),
    ) -> float | None:
        """`max_load_ms` over the same stalls as `queued_floor`."""
        st, up = self._model_stalls(t0_ns, t1_ns, cpus, upstream_cpus)
        return max_load_ms(st, t0_ns, t1_ns, target_ms, q, up)

    def hit(
        self,
        start_ns: np.ndarray,
        end_ns: np.ndarray,
        t0_ns: int,
        t1_ns: int,
        cpus: tuple[int, ...] = (),
        *,
        before_ns: int = 0,
        min_ms: float = 0.0,
    ) -> np.ndarray:
        """For each [start, end] (an event's path: sent -> received), whether a whole-VM pause
        of the window overlapped it, or a stall of one of `cpus` (the CPUs a pinned process
        under test runs on: it stops whenever they do). With `before_ns`, a pause ending that
        long before the start counts too (the backlog it leaves behind); with `min_ms`, only
        pauses that long or longer count."""
        vm = self.stalls(t0_ns, t1_ns, cpus)
        if min_ms > 0:
            vm = [p for p in vm if p[1] - p[0] >= min_ms * 1e6]
        return self._overlaps(
            vm,
            np.asarray(start_ns, dtype=np.int64) - before_ns,
            np.asarray(end_ns, dtype=np.int64),
        )

    @staticmethod
    def _overlaps(vm: list[tuple[int, int]], start: np.ndarray, end: np.ndarray) -> np.ndarray:
        """For each [start, end], whether an interval of `vm` (sorted, disjoint) overlaps it."""
        out = np.zeros(np.shape(start), dtype=bool)
        if not vm:
            return out
        s = np.array([p[0] for p in vm], dtype=np.int64)
        e = np.array([p[1] for p in vm], dtype=np.int64)
        # the first pause ending after the event's start; it overlaps if it begins before the end
        k = np.searchsorted(e, start, side="right")
        ok = k < len(s)
        kk = np.minimum(k, len(s) - 1)
        out[ok] = s[kk[ok]] < end[ok]
        return out

    def attribute(
        self,
        latency_ms: npt.ArrayLike,
        received_ns: npt.ArrayLike,
        t0_ns: int,
        t1_ns: int,
        target_ms: float,
        cpus: tuple[int, ...] = (),
    ) -> dict[str, Any]:
        """`report` for the window, plus, for events received at `received_ns` after
        `latency_ms`: how many took >= target_ms ("late_events"), how many of those had a
        whole-VM pause (or a stall of one of `cpus`, see `hit`) between sending and receipt
        ("late_events_with_vm_pause"), the p99 of the events with no such pause
        ("p99_no_vm_pause_ms", None if there are none), and the same for the events clear
        of pauses of 10 ms or more on their path or in the 0.5 s before it, and so of their
        backlog ("settled_events", "p99_settled_ms")."""
        lat = np.asarray(latency_ms, dtype=float)
        rx = np.asarray(received_ns, dtype=np.int64)
        sent = rx - (lat * 1e6).astype(np.int64)
        hit = self.hit(sent, rx, t0_ns, t1_ns, cpus)
        rep = self.report(t0_ns, t1_ns, targets_ms=(target_ms,))
        late = lat >= target_ms
        rep["late_events"] = int(late.sum())
        rep["late_events_with_vm_pause"] = int((late & hit).sum())
        rep["p99_no_vm_pause_ms"] = float(np.percentile(lat[~hit], 99)) if (~hit).any() else None
        # clear of pauses >= 10 ms on the path and in the 0.5 s before it (their backlog)
        calm = ~self.hit(sent, rx, t0_ns, t1_ns, cpus, before_ns=500_000_000, min_ms=10.0)
        rep["settled_events"] = int(calm.sum())
        rep["p99_settled_ms"] = float(np.percentile(lat[calm], 99)) if calm.any() else None
        return rep


def describe_slow(per_cpu: dict[str, dict[str, float]], share_of: str = "") -> str:
    """One line of `PauseProbe.slow`'s figures for each CPU (keyed by CPU number);
    `share_of` follows each share (e.g. " of the window")."""
    return (
        f"ran slow without standing still (the probe's timed work > {SLOW_FACTOR:g} x its "
        "median): "
        + "; ".join(
            f"CPU {c} {v['slow_pct']:.1f} %{share_of} (longest {v['longest_ms']:.0f} ms, speed "
            f"p10 {v['speed_p10']:.2f}; its timed work {v['work_us']:.1f} us)"
            for c, v in sorted(per_cpu.items())
        )
    )


def describe(rep: dict[str, Any], target_ms: float | None = None) -> str:
    """One line of the figures of `PauseProbe.report`."""
    s = (
        f"machine: the whole VM stood still {rep['vm_pauses']} times for >= {THRESHOLD_MS:g} ms "
        f"({rep['vm_paused_ms']:.0f} ms, {rep['vm_paused_pct']:.1f} % of {rep['window_s']:.0f} s; "
        f"longest {rep['vm_longest_ms']:.0f} ms, {rep['vm_pauses_over_50ms']} over 50 ms); "
        f"a zero-cost handler's p99 here: {rep['floor_p99_ms']:.1f} ms"
    )
    if target_ms is not None:
        key = f"share_over_{target_ms:g}ms_pct"
        if key in rep:
            s += f"; pauses alone hold {rep[key]:.2f} % of events past {target_ms:g} ms"
    if not rep["probe_sched_fifo"]:
        s += " (probe not SCHED_FIFO: figures include the guest's own scheduling)"
    return s


if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "--probe":
    sys.exit(_probe_main(int(sys.argv[2]), sys.argv[3], float(sys.argv[4])))
