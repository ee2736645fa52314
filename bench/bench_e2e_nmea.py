"""End-to-end benchmark: an NMEA log of 1,000,000 GGA+RMC fixes through `navtest evaluate`.

Generates the log (a rover circling a planned circle at 10 Hz for ~28 h, crossing midnights,
RTK fixed with 2 cm noise and a few float stretches) in a temporary folder, then runs
`navtest evaluate --trial T.toml --log r1=FILE --json OUT.json` as a subprocess and measures its
wall time and peak memory (ru_maxrss of the child, from os.wait4). Targets: < 15 s, < 1 GB.
Prints the figures; exits 1 when a target is missed.
Usage: python bench/bench_e2e_nmea.py [--fixes N] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from evaluator.synthetic import nmea_log, simulate_path_run
from navtest.fixes import FixArray
from navtest.frame import Origin
from navtest.trial import CirclePath, RoverSpec, Trial

TRIAL_TOML = """name = "bench-e2e"
origin = { lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }
min_quality = "rtk_fixed"

[[rover]]
id = "r1"
path = { kind = "circle", center_m = [-30.0, 30.0], radius_m = 8.0, direction = "ccw" }
"""


def make_log(path: Path, n: int) -> float:
    """Write the NMEA log; returns the generation time (s)."""
    t0 = time.perf_counter()
    trial = Trial(
        "bench-e2e",
        Origin(41.76, 123.42, 40.0),
        rovers=(RoverSpec("r1", path=CirclePath((-30.0, 30.0), 8.0)),),
    )
    run = simulate_path_run(
        trial, trial.rovers[0], n_fixes=n, rate_hz=10.0, noise_m=0.02, tracking_error_m=0.1
    )
    q = run.fixes.quality.copy()
    rng = np.random.default_rng(1)
    for a in rng.integers(0, n - 600, 50):
        q[a : a + 600] = 5  # correction outages: a minute of RTK float each
    fx = FixArray(**{**run.fixes.columns(), "quality": q})
    with path.open("wb") as f:
        f.write(b"# navtest bench: synthetic GGA+RMC log\n")
        step = 100_000
        for i in range(0, n, step):
            f.write(nmea_log(fx.take(slice(i, i + step))))
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixes", type=int, default=1_000_000)
    ap.add_argument("--keep", metavar="DIR", help="write the files here and keep them")
    args = ap.parse_args()
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="navtest-e2e-"))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        log = tmp / "rover.nmea"
        trial = tmp / "trial.toml"
        out = tmp / "report.json"
        trial.write_text(TRIAL_TOML)
        gen = make_log(log, args.fixes)
        size_mb = log.stat().st_size / 1e6
        print(f"generated {args.fixes:,} GGA+RMC fixes ({size_mb:.0f} MB) in {gen:.1f} s")
        navtest = Path(sys.executable).with_name("navtest")
        cmd = [
            str(navtest),
            "evaluate",
            "--trial",
            str(trial),
            "--log",
            f"r1={log}",
            "--json",
            str(out),
        ]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        _pid, status, ru = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        stdout = proc.stdout.read().decode() if proc.stdout else ""
        stderr = proc.stderr.read().decode() if proc.stderr else ""
        rc = os.waitstatus_to_exitcode(status)
        peak_mb = ru.ru_maxrss / 1024.0  # Linux: kilobytes
        print(stdout.rstrip())
        if rc != 0:
            print(f"navtest evaluate failed (rc {rc}): {stderr}", file=sys.stderr)
            return 1
        rep = json.loads(out.read_text())
        run = rep["runs"][0]
        print(
            f"fixes total {run['fixes']['total']:,}, used {run['fixes']['used']:,}; "
            f"input {rep['input'][0]['format']}, errors {rep['input'][0]['errors']}"
        )
        ok_t, ok_m = wall < 15.0, peak_mb < 1024.0
        print(
            f"navtest evaluate end to end: {wall:.2f} s wall ({'ok' if ok_t else 'MISSED: target < 15 s'})"
        )
        print(
            f"peak memory of the child: {peak_mb:.0f} MB ({'ok' if ok_m else 'MISSED: target < 1 GB'})"
        )
        cpu = ru.ru_utime + ru.ru_stime
        print(
            f"child CPU time {cpu:.2f} s; throughput {args.fixes / wall:,.0f} fixes/s wall "
            f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores: machine shared)"
        )
        return 0 if (ok_t and ok_m and run["fixes"]["total"] == args.fixes) else 1
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
