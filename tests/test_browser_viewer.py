"""The viewer in a real browser: headless Debian Chromium driven by Playwright.

Starts the real demo (`navtest demo`: simulated base, the five rovers of the embedded trial, the
live evaluator, the recorder and the viewer, as separate processes), opens the page, waits for
the 3D scene, checks every rover's panel shows the evaluator's live metrics, clicks Stop then
Start for one rover (control messages to the evaluator) and sees its run state change, and saves
a screenshot to test-artifacts/. Ports: Zenoh 17640, HTTP 18640."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from navtest.proc import pid_alive, spawn_logged, stop_process, wait_http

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
def demo_url(tmp_path: Path) -> Iterator[str]:
    """The real demo on its own endpoint and port, stopped (and checked gone) afterwards."""
    require_chromium()
    out = tmp_path / "demo"
    demo = _spawn(
        [
            "-m",
            "navtest_cli.main",
            "demo",
            "--duration",
            "300",
            "--no-outage",
            "--out",
            str(out),
            "--endpoint",
            EP,
            "--port",
            str(PORT),
        ],
        tmp_path / "demo.log",
    )
    try:
        _wait_http(f"http://127.0.0.1:{PORT}", 60.0)
        yield f"http://127.0.0.1:{PORT}"
    finally:
        _kill(demo)
        demo.wait(30)
        pids_file = out / "pids.json"
        pids = json.loads(pids_file.read_text())["children"] if pids_file.exists() else []
        left = [pid for pid in pids if pid_alive(pid)]
        for pid in left:  # clean up before failing
            os.kill(pid, signal.SIGKILL)
        print((tmp_path / "demo.log").read_text(errors="replace")[-3000:])
        assert not left, f"processes left running: {left}"


def _text(page: Any) -> str:
    """The page's text; "" when the page is too busy to answer within 10 s (software WebGL on
    a loaded machine), so the caller's deadline decides."""
    from playwright.sync_api import Error as PlaywrightError

    try:
        return str(page.inner_text("body", timeout=10_000))
    except PlaywrightError:
        return ""


def _wait_text(page: Any, pred: Any, what: str, timeout: float = 30.0) -> str:
    t_end = time.monotonic() + timeout
    txt = ""
    while time.monotonic() < t_end:
        txt = _text(page)
        if pred(txt):
            return txt
        time.sleep(0.3)
    raise AssertionError(f"page never showed {what}; it shows:\n{txt[:3000]}")


def _panel(text: str, rover: str) -> str:
    """The page text of one rover's panel (from its heading to the next rover's)."""
    i = text.find(f"{rover} · ")
    if i < 0:
        return ""
    j = min(
        (k for k in (text.find(f"{r} · ", i + 1) for r in ROVERS if r != rover) if k > i),
        default=len(text),
    )
    return text[i:j]


def test_browser_shows_rovers_and_controls_runs(demo_url: str) -> None:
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
            page.goto(demo_url)
            page.wait_for_selector("canvas", timeout=30_000)  # the 3D scene
            # every rover's panel with the evaluator's live metrics
            txt = _wait_text(
                page,
                lambda t: (
                    all(f"Stop run {r}" in t for r in ROVERS)
                    and "5/5 rovers live" in t
                    and t.count("Fixes used / total") >= len(ROVERS)
                    and all("running · run" in _panel(t, r) for r in ("r1", "r3", "r4"))
                ),
                "a live panel for every rover, runs started automatically",
                timeout=90.0,
            )
            assert "km/h" in txt and "Ex / En / He" in txt
            # Stop, then Start, for r3 (its quadrilateral takes ~70 s, so it is mid-run): the
            # viewer sends control messages, the evaluator ends and opens runs, the page shows it
            run_now = int(_panel(txt, "r3").split("running · run ")[1].split()[0])
            page.get_by_role("button", name="Stop run r3").click()
            _wait_text(
                page,
                lambda t: f"finished · run {run_now}" in _panel(t, "r3"),
                "r3's run finished",
            )
            page.get_by_role("button", name="Start run r3").click()
            _wait_text(
                page,
                lambda t: f"running · run {run_now + 1}" in _panel(t, "r3"),
                "r3's next run running",
            )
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
