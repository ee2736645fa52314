"""This machine's latency floor: how long and how often the whole VM stands still.

Runs bench/pauses.py's probes (one SCHED_FIFO process per CPU, 1 ms sleeps) for `--seconds`
at each load level: 0, 1, ... busy-looping processes (plain priority, like a benchmark's own
processes). For each level it prints the whole-VM pauses (every CPU late at once), the
kernel's own steal-time count for comparison, and the latency floor they set: the p99 and p99.9
wait of a uniformly timed event handled at zero cost, and the share of such events that the
pauses alone hold back past 10 ms (the corrections target, issue 3) and 50 ms (the live
evaluator's, issue 4). When that share is above 1 %, no program can meet that p99 target in
such a window on this machine.
Usage: .venv/bin/python bench/bench_machine.py [--seconds 30] [--loads 0,1,2] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from pauses import PauseProbe, describe, describe_slow

SPIN = "import time\nwhile True: time.perf_counter()\n"


def steal_ms() -> float:
    """Steal time the guest kernel accounted, all CPUs (ms)."""
    with open("/proc/stat") as f:
        parts = f.readline().split()
    hz = os.sysconf("SC_CLK_TCK")
    return int(parts[8]) * 1000.0 / hz


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--loads", default="0,1,2", help="busy processes per level, comma-separated")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    levels = [int(x) for x in a.loads.split(",") if x.strip()]
    out: list[dict[str, Any]] = []
    print(
        f"{os.cpu_count()} CPUs; probe window {a.seconds:g} s per level; loadavg "
        f"{os.getloadavg()[0]:.2f} at start"
    )
    for n in levels:
        spinners = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(n)]
        try:
            time.sleep(0.5)
            with PauseProbe() as probe:
                st0 = steal_ms()
                t0 = time.time_ns()
                time.sleep(a.seconds)
                t1 = time.time_ns()
                st1 = steal_ms()
        finally:
            for p in spinners:
                p.kill()
                p.wait()
        rep = probe.report(t0, t1, targets_ms=(10.0, 50.0))
        rep["busy_processes"] = n
        rep["steal_ms_kernel"] = round(st1 - st0, 1)
        rep["cpu_slow"] = {str(c): probe.slow(c, t0, t1) for c in probe.cpus}
        out.append(rep)
        print(f"load {n} busy process(es): " + describe(rep))
        print(
            f"    p99.9 floor {rep['floor_p999_ms']:.1f} ms; share of events the pauses alone "
            f"hold past 10 ms: {rep['share_over_10ms_pct']:.2f} %, past 50 ms: "
            f"{rep['share_over_50ms_pct']:.2f} %; per CPU paused (ms): {rep['cpu_paused_ms']}; "
            f"kernel steal count {rep['steal_ms_kernel']:.0f} ms"
        )
        print("    " + describe_slow(rep["cpu_slow"]))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
