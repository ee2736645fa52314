"""No orphans: a navtest parent killed with `kill -9` leaves no child behind; each child notices
within a second, runs its clean shutdown (files finished, ports released) and exits. A port
that is taken is refused before anything starts, naming the holder and a free `--port`.
Ports: Zenoh 17661, HTTP 18661 (the demo), 18662+ (taken-port checks)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from navtest import recording
from navtest.proc import pid_alive, port_free, port_holder, wait_until
from navtest.trial import load_trial
from viewer.cli import DEMO_TRIAL

ROOT = Path(__file__).resolve().parent.parent


def _children_of(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def _kill_all(pids: list[int]) -> None:
    for pid in pids:
        if pid_alive(pid):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("wrapped", [False, True], ids=["direct", "through-a-shell"])
def test_child_stops_cleanly_when_its_parent_is_killed(tmp_path: Path, wrapped: bool) -> None:
    """Killed with `kill -9`, the parent leaves no child: started directly or through a
    wrapper that stays between them (a shell that forks), the child runs its SIGTERM
    handler within a second and exits; while the parent lives the child keeps running."""
    done = tmp_path / "child-finished"
    child = textwrap.dedent(
        f"""
        import signal, sys, time
        from navtest.proc import watch_parent_from_env
        def stop(*_):
            open({str(done)!r}, "w").write("clean")
            sys.exit(0)
        signal.signal(signal.SIGTERM, stop)
        watch_parent_from_env()
        while True:
            time.sleep(0.1)
        """
    )
    parent = textwrap.dedent(
        f"""
        import subprocess, sys, time
        from navtest.proc import child_env
        argv = [sys.executable, "-c", {child!r}]
        if {wrapped!r}:
            argv = ["sh", "-c", '"$0" "$@"; echo wrapper done', *argv]
        p = subprocess.Popen(argv, env=child_env(), start_new_session=True)
        print(p.pid, flush=True)
        time.sleep(600)
        """
    )
    par = subprocess.Popen(
        [sys.executable, "-c", parent], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    assert par.stdout is not None
    kid = int(par.stdout.readline())
    if wrapped:  # the shell's own child is the navtest one
        assert wait_until(lambda: bool(_children_of(kid)), 5.0)
        kid = _children_of(kid)[0]
    try:
        time.sleep(1.0)
        assert pid_alive(kid) and not done.exists()  # a live parent: the child keeps running
        par.kill()
        par.wait()
        assert wait_until(lambda: not pid_alive(kid), 5.0), "the orphan kept running"
        assert done.read_text() == "clean"  # its SIGTERM handler (the clean shutdown) ran
    finally:
        _kill_all([kid])


def test_demo_killed_hard_leaves_no_orphans(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    trial = load_trial(DEMO_TRIAL)
    n_children = 4 + len(trial.rovers)  # recorder, evaluator, viewer, base, one per rover
    with (tmp_path / "demo.out").open("w") as so:
        demo = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "navtest_cli.main",
                "demo",
                "--duration",
                "300",
                "--no-outage",
                "--out",
                str(out),
                "--endpoint",
                "tcp/127.0.0.1:17661",
                "--port",
                "18661",
            ],
            cwd=ROOT,
            stdout=so,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    pids: list[int] = []

    def children() -> list[int]:
        try:
            return list(json.loads((out / "pids.json").read_text())["children"])
        except (OSError, ValueError, KeyError):
            return []

    try:
        assert wait_until(lambda: len(children()) == n_children, 60.0), (
            tmp_path / "demo.out"
        ).read_text()
        pids = children()
        # let the rovers publish and the recorder write a few chunks
        assert wait_until(lambda: "running for" in (tmp_path / "demo.out").read_text(), 60.0)
        time.sleep(8.0)
        assert all(pid_alive(p) for p in pids), "a child died before the demo was killed"
        t_kill = time.monotonic()
        os.kill(demo.pid, signal.SIGKILL)
        demo.wait()
        gone = wait_until(lambda: not any(pid_alive(p) for p in pids), 30.0)
        left = [p for p in pids if pid_alive(p)]
        logs = "\n".join(
            f"== {f.name}\n{f.read_text(errors='replace')[-1200:]}"
            for f in sorted((out / "logs").glob("*.log"))
        )
        assert gone, f"children still running 30 s after kill -9 of the demo: {left}\n{logs}"
        took_s = time.monotonic() - t_kill
    finally:
        _kill_all([demo.pid, *pids])
    # each child saw its parent go and shut down by itself (no hard exit)
    for f in sorted((out / "logs").glob("*.log")):
        text = f.read_text(errors="replace")
        assert "parent process" in text and "is gone" in text, f"{f.name}:\n{text[-1500:]}"
        assert "exiting now" not in text, f"{f.name}:\n{text[-1500:]}"
    assert took_s < 30.0
    # the recorder finished its file: readable to the end, every rover's fixes in it
    rec = recording.read_recording(out / "recording.mcap")
    assert not rec.truncated and not rec.errors, rec.errors
    for r in trial.rovers:
        assert len(rec.fixes.get(r.id, ())) > 0, f"no fixes of {r.id} recorded"
    assert port_free("127.0.0.1", 18661)  # the viewer let go of its port


@pytest.fixture
def held_port() -> Iterator[tuple[socket.socket, int]]:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s, s.getsockname()[1]
    s.close()


def test_taken_port_names_the_holder_and_a_free_port(
    tmp_path: Path, held_port: tuple[socket.socket, int]
) -> None:
    _s, port = held_port
    assert not port_free("127.0.0.1", port)
    holder = port_holder(port)
    assert holder is not None and holder.startswith(f"pid {os.getpid()} ")
    for cmd in (
        ["demo", "--duration", "5", "--out", str(tmp_path / "d"), "--port", str(port)],
        ["viewer", "--duration", "5", "--port", str(port)],
    ):
        r = subprocess.run(
            [sys.executable, "-m", "navtest_cli.main", *cmd],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 2, r.stderr
        line = r.stderr.strip()
        assert "\n" not in line and "Traceback" not in line, line
        assert f"port {port} on 127.0.0.1 is taken by pid {os.getpid()} " in line, line
        alt = int(line.rsplit("--port ", 1)[1])
        assert alt != port and port_free("127.0.0.1", alt), line
    assert not (tmp_path / "d" / "pids.json").exists()  # nothing was started
