"""Run `navtest router` as a subprocess and read its log: used by the deployment tests, the
multi-host tests and anyone who wants a secured router on a laptop.

`RouterProcess` starts the router with a configuration written by `router_config_dict`,
waits until it listens, collects every log line (Zenoh's and navtest's) in memory, and stops
it by PID (SIGINT, then SIGKILL) on exit, even when the caller fails.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from navtest.errors import ConfigError
from navtest.proc import child_env, stop_process


class RouterProcess:
    """A `navtest router --config FILE` subprocess with its log captured.

    `prefix` is prepended to the command (e.g. `["ip", "netns", "exec", "ntst-r"]`)."""

    def __init__(
        self,
        config: dict[str, Any],
        workdir: str | Path,
        *,
        prefix: Sequence[str] = (),
        extra_args: Sequence[str] = (),
        env: dict[str, str] | None = None,
        ready_timeout_s: float = 20.0,
    ) -> None:
        self.workdir = Path(workdir)
        self.config_path = self.workdir / "router.json5"
        self.config_path.write_text(json.dumps(config, indent=2))
        self.cmd = [
            *prefix,
            sys.executable,
            "-m",
            "navtest_cli.main",
            "router",
            "--config",
            str(self.config_path),
            *extra_args,
        ]
        # the router stops by itself if this process dies (kill -9): no orphan holds its port
        self.env = child_env(dict(os.environ) if env is None else env)
        # the router's own filter (navtest router's default) must not be overridden by a
        # RUST_LOG the test runner happens to have
        self.env.pop("RUST_LOG", None)
        self.ready_timeout_s = ready_timeout_s
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self.proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._lock:
                self.lines.append(line.rstrip("\n"))
            if "listening on" in line:
                self._ready.set()
        self._ready.set()

    def start(self) -> RouterProcess:
        """Start the router and wait until it listens; raises ConfigError with its log when it
        exits or does not come up in time."""
        self.proc = subprocess.Popen(
            self.cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=self.env,
            cwd=self.workdir,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        if not self._ready.wait(self.ready_timeout_s) or self.proc.poll() is not None:
            self.stop()
            raise ConfigError("navtest router did not start:\n" + self.log())
        return self

    def log(self) -> str:
        """Everything the router printed so far, ANSI colours removed."""
        with self._lock:
            text = "\n".join(self.lines)
        return _strip_ansi(text)

    def wait_for_log(self, *needles: str, timeout_s: float = 5.0) -> str | None:
        """The first log line containing every needle, waiting up to `timeout_s`; None if none."""
        deadline = time.monotonic() + timeout_s
        while True:
            for line in self.log().splitlines():
                if all(n in line for n in needles):
                    return line
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.05)

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGINT, then SIGKILL after `timeout_s`; returns the exit status."""
        p = self.proc
        if p is None:
            return None
        stop_process(p, timeout_s)
        if self._reader is not None:
            self._reader.join(2)
        return p.returncode

    def __enter__(self) -> RouterProcess:
        return self.start()

    def __exit__(
        self,
        et: type[BaseException] | None,
        ev: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


def _strip_ansi(text: str) -> str:
    out: list[str] = []
    i = 0
    while i < len(text):
        if text[i] == "\x1b" and i + 1 < len(text) and text[i + 1] == "[":
            j = i + 2
            while j < len(text) and not text[j].isalpha():
                j += 1
            i = j + 1
            continue
        out.append(text[i])
        i += 1
    return "".join(out)
