"""What each kind of viser scene content costs a frame in this machine's browser.

The viewer's frame rate at 100 rovers (bench_viewer.py) depends on what the browser must draw
every frame. This benchmark isolates it: a bare viser server (no navtest code) with one kind
of content, and one small sphere moved 20 times a second so that viser (which renders on
demand) renders continuously; headless Debian Chromium (the browser test's flags, so software
WebGL where there is no GPU) counts requestAnimationFrame callbacks, which a render holds up.
Lights as the viewer sets them (no shadows, no environment map).

Cases: empty; viser's shader grid (as the viewer's ground) at full and half resolution
(`?fixedDpr=0.5`); N screen-space line segments (the tracks' and planned paths' primitive);
N points (a point cloud); combinations. Printed: frames/s per case (two windows) and the
milliseconds a frame takes beyond the empty scene.
Usage: .venv/bin/python bench/bench_webgl.py [--cases grid,seg5000,...] [--window-s 4]
Ports 18800-18830.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_viewer import FPS_JS, launch_browser


def _grid(sc: Any) -> None:
    sc.add_grid(
        "/g",
        width=200,
        height=200,
        plane="xy",
        cell_size=5,
        section_size=25,
        plane_opacity=1.0,
        shadow_opacity=0.0,
        fade_strength=0.0,
        fade_distance=4000,
    )


def _segments(n: int) -> Callable[[Any], None]:
    def build(sc: Any) -> None:
        rng = np.random.default_rng(0)
        seg = (rng.uniform(-80, 80, (n, 1, 3)) + rng.normal(0, 0.3, (n, 2, 3))).astype(np.float32)
        seg[:, :, 2] = 0.01
        cols = rng.integers(0, 255, (n, 2, 3), dtype=np.uint8)  # per-vertex, as the tracks
        sc.add_line_segments("/l", seg, cols, thickness=1.5, thickness_units="screen")

    return build


def _points(n: int) -> Callable[[Any], None]:
    def build(sc: Any) -> None:
        rng = np.random.default_rng(1)
        p = rng.uniform(-80, 80, (n, 3)).astype(np.float32)
        p[:, 2] = 0.01
        sc.add_point_cloud(
            "/pc", p, np.full((n, 3), 200, np.uint8), point_size=0.15, point_shape="square"
        )

    return build


def _combo(*fs: Callable[[Any], None]) -> Callable[[Any], None]:
    def build(sc: Any) -> None:
        for f in fs:
            f(sc)

    return build


CASES: dict[str, tuple[Callable[[Any], None], str]] = {
    "empty": (lambda sc: None, ""),
    "grid": (_grid, ""),
    "grid_dpr0.5": (_grid, "?fixedDpr=0.5"),
    "seg1000": (_segments(1000), ""),
    "seg5000": (_segments(5000), ""),
    "seg20000": (_segments(20000), ""),
    "pts20000": (_points(20000), ""),
    "grid+seg5000": (_combo(_grid, _segments(5000)), ""),
    "grid+pts20000": (_combo(_grid, _points(20000)), ""),
}


def run_case(build: Callable[[Any], None], query: str, port: int, window_s: float) -> list[float]:
    import viser
    from playwright.sync_api import sync_playwright

    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    sc = server.scene
    sc.set_up_direction("+z")
    sc.configure_default_lights(enabled=True, cast_shadow=False)
    sc.configure_environment_map(hdri=None)
    build(sc)
    ball = sc.add_icosphere("/moving", radius=1.0, color=(255, 0, 0))
    stop = threading.Event()

    def mover() -> None:
        k = 0
        while not stop.is_set():
            k += 1
            ball.position = (float(np.sin(k / 10.0)) * 50.0, 0.0, 1.0)
            time.sleep(0.05)

    th = threading.Thread(target=mover, daemon=True)
    th.start()
    try:
        with sync_playwright() as p, tempfile.TemporaryDirectory() as ud:
            ctx = launch_browser(p, ud, 1600, 1000)
            page = ctx.new_page()
            page.goto(f"http://127.0.0.1:{port}/{query}")
            page.wait_for_selector("canvas", timeout=60_000)
            time.sleep(6.0)
            fps = [float(page.evaluate(FPS_JS % int(window_s * 1000))) for _ in range(2)]
            ctx.close()
    finally:
        stop.set()
        th.join(2)
        server.stop()
    return fps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated: " + ", ".join(CASES))
    ap.add_argument("--window-s", type=float, default=4.0)
    a = ap.parse_args()
    if not os.path.exists("/usr/bin/chromium"):
        print("bench_webgl: SKIPPED: /usr/bin/chromium is absent (scripts/install-test-deps.sh)")
        return 0
    names = [c for c in a.cases.split(",") if c]
    unknown = [c for c in names if c not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {unknown}; known: {list(CASES)}")
    base_ms = None
    for i, name in enumerate(names):
        build, query = CASES[name]
        fps = run_case(build, query, 18800 + i, a.window_s)
        med = float(np.median(fps))
        ms = 1000.0 / med if med > 0 else float("inf")
        if name == "empty":
            base_ms = ms
        extra = "" if base_ms is None or name == "empty" else f", +{ms - base_ms:.0f} ms a frame"
        print(
            f"{name}: {med:.1f} fps ({', '.join(f'{x:.1f}' for x in fps)}) = {ms:.0f} ms a frame"
            f"{extra}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
