"""The live evaluator over a long run: does its cost or its step time grow with the run?

In-process, no network: R rovers at 10 Hz all in one run ("whole" mode, started together, the
worst case for work that every rover reaches at the same fix count), their fixes handed to the
evaluator's sample handler on a simulated clock with a 10 ms step, as its main loop does, for
M minutes of trial time. Publications are counted, not sent.
Printed per tenth of the run: the evaluator's time per 1,000 fixes; and over the whole run: the step time p50,
p99, p99.9 and max, and the steps over 20 and 50 ms (a step over 50 ms holds back every
rover's live metrics that long). This machine pauses itself now and then (docs/machine.md),
so a lone step of ~100 ms can be the machine; a stall of our own repeats at the same fix counts.
Usage: .venv/bin/python bench/bench_long_run.py [--rovers 100] [--minutes 50]
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_live import rover_ids, write_trial  # noqa: E402

from evaluator.live import EvaluatorConfig, LiveEvaluator  # noqa: E402
from navtest import keys, schema  # noqa: E402
from navtest.trial import load_trial  # noqa: E402


class _Count:
    def __init__(self) -> None:
        self.n = 0

    def put(self, _b: bytes) -> None:
        self.n += 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rovers", type=int, default=100)
    ap.add_argument("--minutes", type=float, default=50.0)
    a = ap.parse_args()
    n = a.rovers
    tf = Path("/tmp/navtest-bench") / f"long-{n}.toml"
    tf.parent.mkdir(exist_ok=True)
    write_trial(tf, n)
    trial = load_trial(tf)
    ev = LiveEvaluator(EvaluatorConfig(trial=trial, live_hz=2.5))
    sink = _Count()
    ev._pub = lambda key, reliable=False: sink  # type: ignore[method-assign,assignment]
    ids = rover_ids(n)
    fix_keys = [keys.rover_fix("lb", r) for r in ids]
    lat0, lon0, _ = trial.frame().to_geodetic(np.array([5.0]), np.array([5.0]), np.array([0.0]))
    rng = np.random.default_rng(0)
    t0 = 1_780_272_000_000_000_000
    ticks = int(a.minutes * 60 * 10)
    gc.collect()
    base = time.monotonic()
    steps: list[float] = []
    per_slice = max(1, ticks // 10)
    vt = 0.0
    for k in range(ticks):
        # one tick = 100 ms of trial time: every rover's fix, spread over the tick
        payloads = []
        for i, r in enumerate(ids):
            t = t0 + k * 100_000_000 + i * (100_000_000 // n)
            f = schema.Fix(
                rover=r,
                seq=k,
                t_gnss_ns=t,
                t_pub_ns=t,
                lat_deg=float(lat0[0]) + (k % 600) * 1e-6 + float(rng.normal(0, 1e-7)),
                lon_deg=float(lon0[0]),
                h_m=40.0,
                quality=4,
                speed_mps=1.5,
            )
            payloads.append(f.encode())
        j = 0
        for s in range(10):  # ten 10 ms steps per tick
            vt += 0.01
            w0 = time.perf_counter()
            hi = (s + 1) * n // 10
            while j < hi:
                ev.on_fix_sample(fix_keys[j], payloads[j], base + vt)
                j += 1
            ev.step(base + vt)
            steps.append(time.perf_counter() - w0)
    st = np.array(steps) * 1e3
    # the evaluator's own time (handler + step; not the encoding of the test fixes) per tenth
    per_k = [
        float(st[i : i + per_slice * 10].sum()) * 1000.0 / (per_slice * n)
        for i in range(0, per_slice * 10 * 10, per_slice * 10)
    ]
    print(
        f"{n} rovers x 10 Hz, one run of {a.minutes:g} min ({n * ticks:,} fixes), in-process: "
        f"evaluator time per 1,000 fixes by tenth of the run (ms): {', '.join(f'{x:.0f}' for x in per_k)}"
    )
    big = np.flatnonzero(st > 50)
    print(
        f"step time p50 {np.percentile(st, 50):.1f} ms, p99 {np.percentile(st, 99):.1f}, "
        f"p99.9 {np.percentile(st, 99.9):.1f}, max {st.max():.0f} ms; steps > 20 ms: "
        f"{int((st > 20).sum())}, > 50 ms: {big.size} (at fix counts per rover "
        f"{[int(i // 10) for i in big[:12]]}); {sink.n:,} live messages"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
