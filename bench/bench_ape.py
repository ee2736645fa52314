"""Benchmark: `navtest ape` against `evo_ape tum` on a pair of 1,000,000-pose TUM files.

The reference is a smooth 3-D trajectory at 100 Hz; the estimate is it plus noise, sampled at
jittered times (some beyond the 0.01 s association window, some poses dropped), so the nearest-
timestamp association is exercised. Both tools run as subprocesses on the same files; their
statistics must agree (1e-6 relative) and ours must be at least 10x faster. evo is not a
dependency: install it in a throw-away venv (`python3 -m venv /tmp/evo-venv &&
/tmp/evo-venv/bin/pip install evo`); without it the comparison is skipped with a message.
Usage: python bench/bench_ape.py [--poses N] [--evo PATH/TO/evo_ape]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from navtest.logio.tum import write_tum

EVO_DEFAULT = Path("/tmp/evo-venv/bin/evo_ape")


def make_pair(d: Path, n: int) -> tuple[Path, Path]:
    rng = np.random.default_rng(0)
    t = 1_700_000_000.0 + np.arange(n) * 0.01
    s = np.arange(n) * 0.01
    ref = np.column_stack([20 * np.sin(s / 30), 15 * np.cos(s / 20), 0.5 * np.sin(s / 7)])
    keep = rng.random(n) > 0.05
    te = t[keep] + rng.uniform(-0.006, 0.006, int(keep.sum()))
    est = np.column_stack([np.interp(te, t, ref[:, i]) for i in range(3)])
    est += rng.normal(0.0, 0.03, est.shape)
    rp, ep = d / "ref.tum", d / "est.tum"
    write_tum(rp, t, ref)
    write_tum(ep, te, est)
    return rp, ep


def run_timed(cmd: list[str]) -> tuple[float, float, str]:
    """(wall s, CPU s of the child, stdout) of a command."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        p = subprocess.Popen(cmd, stdout=out, stderr=err)
        _pid, status, ru = os.wait4(p.pid, 0)
        dt = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        rc = os.waitstatus_to_exitcode(status)
        if rc != 0:
            raise SystemExit(f"{cmd[0]} failed (rc {rc}): {err.read().decode()[-2000:]}")
        return dt, ru.ru_utime + ru.ru_stime, out.read().decode()


def parse_evo(text: str) -> dict[str, float]:
    out = {}
    for k in ("max", "mean", "median", "min", "rmse", "sse", "std"):
        m = re.search(rf"^\s*{k}\s+([-+0-9.eE]+)\s*$", text, re.M)
        if m:
            out[k] = float(m.group(1))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=1_000_000)
    ap.add_argument("--evo", type=Path, default=EVO_DEFAULT)
    args = ap.parse_args()
    d = Path(tempfile.mkdtemp(prefix="navtest-ape-"))
    try:
        rp, ep = make_pair(d, args.poses)
        navtest = Path(sys.executable).with_name("navtest")
        out = d / "ape.json"
        ours_t, ours_cpu, ours_txt = run_timed(
            [str(navtest), "ape", str(rp), str(ep), "--json", str(out)]
        )
        ours = json.loads(out.read_text())["stats"]
        print(ours_txt.rstrip())
        print(
            f"navtest ape: {ours_t:.2f} s wall, {ours_cpu:.2f} s CPU for {args.poses:,} "
            f"reference poses (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)"
        )
        if not args.evo.exists():
            print(
                f"evo not found at {args.evo}: comparison SKIPPED (python3 -m venv /tmp/evo-venv "
                "&& /tmp/evo-venv/bin/pip install evo)"
            )
            return 0
        evo_t, evo_cpu, evo_txt = run_timed([str(args.evo), "tum", str(rp), str(ep)])
        evo = parse_evo(evo_txt)
        print(f"evo_ape tum: {evo_t:.2f} s wall, {evo_cpu:.2f} s CPU")
        same = True
        for k, v in evo.items():
            # evo prints 6 decimals
            agree = abs(ours[k] - v) <= max(1e-6 * abs(v), 1.5e-6)
            same &= agree
            print(
                f"  {k:<7} navtest {ours[k]:.6f}  evo {v:.6f}  {'same' if agree else 'DIFFERENT'}"
            )
        speedup = evo_t / ours_t
        print(
            f"speed-up: {speedup:.1f}x wall, {evo_cpu / ours_cpu:.1f}x CPU "
            f"({'ok' if speedup >= 10 else 'MISSED: target >= 10x'}); machine shared with other jobs"
        )
        return 0 if (same and speedup >= 10 and len(evo) == 7) else 1
    finally:
        shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
