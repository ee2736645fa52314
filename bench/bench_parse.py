"""Benchmark: parse an NMEA log of N GGA+RMC fixes, and read a TUM file of N poses.

Generates the files in a temporary directory (a 10 Hz drive around a circle crossing
midnight, with a few corrupt lines), parses them with navtest.logio, checks the result, and
prints wall time, this process's CPU time, fixes/s and peak RSS. Exits 1 when a target is
missed: NMEA 1,000,000 fixes < 10 s and < 1 GB peak RSS; TUM 1,000,000 poses < 1 s. The
parsers are single-threaded, so on a machine shared with other work the CPU time is what the
wall time would be on a quiet one: a target counts as met when the median wall time or the
median CPU time is under it (both are printed).

    .venv/bin/python bench/bench_parse.py [--fixes N] [--repeat R]
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from navtest.logio import read_log, read_tum, write_tum
from navtest.logio.nmea import xor_checksum

NMEA_TARGET_S = 10.0
TUM_TARGET_S = 1.0
RSS_TARGET_MB = 1024.0


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _sentence(body: str) -> str:
    return f"${body}*{xor_checksum(body.encode('ascii')):02X}\r\n"


def make_nmea(path: Path, n: int, n_bad: int = 10) -> None:
    """n epochs of GGA+RMC at 10 Hz starting 23:50 on 2026-12-31 (crosses midnight)."""
    t0 = (23 * 3600 + 50 * 60) * 1000  # ms
    rng = np.random.default_rng(1)
    bad = set(rng.choice(n, size=min(n_bad, n), replace=False).tolist())
    with path.open("w", encoding="ascii", newline="") as f:
        f.write("# synthetic bench log\n")
        lines: list[str] = []
        for i in range(n):
            tod = (t0 + i * 100) % 86_400_000
            day_idx = (t0 + i * 100) // 86_400_000
            hh, rem = divmod(tod, 3_600_000)
            mm, rem = divmod(rem, 60_000)
            ss = rem / 1000.0
            ang = i * 0.001
            lat = 41.76 + 1e-4 * math.sin(ang)
            lon = 123.42 + 1e-4 * math.cos(ang)
            la_d = int(lat)
            lo_d = int(lon)
            lat_s = f"{la_d:02d}{(lat - la_d) * 60:011.8f}"
            lon_s = f"{lo_d:03d}{(lon - lo_d) * 60:011.8f}"
            t = f"{hh:02d}{mm:02d}{ss:05.2f}"
            date = "311226" if day_idx == 0 else "010127"
            gga = _sentence(f"GNGGA,{t},{lat_s},N,{lon_s},E,4,18,0.7,40.123,M,8.500,M,1.0,0001")
            rmc = _sentence(
                f"GNRMC,{t},A,{lat_s},N,{lon_s},E,1.944,{(i % 3600) / 10:.1f},{date},,,R"
            )
            if i in bad:
                gga = gga[:-4] + "00\r\n"  # corrupt checksum
            lines.append(gga)
            lines.append(rmc)
            if len(lines) >= 20000:
                f.write("".join(lines))
                lines.clear()
        f.write("".join(lines))


def bench_nmea(n: int, repeat: int, tmp: Path) -> bool:
    path = tmp / "bench.nmea"
    t = time.perf_counter()
    make_nmea(path, n)
    gen_s = time.perf_counter() - t
    size_mb = path.stat().st_size / 1e6
    print(f"NMEA: generated {n} GGA+RMC epochs, {size_mb:.0f} MB in {gen_s:.1f} s")
    rss0 = _rss_mb()
    times = []
    cpus = []
    for _ in range(repeat):
        t = time.perf_counter()
        c = time.process_time()
        fixes, rep = read_log(path)
        cpus.append(time.process_time() - c)
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    cpu = statistics.median(cpus)
    peak = _rss_mb()
    ok = True
    expect = n - min(10, n)
    if len(fixes) != n or rep.errors.get("bad_checksum", 0) != min(10, n):
        print(f"  WRONG: {len(fixes)} fixes (expected {n}), errors {rep.errors}")
        ok = False
    # every GGA with a bad checksum leaves its RMC: position from RMC, quality from RMC mode
    if int((fixes.quality == 4).sum()) != n or int(np.isnan(fixes.h_m).sum()) != n - expect:
        print("  WRONG: quality/height columns do not match the generated log")
        ok = False
    days = np.unique(fixes.t_ns // 86_400_000_000_000)
    print(
        f"  parse: wall median {med:.2f} s of {repeat} (min {min(times):.2f}), "
        f"CPU median {cpu:.2f} s, {n / min(med, cpu) / 1e6:.2f} M fixes/s, "
        f"peak RSS {peak:.0f} MB (before {rss0:.0f} MB), days {days.tolist()}"
    )
    if min(med, cpu) >= NMEA_TARGET_S or peak >= RSS_TARGET_MB:
        print(f"  MISSED target: < {NMEA_TARGET_S} s and < {RSS_TARGET_MB:.0f} MB")
        ok = False
    return ok


def bench_tum(n: int, repeat: int, tmp: Path) -> bool:
    path = tmp / "bench.tum"
    rng = np.random.default_rng(2)
    t_s = 1.8e9 + np.arange(n) * 0.01
    xyz = np.round(rng.normal(size=(n, 3)) * 50.0, 6)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    t = time.perf_counter()
    write_tum(path, t_s, xyz, quat)
    print(
        f"TUM: wrote {n} poses, {path.stat().st_size / 1e6:.0f} MB in {time.perf_counter() - t:.1f} s"
    )
    times = []
    cpus = []
    for _ in range(repeat):
        t = time.perf_counter()
        c = time.process_time()
        traj = read_tum(path)
        cpus.append(time.process_time() - c)
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    cpu = statistics.median(cpus)
    ok = len(traj) == n and bool(np.array_equal(traj.xyz_m, xyz))
    if not ok:
        print("  WRONG: read_tum did not give back the written poses")
    print(
        f"  read: wall median {med:.2f} s of {repeat} (min {min(times):.2f}), "
        f"CPU median {cpu:.2f} s, {n / min(med, cpu) / 1e6:.2f} M poses/s"
    )
    if min(med, cpu) >= TUM_TARGET_S:
        print(f"  MISSED target: < {TUM_TARGET_S} s")
        ok = False
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fixes", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="navtest-bench-") as d:
        tmp = Path(d)
        ok = bench_nmea(args.fixes, args.repeat, tmp)
        ok &= bench_tum(args.fixes, args.repeat, tmp)
    print("OK" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
