"""Benchmark: matching 1,000,000 fixes to a 10,000-vertex planned path (target: < 5 s).

Paths: an open lawnmower-like polyline (a sine of 10,000 vertices, 0.2 m apart) and a closed
field boundary of 10,000 vertices (a wavy ring, point-in-polygon signs); fixes along them
with 5 cm noise plus 1 % outliers tens of metres off. Times the indexed matcher (what
`PolylineModel.match` runs), median of --repeat runs, and checks it equals brute force on a
sample (brute force on all 1e10 pairs would take minutes: its time is extrapolated from the
sample, and printed as such). CPU time is printed beside wall time: on a shared machine it is
the steadier figure.
Usage: python bench/bench_paths.py [--fixes N] [--vertices M] [--repeat R]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from evaluator.paths import PolylineModel

TARGET_S = 5.0


def _paths(m: int) -> dict[str, PolylineModel]:
    s = np.arange(m) * 0.2
    line = np.c_[s, 15.0 * np.sin(s / 25.0)]
    th = np.linspace(0.0, 2 * np.pi, m, endpoint=False)
    r = 150.0 + 8.0 * np.sin(12 * th)
    ring = np.c_[r * np.cos(th), r * np.sin(th)]
    return {
        "open polyline": PolylineModel(tuple(map(tuple, line)), False, "polyline"),
        "closed boundary": PolylineModel(tuple(map(tuple, ring)), True, "polygon"),
    }


def _fixes(model: PolylineModel, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    s = np.sort(rng.uniform(0.0, model.length_m, n))
    off = rng.normal(0.0, 0.05, n)
    out = rng.random(n) < 0.01
    off[out] = rng.uniform(-60.0, 60.0, int(out.sum()))
    e, nn = model.offset_points(s, off)
    return e, nn


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixes", type=int, default=1_000_000)
    ap.add_argument("--vertices", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    worst = 0.0
    for name, model in _paths(a.vertices).items():
        x, y = _fixes(model, a.fixes, rng)
        times = []
        cpu = []
        for _ in range(a.repeat):
            model._grid_cache = None  # time the index build too
            model._band_cache = None
            t0 = time.perf_counter()
            c0 = time.process_time()
            got = model.match(x, y)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        med = statistics.median(times)
        worst = max(worst, med)
        pick = rng.choice(a.fixes, 2000, replace=False)
        t0 = time.perf_counter()
        ref = model.match_brute(x[pick], y[pick])
        brute_s = (time.perf_counter() - t0) * a.fixes / pick.size
        same = all(
            np.array_equal(getattr(got, f)[pick], getattr(ref, f))
            for f in ("error_m", "tangent_deg", "s_m")
        )
        print(
            f"{name}: {a.fixes:,} fixes x {a.vertices:,} vertices: indexed "
            f"median {med:.2f} s wall (runs {', '.join(f'{t:.2f}' for t in times)}), "
            f"{statistics.median(cpu):.2f} s CPU; "
            f"brute force extrapolated from 2,000 fixes {brute_s:.0f} s; "
            f"equal to brute force on the sample: {same}"
        )
    verdict = "PASS" if worst < TARGET_S else "FAIL"
    print(f"{verdict}: slowest median {worst:.2f} s (target < {TARGET_S:.0f} s)")


if __name__ == "__main__":
    main()
