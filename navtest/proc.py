"""Process plumbing shared by every long-running subcommand."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import threading
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def stop_event() -> threading.Event:
    """An Event that SIGINT or SIGTERM sets (clean shutdown, exit 0). Call from the main thread."""
    ev = threading.Event()

    def handler(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        ev.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return ev


def spawn_logged(
    argv: list[str], log_path: Path, cwd: Path | None = None
) -> subprocess.Popen[bytes]:
    """Start `argv` in its own session with stdout+stderr into `log_path` (tests, benches)."""
    with log_path.open("wb") as f:
        return subprocess.Popen(
            argv, cwd=cwd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True
        )


def stop_process(p: subprocess.Popen[bytes] | None, timeout_s: float = 10.0) -> None:
    """SIGINT (a clean shutdown) for a process we started, SIGKILL after `timeout_s`."""
    if p is None or p.poll() is not None:
        return
    p.send_signal(signal.SIGINT)
    try:
        p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


def wait_until(cond: Callable[[], bool], timeout_s: float, poll_s: float = 0.05) -> bool:
    """True as soon as cond() is true (polled every poll_s), False after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(poll_s)
    return False


def wait_http(url: str, timeout_s: float = 30.0) -> bool:
    """True once `url` answers HTTP 200 (polled every 0.2 s), False after `timeout_s`."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return True
        except OSError:
            time.sleep(0.2)
    return False


def pid_alive(pid: int) -> bool:
    """True while process `pid` runs (a zombie awaiting its parent's wait() does not count)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except OSError:
        return False
