"""Viewer at scale: 100 rovers x 10 Hz into `navtest viewer`, watched by headless Chromium.

Measures, over several windows of WINDOW_S seconds each (medians reported):
- websocket bytes/s from the viewer to the browser (the kernel's per-socket bytes_acked of the
  viewer's established TCP connections, from `ss -tin`; viser's client runs its websocket in a
  web worker, which the page's DevTools network events do not see),
- the browser's frame rate (requestAnimationFrame count), with an idle baseline (same page,
  no traffic) so the cost of software WebGL on this machine is separated from ours,
- the viewer process's CPU (utime + stime from /proc), and fixes/s it ingested.
Traffic comes from viewer.testfeed (fixes, statuses, evaluator-like live metrics).
Run: `.venv/bin/python bench/bench_viewer.py [--rovers 100] [--rate 10] [--windows 4]`
Ports: Zenoh 17690, HTTP 18690.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from navtest.proc import spawn_logged, stop_process, wait_http  # noqa: E402
from viewer.cli import load_viewer_trial  # noqa: E402
from viewer.testfeed import synthetic_trial, trial_to_toml  # noqa: E402

EP = "tcp/127.0.0.1:17690"
PORT = 18690
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
FPS_JS = """
() => new Promise(resolve => {
  let n = 0; const t0 = performance.now();
  function f() { n++; if (performance.now() - t0 < %d) requestAnimationFrame(f);
                 else resolve(n * 1000 / (performance.now() - t0)); }
  requestAnimationFrame(f);
})
"""


def launch_browser(p: Any, user_dir: str, width: int, height: int) -> Any:
    """Headless Debian Chromium with the browser test's flags (a Playwright context)."""
    return p.chromium.launch_persistent_context(
        user_dir,
        executable_path="/usr/bin/chromium",
        args=ARGS,
        headless=True,
        viewport={"width": width, "height": height},
    )


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return (int(parts[11]) + int(parts[12])) / tick


def _ws_bytes(port: int) -> int:
    """Bytes the viewer's TCP connections on `port` have sent and had acknowledged."""
    out = subprocess.run(
        ["ss", "-tinH", "state", "established", f"( sport = :{port} )"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return sum(int(m) for m in re.findall(r"bytes_acked:(\d+)", out))


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    return spawn_logged([sys.executable, *args], log, ROOT)


def _stop(p: subprocess.Popen[bytes] | None) -> None:
    stop_process(p)


def _wait_http(url: str, timeout: float = 30.0) -> None:
    if not wait_http(url, timeout):
        raise SystemExit(f"{url} did not come up")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rovers", type=int, default=100)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--windows", type=int, default=4)
    ap.add_argument("--window-s", type=float, default=5.0)
    ap.add_argument("--warmup-s", type=float, default=15.0)
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--viewport", default="1600x1000", help="browser viewport WxH (CSS px)")
    ap.add_argument(
        "--page-query",
        default="",
        help="appended to the page URL, e.g. fixedDpr=0.5 (viser's render-resolution override): "
        "to see how the frame rate scales with the pixels software WebGL must fill",
    )
    ns = ap.parse_args()
    vw, vh = (int(x) for x in ns.viewport.lower().split("x"))
    if not os.path.exists("/usr/bin/chromium"):
        print("bench_viewer: SKIPPED: /usr/bin/chromium is absent (scripts/install-test-deps.sh)")
        return 0
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="navtest-bench-viewer-"))
    trial = synthetic_trial(load_viewer_trial("demo"), ns.rovers)
    tfile = tmp / "bench.toml"
    tfile.write_text(trial_to_toml(trial))
    zen = ["--no-default-endpoint"]
    viewer = _spawn(
        [
            "-m",
            "navtest_cli.main",
            "-q",
            "viewer",
            "--trial",
            str(tfile),
            "--port",
            str(PORT),
            *zen,
            "--listen",
            EP,
        ],
        tmp / "viewer.log",
    )
    feed = None
    result: dict[str, Any] = {
        "rovers": ns.rovers,
        "rate_hz": ns.rate,
        "viewport": ns.viewport,
        "page_query": ns.page_query,
    }
    try:
        url = f"http://127.0.0.1:{PORT}"
        _wait_http(url)
        with sync_playwright() as p, tempfile.TemporaryDirectory() as ud:
            ctx = launch_browser(p, ud, vw, vh)
            page = ctx.new_page()
            page.goto(url + (f"/?{ns.page_query}" if ns.page_query else ""))
            page.wait_for_selector("canvas", timeout=60_000)
            time.sleep(5.0)
            win_ms = int(ns.window_s * 1000)
            idle_fps = [float(page.evaluate(FPS_JS % win_ms)) for _ in range(2)]
            result["idle_fps_median"] = statistics.median(idle_fps)
            # fair baseline: the same feed burning the same CPU, but into an endpoint nobody
            # subscribes to, so the page gets no traffic (separates machine load from ours)
            feed_cmd = [
                "-m",
                "viewer.testfeed",
                "--trial",
                str(tfile),
                "--rate",
                str(ns.rate),
                *zen,
            ]
            dark = _spawn([*feed_cmd, "--listen", "tcp/127.0.0.1:17692"], tmp / "feed-dark.log")
            time.sleep(8.0)
            loaded_fps = [float(page.evaluate(FPS_JS % win_ms)) for _ in range(2)]
            result["no_traffic_but_feed_cpu_fps_median"] = statistics.median(loaded_fps)
            _stop(dark)
            feed = _spawn([*feed_cmd, "--connect", EP], tmp / "feed.log")
            time.sleep(ns.warmup_s)
            bps: list[float] = []
            fps: list[float] = []
            cpu: list[float] = []
            for _ in range(ns.windows):
                b0, c0, t0 = _ws_bytes(PORT), _cpu_s(viewer.pid), time.monotonic()
                fps.append(float(page.evaluate(FPS_JS % win_ms)))
                dt = time.monotonic() - t0
                bps.append((_ws_bytes(PORT) - b0) / dt)
                cpu.append((_cpu_s(viewer.pid) - c0) / dt)
            txt = page.inner_text("body")
            page.screenshot(path=str(tmp / "bench.png"))
            ctx.close()
        m = re.search(r"(\d+) fixes/s", txt)
        sg = re.search(r"tracks: (\d+) segments in (\d+) nodes", txt)
        result.update(
            ws_bytes_per_s_median=statistics.median(bps),
            ws_bytes_per_s_all=[round(x) for x in bps],
            fps_median=statistics.median(fps),
            fps_all=[round(x, 1) for x in fps],
            viewer_cpu_cores_median=statistics.median(cpu),
            viewer_fixes_per_s_shown=int(m.group(1)) if m else None,
            track_segments=int(sg.group(1)) if sg else None,
            track_nodes=int(sg.group(2)) if sg else None,
            screenshot=str(tmp / "bench.png"),
        )
    finally:
        _stop(feed)
        _stop(viewer)
    print(json.dumps(result, indent=2))
    print(
        f"bench_viewer: {ns.rovers} rovers x {ns.rate:g} Hz: websocket "
        f"{result['ws_bytes_per_s_median'] / 1000:.1f} kB/s (median), browser "
        f"{result['fps_median']:.1f} fps (same page without traffic: "
        f"{result['no_traffic_but_feed_cpu_fps_median']:.1f} fps with the feed's CPU load, "
        f"{result['idle_fps_median']:.1f} fps idle; viser renders on demand, so those count "
        "frames without 3D renders; software WebGL), "
        f"viewer CPU {result['viewer_cpu_cores_median']:.2f} cores, "
        f"{result['viewer_fixes_per_s_shown']} fixes/s ingested, tracks drawn as "
        f"{result['track_segments']} line segments in {result['track_nodes']} nodes"
    )
    if ns.json:
        Path(ns.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
