"""The viewer in a real browser: headless Debian Chromium driven by Playwright.

Starts `navtest viewer` and a synthetic feed (fixes, statuses and evaluator-like live metrics
for the 5 rovers of the demo trial; it answers Stop/Start like the evaluator), opens the page,
waits for the 3D scene, checks every rover's panel shows live metrics, clicks Stop then Start
for one rover and sees the run state change, and saves a screenshot to test-artifacts/.
Ports: Zenoh 17640, HTTP 18640."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from navtest.proc import spawn_logged, stop_process, wait_http

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
EP = "tcp/127.0.0.1:17640"
PORT = 18640
ROVERS = ("r1", "r2", "r3", "r4", "r5")

pytestmark = pytest.mark.browser


def require_chromium() -> None:
    """Skip loudly when the browser cannot run here."""
    if not os.path.exists(CHROMIUM):
        pytest.skip(
            f"BROWSER TEST SKIPPED: {CHROMIUM} is absent; install it with "
            "`sudo bash scripts/install-test-deps.sh` (Debian's chromium package)"
        )
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as e:
        pytest.skip(f"BROWSER TEST SKIPPED: the playwright Python package is missing ({e})")


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    return spawn_logged([sys.executable, *args], log, ROOT)


def _kill(p: subprocess.Popen[bytes]) -> None:
    stop_process(p)


def _wait_http(url: str, timeout: float = 30.0) -> None:
    if not wait_http(url, timeout):
        raise AssertionError(f"{url} did not answer in {timeout} s")


@pytest.fixture()
def viewer_and_feed(tmp_path: Path) -> Iterator[str]:
    require_chromium()
    zen = ["--no-default-endpoint"]
    viewer = _spawn(
        [
            "-m",
            "navtest_cli.main",
            "viewer",
            "--trial",
            "demo",
            "--port",
            str(PORT),
            *zen,
            "--listen",
            EP,
        ],
        tmp_path / "viewer.log",
    )
    feed = None
    try:
        url = f"http://127.0.0.1:{PORT}"
        _wait_http(url)
        feed = _spawn(
            ["-m", "viewer.testfeed", "--trial", "demo", "--rate", "5", *zen, "--connect", EP],
            tmp_path / "feed.log",
        )
        yield url
    finally:
        if feed is not None:
            _kill(feed)
        _kill(viewer)
        for p in (feed, viewer):
            assert p is None or p.poll() is not None, "a process was left running"
        print((tmp_path / "viewer.log").read_text(errors="replace")[-3000:])


def _text(page: Any) -> str:
    return str(page.inner_text("body"))


def _wait_text(page: Any, pred: Any, what: str, timeout: float = 30.0) -> str:
    t_end = time.monotonic() + timeout
    txt = ""
    while time.monotonic() < t_end:
        txt = _text(page)
        if pred(txt):
            return txt
        time.sleep(0.3)
    raise AssertionError(f"page never showed {what}; it shows:\n{txt[:3000]}")


def test_browser_shows_rovers_and_controls_runs(viewer_and_feed: str) -> None:
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(exist_ok=True)
    with sync_playwright() as p, tempfile.TemporaryDirectory() as user_dir:
        ctx = p.chromium.launch_persistent_context(
            user_dir,
            executable_path=CHROMIUM,
            args=CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1600, "height": 1000},
        )
        try:
            page = ctx.new_page()
            page.goto(viewer_and_feed)
            page.wait_for_selector("canvas", timeout=30_000)  # the 3D scene
            # every rover's panel with live metrics
            txt = _wait_text(
                page,
                lambda t: (
                    all(f"Stop run {r}" in t for r in ROVERS)
                    and t.count("Run 1 (running)") >= len(ROVERS)
                    and t.count("Max speed") >= len(ROVERS)
                ),
                "a live panel for every rover",
            )
            assert "5/5 rovers live" in txt
            assert "km/h" in txt and "Ex / En / He" in txt
            # Stop, then Start, for r2: the evaluator-side state changes and the page shows it
            page.get_by_role("button", name="Stop run r2").click()
            _wait_text(page, lambda t: "finished · run 1" in t, "r2's run finished")
            _wait_text(page, lambda t: "r2 · run 1" in t, "the finished run listed")
            page.get_by_role("button", name="Start run r2").click()
            _wait_text(page, lambda t: "running · run 2" in t, "r2's run 2 running")
            time.sleep(2.0)  # let a few more track segments arrive
            shot = ARTIFACTS / "browser-viewer.png"
            page.screenshot(path=str(shot))
            assert shot.stat().st_size > 20_000
            # the scene is drawn (not a blank canvas): many distinct colours in the 3D view
            from PIL import Image

            canvas = ARTIFACTS / "browser-viewer-canvas.png"
            page.locator("canvas").first.screenshot(path=str(canvas))
            img = Image.open(canvas).convert("RGB")
            colours = img.getcolors(maxcolors=1_000_000) or []
            assert len(colours) > 200, f"the 3D view looks blank ({len(colours)} colours)"
        finally:
            ctx.close()
