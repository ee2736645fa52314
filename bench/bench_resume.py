"""What a restarted recorder reads of its earlier files (`Recorder.resume`): the last
`--resume-window-min` of log time, older chunks passed over from their headers.

On the 1,000,000-fix recording of bench_reeval.py (generated there when missing: 20 rovers,
about 1.4 h of log time), `read_recording(FILE, since_log_ns=last chunk end - window)` for
a few windows: wall time, fixes read, chunks read and passed over, peak RSS of a fresh
process each. The cost follows the window, not the file: a restart after days of recording
costs what its last hour does.

    .venv/bin/python bench/bench_resume.py
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

CHILD = """
import json, resource, sys, time
sys.path.insert(0, sys.argv[3])
from navtest.recording import last_log_time_ns, read_recording
p, w = sys.argv[1], float(sys.argv[2])
t0 = time.perf_counter()
last = last_log_time_ns([p])
since = None if w < 0 else last - int(w * 1e9)
rec = read_recording([p], since_log_ns=since)
print(json.dumps({"s": time.perf_counter() - t0, "fixes": sum(len(v) for v in rec.fixes.values()),
    "read": rec.chunks, "passed": rec.chunks_skipped,
    "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--dir", default="/tmp/navtest-bench")
    ap.add_argument("--windows", default="0,600,3600,-1", help="seconds; -1 = the whole file")
    a = ap.parse_args()
    from bench_reeval import generate, trial_text

    d = Path(a.dir)
    d.mkdir(parents=True, exist_ok=True)
    trial_file = d / "bench-20.toml"
    trial_file.write_text(trial_text(20))
    rec = d / "reeval-1000000-20-5.mcap"
    if not rec.is_file():
        generate(rec, trial_file, 1_000_000, 20, 5)
    for w in (float(x) for x in a.windows.split(",")):
        out = subprocess.run(
            [sys.executable, "-c", CHILD, str(rec), str(w), str(ROOT)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        r = json.loads(out.stdout.strip().splitlines()[-1])
        what = "whole file" if w < 0 else f"window {w:g} s"
        print(f"{what}: {r['s']:.2f} s, {r['fixes']:,} fixes, {r['read']} chunks read, "
              f"{r['passed']} passed over, peak RSS {r['rss_mb']:.0f} MB")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
