"""Sample the RSS (and RssShmem) of every `navtest` process started from one directory, e.g.
while tests/test_soak_faults.py runs, and print a curve per subcommand (a rover per id; a
restarted process's samples go on in the same curve).

    python bench/rss_sampler.py --cwd /path/to/checkout --seconds 345 --every-s 10
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from pathlib import Path


def _sample(cwd: str) -> dict[str, tuple[int, int]]:
    """{subcommand (rover:ID for rovers): (VmRSS MB, RssShmem MB)} of navtest processes."""
    out: dict[str, tuple[int, int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            if os.readlink(f"/proc/{d}/cwd") != cwd:
                continue
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0")
            if b"navtest_cli.main" not in cmd:
                continue
            sub = cmd[cmd.index(b"navtest_cli.main") + 1].decode()
            if sub == "rover" and b"--id" in cmd:
                sub = "rover:" + cmd[cmd.index(b"--id") + 1].decode()
            f = {
                ln.split(":")[0]: int(ln.split()[1])
                for ln in Path(f"/proc/{d}/status").read_text().splitlines()
                if ln.startswith(("VmRSS:", "RssShmem:"))
            }
            out[sub] = (f.get("VmRSS", 0) // 1024, f.get("RssShmem", 0) // 1024)
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile, or another user's
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cwd", default=os.getcwd())
    ap.add_argument("--seconds", type=float, default=345.0)
    ap.add_argument("--every-s", type=float, default=10.0)
    a = ap.parse_args()
    curves: dict[str, list[tuple[int, int, int]]] = defaultdict(list)
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < a.seconds:
        for name, (rss, shm) in _sample(os.path.realpath(a.cwd)).items():
            curves[name].append((round(t), rss, shm))
        time.sleep(a.every_s)
    for name in sorted(curves):
        v = curves[name]
        print(
            f"{name}: "
            + " ".join(f"{t}s:{rss}" + (f"(shm {shm})" if shm else "") for t, rss, shm in v)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
