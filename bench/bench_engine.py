"""Benchmark of the metric engine (pure numpy, in memory).

1. 1,000,000 fixes (lat/lon FixArray in, ENU conversion included) of EVERY path kind and of a
   static test through `evaluate_run`: target < 1 s wall each (best of `--repeat` runs, as
   timeit does on a shared machine; the median is printed too).
2. The streaming form (`RunAccumulator`): throughput in fixes/s fed in chunks of 1 and of 100,
   with and without a snapshot every 10 updates (a live display at >= 2 Hz).

Prints every figure; exits 1 when a target is missed.
Usage: python bench/bench_engine.py [--fixes N] [--repeat K]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

from evaluator.metrics import RunAccumulator, evaluate_run
from evaluator.synthetic import simulate_path_run, simulate_static
from navtest.fixes import FixArray
from navtest.frame import Origin
from navtest.trial import (
    CirclePath,
    LinePath,
    PolygonPath,
    PolylinePath,
    RoverSpec,
    SinePath,
    StaticSpec,
    Trial,
)

ROVERS = (
    RoverSpec("circle", path=CirclePath((-30.0, 30.0), 8.0)),
    RoverSpec("line", path=LinePath((-60.0, -20.0), (0.0, -20.0))),
    RoverSpec("polygon", path=PolygonPath(((10, 0), (50, 0), (50, 40), (10, 40)))),
    RoverSpec(
        "polyline",
        path=PolylinePath(tuple((float(10 * i), float(5 * (i % 3))) for i in range(12))),
    ),
    RoverSpec(
        "polyline_closed",
        path=PolylinePath(((0, 0), (30, 0), (40, 20), (20, 35), (-5, 20)), closed=True),
    ),
    RoverSpec("sine", path=SinePath((-60, -45), 2.0, 10.0, 60.0, 90.0)),
    RoverSpec("sine_vertical", path=SinePath((-60, -45), 2.0, 10.0, 60.0, 30.0, "vertical")),
    RoverSpec("static", static=StaticSpec((-10.0, 10.0), capture_radius_m=1.5)),
)
TRIAL = Trial("bench", Origin(41.76, 123.42, 40.0), rovers=ROVERS)


def _fixes(rover: RoverSpec, n: int) -> FixArray:
    if rover.static is not None:
        parts = []
        k = 0
        total = 0
        while total < n:
            run, _t = simulate_static(TRIAL, rover, visits=50, seed=k, t0_ns=10**18 + k * 10**13)
            parts.append(run.fixes)
            total += len(run.fixes)
            k += 1
        return FixArray.concat(parts).take(slice(0, n))
    return simulate_path_run(
        TRIAL, rover, n_fixes=n, rate_hz=10.0, noise_m=0.02, tracking_error_m=0.3
    ).fixes


def bench_batch(n: int, repeat: int) -> bool:
    ok = True
    print(f"batch evaluate_run, {n:,} fixes per path kind (lat/lon in), best/median of {repeat}")
    for rover in ROVERS:
        fx = _fixes(rover, n)
        times = []
        cpus = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            c0 = time.process_time()
            evaluate_run(fx, rover, TRIAL)
            cpus.append(time.process_time() - c0)
            times.append(time.perf_counter() - t0)
        best, med = min(times), statistics.median(times)
        status = "ok" if best < 1.0 else "MISSED (target < 1 s)"
        ok &= best < 1.0
        print(
            f"  {rover.id:<16} best {best:6.3f} s  median {med:6.3f} s  CPU {min(cpus):6.3f} s  "
            f"{n / best / 1e6:5.2f} M fixes/s  {status}"
        )
    return ok


def bench_stream(n: int) -> None:
    rover = ROVERS[5]  # the sine: the costliest path model
    fx = _fixes(rover, n)
    for chunk in (1, 100):
        pieces = [fx.take(slice(i, i + chunk)) for i in range(0, n, chunk)]
        for snap_every in (0, 10):
            acc = RunAccumulator(rover, TRIAL)
            t0 = time.perf_counter()
            for i, p in enumerate(pieces):
                acc.update(p)
                if snap_every and i % snap_every == 0:
                    acc.snapshot()
            acc.snapshot()
            dt = time.perf_counter() - t0
            what = f"snapshot every {snap_every} updates" if snap_every else "one final snapshot"
            print(f"  streaming chunks of {chunk:>3}, {what:<27}: {n / dt:10,.0f} fixes/s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixes", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--stream-fixes", type=int, default=20_000)
    args = ap.parse_args()
    print(
        f"(machine shared with other jobs, load average {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores: wall times are noisy; best-of is the figure, CPU time beside)"
    )
    ok = bench_batch(args.fixes, args.repeat)
    bench_stream(args.stream_fixes)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
