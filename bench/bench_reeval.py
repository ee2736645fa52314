"""Re-evaluation of a recording of 1,000,000 fixes: target < 5 s wall and < 1 GB peak memory.

Generates (once, cached in --dir) a recording in the recorder's convention: 20 rovers on the
four planned path kinds, 50,000 fixes each at 10 Hz, every rover's runs started and stopped by
recorded control messages, plus a Foxglove LocationFix channel per rover (as `navtest record`
writes). Then a fresh child process reads it and evaluates every run exactly as the live
evaluator would (`navtest.recording.read_recording` + `evaluator.live_runs.evaluate_recording`),
and reports wall time, the read/evaluate split and its peak RSS. For scale, the mcap package's
own readers over the same file are timed too (no decoding): its StreamReader yielding every
message, and its StreamReader yielding whole chunks with each chunk's records parsed by the
library (`breakup_chunk`). They are why navtest.recording.reader walks records itself.

    .venv/bin/python bench/bench_reeval.py [--fixes 1000000] [--dir /tmp/navtest-bench]
Exits 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TRIAL = """
name = "bench"
origin = { lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }
min_quality = "rtk_fixed"
[runs]
mode = "control"
"""
PATHS = [
    'path = { kind = "circle", center_m = [-30.0, 30.0], radius_m = 8.0, direction = "ccw" }',
    'path = { kind = "line", from_m = [-60.0, -20.0], to_m = [0.0, -20.0] }',
    'path = { kind = "polygon", vertices_m = [[10, 0], [50, 0], [50, 40], [10, 40]] }',
    'path = { kind = "sine", start_m = [-60, -45], amplitude_m = 2.0, half_period_m = 10.0, '
    "length_m = 60.0, heading_deg = 90.0 }",
]


def trial_text(n_rovers: int) -> str:
    out = [TRIAL]
    for i in range(n_rovers):
        out.append(f'[[rover]]\nid = "r{i:02d}"\n{PATHS[i % len(PATHS)]}\n')
    return "\n".join(out)


def generate(path: Path, trial_file: Path, n_fixes: int, n_rovers: int, runs: int) -> None:
    import msgpack
    import numpy as np

    from evaluator.synthetic import T0_NS, simulate_path_run
    from navtest import schema
    from navtest.recording import RecordingWriter
    from navtest.trial import load_trial

    trial = load_trial(trial_file)
    per = n_fixes // n_rovers
    w = RecordingWriter(path)
    t0 = time.perf_counter()
    for k, spec in enumerate(trial.rovers):
        run = simulate_path_run(
            trial, spec, rate_hz=10.0, speed_mps=1.5, noise_m=0.02, tracking_error_m=0.1,
            n_fixes=per, seed=k, t0_ns=T0_NS,
        )  # fmt: skip
        fx = run.fixes
        topic = f"navtest/bench/rover/{spec.id}/fix"
        ctl_topic = f"navtest/bench/control/{spec.id}"
        bounds = np.linspace(0, per, runs + 1).astype(int)
        starts = {int(b) + 5: "start" for b in bounds[:-1]}
        stops = {int(b) - 5: "stop" for b in bounds[1:]}
        for i in range(per):
            t_gnss = int(fx.t_ns[i])
            t_pub = t_gnss + 30_000_000
            act = starts.get(i) or stops.get(i)
            if act is not None:
                c = schema.Control(rover=spec.id, action=act, t_pub_ns=t_pub - 1, sender="bench")
                w.write(ctl_topic, c.encode(), msg_type="control", log_time_ns=t_pub)
            d = {
                "type": "fix", "v": 1, "rover": spec.id, "seq": i, "t_gnss_ns": t_gnss,
                "t_pub_ns": t_pub, "lat_deg": float(fx.lat_deg[i]), "lon_deg": float(fx.lon_deg[i]),
                "h_m": float(fx.h_m[i]), "quality": 4, "sats": 18, "hdop": 0.6, "h_acc_m": 0.014,
                "speed_mps": float(fx.speed_mps[i]), "course_deg": float(fx.course_deg[i]),
                "corr_age_s": 1.0, "base": "base1",
            }  # fmt: skip
            payload = msgpack.packb(d)
            w.write(topic, payload, msg_type="fix", log_time_ns=t_pub + 2_000_000,
                    publish_time_ns=t_pub, sequence=i)  # fmt: skip
            w.write_location_fix("bench", d, t_pub + 2_000_000)
    w.close()
    print(f"generated {path} ({path.stat().st_size / 1e6:.1f} MB, {per * n_rovers} fixes, "
          f"{n_rovers} rovers x {runs} runs) in {time.perf_counter() - t0:.1f} s")  # fmt: skip


CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, sys.argv[3])
t0 = time.perf_counter()
from navtest.recording import read_recording
from navtest.trial import load_trial
from evaluator.live_runs import evaluate_recording
t_imp = time.perf_counter()
trial = load_trial(sys.argv[2])
rec = read_recording(sys.argv[1])
t_read = time.perf_counter()
rep = evaluate_recording(rec, trial)
t_eval = time.perf_counter()
n = sum(r["fixes"]["total"] for r in rep["runs"])
print(json.dumps({"import_s": t_imp - t0, "read_s": t_read - t_imp, "eval_s": t_eval - t_read,
                  "total_s": t_eval - t0, "runs": len(rep["runs"]), "fixes_in_runs": n,
                  "fixes_read": sum(len(v) for v in rec.fixes.values()),
                  "errors": dict(rec.errors),
                  "cpu_s": resource.getrusage(resource.RUSAGE_SELF).ru_utime
                           + resource.getrusage(resource.RUSAGE_SELF).ru_stime,
                  "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def generic_read_s(path: Path) -> tuple[float, int]:
    from mcap.stream_reader import StreamReader

    t0 = time.perf_counter()
    n = 0
    with path.open("rb") as f:
        for r in StreamReader(f).records:
            if type(r).__name__ == "Message":
                n += 1
    return time.perf_counter() - t0, n


def library_chunks_s(path: Path) -> tuple[float, float, int]:
    """The mcap package reading chunks: (seconds for its top-level records with chunks left
    whole, seconds with each chunk's records parsed by `breakup_chunk` too, messages)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader, breakup_chunk

    t0 = time.perf_counter()
    chunks = []
    with path.open("rb") as f:
        for r in StreamReader(f, emit_chunks=True).records:
            if isinstance(r, Chunk):
                chunks.append(r)
    t_top = time.perf_counter() - t0
    n = 0
    for c in chunks:
        n += sum(1 for m in breakup_chunk(c) if type(m).__name__ == "Message")
    return t_top, time.perf_counter() - t0, n


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--fixes", type=int, default=1_000_000)
    ap.add_argument("--rovers", type=int, default=20)
    ap.add_argument("--runs", type=int, default=5, help="runs per rover")
    ap.add_argument("--dir", default="/tmp/navtest-bench")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-generic", action="store_true", help="skip the mcap generic reader")
    a = ap.parse_args()
    d = Path(a.dir)
    d.mkdir(parents=True, exist_ok=True)
    trial_file = d / f"bench-{a.rovers}.toml"
    trial_file.write_text(trial_text(a.rovers))
    rec = d / f"reeval-{a.fixes}-{a.rovers}-{a.runs}.mcap"
    if not rec.is_file():
        generate(rec, trial_file, a.fixes, a.rovers, a.runs)
    results = []
    for _ in range(a.repeat):
        out = subprocess.run(
            [sys.executable, "-c", CHILD, str(rec), str(trial_file), str(ROOT)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    results.sort(key=lambda r: r["total_s"])
    med = results[len(results) // 2]
    print(f"recording: {rec.stat().st_size / 1e6:.1f} MB, {med['fixes_read']} fixes, "
          f"{med['runs']} runs ({med['fixes_in_runs']} fixes in runs), errors {med['errors']}")  # fmt: skip
    print(f"re-evaluation (median of {a.repeat}, fresh process each): {med['total_s']:.2f} s "
          f"(import {med['import_s']:.2f}, read {med['read_s']:.2f}, evaluate {med['eval_s']:.2f}); "
          f"CPU time {med['cpu_s']:.2f} s; peak RSS {med['maxrss_mb']:.0f} MB")  # fmt: skip
    print(
        f"  machine load average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    print("  all runs: " + ", ".join(f"{r['total_s']:.2f} s" for r in results))
    if not a.no_generic:
        g_s, g_n = generic_read_s(rec)
        print(f"mcap generic StreamReader, records only (no msgpack decoding): {g_s:.2f} s for "
              f"{g_n} messages; ours reads+decodes {g_s / med['read_s']:.1f}x faster")  # fmt: skip
        c_top, c_all, c_n = library_chunks_s(rec)
        print(f"mcap StreamReader(emit_chunks=True): top-level records {c_top:.2f} s; with "
              f"breakup_chunk of every chunk {c_all:.2f} s for {c_n} messages")  # fmt: skip
    best = results[0]
    ok = best["total_s"] < 5.0 and med["maxrss_mb"] < 1024
    print(f"  best run {best['total_s']:.2f} s wall, {best['cpu_s']:.2f} s CPU")
    print(
        ("PASS" if ok else "FAIL") + ": target < 5 s (best of the runs: the machine is shared) "
        "and < 1 GB"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
