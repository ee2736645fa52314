"""Process plumbing shared by every long-running subcommand."""

from __future__ import annotations

import logging
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

from navtest.errors import ConfigError

log = logging.getLogger(__name__)

#: a parent puts its PID here (see `child_env`) so that the navtest child it starts watches it
PARENT_ENV = "NAVTEST_PARENT_PID"
#: how often an orphan-watching child asks who its parent is (s)
ORPHAN_POLL_S = 0.5
#: how long an orphan gets for its clean shutdown after the SIGTERM before it exits hard (s)
ORPHAN_GRACE_S = 60.0


def stop_event() -> threading.Event:
    """An Event that SIGINT or SIGTERM sets (clean shutdown, exit 0). Call from the main thread."""
    ev = threading.Event()

    def handler(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        ev.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return ev


def child_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """A copy of `base` (default: os.environ) that tells a navtest child to watch this process
    and stop cleanly when it dies (see `watch_parent_from_env`)."""
    env = dict(os.environ if base is None else base)
    env[PARENT_ENV] = str(os.getpid())
    return env


#: debugging aid, off by default: a directory where `memory_dump_from_env` writes its dumps
MEMDUMP_ENV = "NAVTEST_MEMDUMP"
#: seconds between two dumps (default 20)
MEMDUMP_EVERY_ENV = "NAVTEST_MEMDUMP_S"


def _malloc_figures() -> str:
    """glibc's own view of the C heap (Zenoh's Rust side allocates there too): in use, free but
    kept by malloc, mmapped; empty where there is no mallinfo2 (not glibc)."""
    import ctypes

    class MallInfo2(ctypes.Structure):
        _fields_ = [
            (n, ctypes.c_size_t)
            for n in (
                *("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks"),
                *("uordblks", "fordblks", "keepcost"),
            )
        ]

    try:
        f = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return ""
    f.restype = MallInfo2
    m = f()
    mb = 1 << 20
    return (
        f"malloc in use {m.uordblks / mb:.1f} MB, free kept {m.fordblks / mb:.1f} MB, "
        f"mmapped {m.hblkhd / mb:.1f} MB"
    )


def memory_dump_from_env(name: str) -> threading.Thread | None:
    """With $NAVTEST_MEMDUMP=DIR (a debugging aid, off by default): trace Python allocations
    (tracemalloc) and append to DIR/<name>-<pid>.txt every $NAVTEST_MEMDUMP_S seconds (default
    20) the RSS, glibc's heap figures, the traced Python heap, its 15 largest growths by source
    line since the first dump and the 15 most numerous object types. Returns the daemon thread,
    or None when the variable is unset."""
    out_dir = os.environ.get(MEMDUMP_ENV)
    if not out_dir:
        return None
    import gc
    import tracemalloc
    from collections import Counter

    every_s = float(os.environ.get(MEMDUMP_EVERY_ENV, "20"))
    path = Path(out_dir) / f"{name}-{os.getpid()}.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    tracemalloc.start(1)

    def rss_mb() -> float:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return 0.0

    def dump() -> None:
        first: tracemalloc.Snapshot | None = None
        t0 = time.monotonic()
        while True:
            time.sleep(every_s)
            snap = tracemalloc.take_snapshot()
            first = first or snap
            traced, peak = tracemalloc.get_traced_memory()
            types = Counter(type(o).__name__ for o in gc.get_objects())
            lines = [
                f"=== t {time.monotonic() - t0:.0f} s: RSS {rss_mb():.1f} MB; "
                f"{_malloc_figures()}; Python traced {traced / 2**20:.1f} MB "
                f"(peak {peak / 2**20:.1f} MB)",
                "growth since the first dump:",
                *(f"  {st}" for st in snap.compare_to(first, "lineno")[:15]),
                "objects: " + ", ".join(f"{k} {n}" for k, n in types.most_common(15)),
            ]
            with path.open("a") as f:
                f.write("\n".join(lines) + "\n")

    t = threading.Thread(target=dump, name="navtest-memdump", daemon=True)
    t.start()
    return t


def watch_parent(
    parent_pid: int, poll_s: float = ORPHAN_POLL_S, grace_s: float = ORPHAN_GRACE_S
) -> threading.Thread:
    """Watch `parent_pid` from a daemon thread; once it is gone (or the process between us,
    a wrapper such as `ip netns exec`, is), send ourselves SIGTERM (the normal clean shutdown:
    files finished, ports released), and exit hard if that has not ended the process after
    `grace_s`. Returns the started thread."""
    # polled rather than Linux's PR_SET_PDEATHSIG: that fires when the parent's spawning
    # *thread* ends (not the process) and exists only on Linux; this works on any POSIX
    first_ppid = os.getppid()

    def gone() -> bool:
        return os.getppid() != first_ppid or not pid_alive(parent_pid)

    def watch() -> None:
        while not gone():
            time.sleep(poll_s)
        log.warning("parent process %d is gone: stopping (SIGTERM to ourselves)", parent_pid)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(grace_s)
        log.error("still running %.0f s after our parent died: exiting now", grace_s)
        os._exit(1)

    t = threading.Thread(target=watch, name="navtest-parent-watch", daemon=True)
    t.start()
    return t


def watch_parent_from_env() -> threading.Thread | None:
    """`watch_parent` of the PID in $NAVTEST_PARENT_PID when a parent set it (`child_env`);
    the variable is removed so that our own children do not watch a grandparent."""
    raw = os.environ.pop(PARENT_ENV, None)
    if raw is None:
        return None
    try:
        pid = int(raw)
    except ValueError:
        log.warning("%s=%r is not a PID: not watching the parent", PARENT_ENV, raw)
        return None
    return watch_parent(pid) if pid > 1 else None


def spawn_logged(
    argv: list[str], log_path: Path, cwd: Path | None = None
) -> subprocess.Popen[bytes]:
    """Start `argv` in its own session with stdout+stderr into `log_path` (tests, benches);
    a navtest child stops by itself when this process dies."""
    with log_path.open("wb") as f:
        return subprocess.Popen(
            argv,
            cwd=cwd,
            stdout=f,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=child_env(),
        )


def stop_process(p: subprocess.Popen[Any] | None, timeout_s: float = 10.0) -> None:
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
    """True while process `pid` runs (a zombie awaiting its parent's wait() does not count,
    where /proc tells)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's: it exists
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except FileNotFoundError:
        # gone since os.kill, or no /proc at all (not Linux), where os.kill decides
        return not Path("/proc/self").exists()
    except OSError:
        return True


def port_free(host: str, port: int) -> bool:
    """True when a TCP server could listen on (host, port) now (SO_REUSEADDR, as servers bind:
    a port in TIME_WAIT is free, one that a socket listens on is not)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as e:
        raise ConfigError(f"--host {host}: not an address of this machine ({e})") from e
    for family, kind, proto, _name, addr in infos:
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(addr)
            except OSError:
                return False
    return True


def _listen_inodes(port: int) -> set[str]:
    """Inodes of the sockets listening on TCP `port` (Linux /proc/net/tcp and tcp6)."""
    inodes: set[str] = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            # local_address is HEXIP:HEXPORT; state 0A is LISTEN
            if len(f) > 9 and f[3] == "0A" and int(f[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(f[9])
    return inodes


def port_holder(port: int) -> str | None:
    """Who listens on TCP `port`: "pid N (command line)" when this user can see the process,
    else what `ss -ltnp` says, else None."""
    inodes = _listen_inodes(port)
    if inodes:
        wanted = {f"socket:[{i}]" for i in inodes}
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                fds = list((d / "fd").iterdir())
                if not any(os.readlink(fd) in wanted for fd in fds):
                    continue
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue  # gone, or another user's
            return f"pid {d.name} ({cmd.strip()[:160]})"
    ss = shutil.which("ss")
    if ss is not None:
        try:
            r = subprocess.run(
                [ss, "-Hltnp", f"sport = :{port}"], capture_output=True, text=True, timeout=5
            )
        except (OSError, subprocess.SubprocessError):
            return None
        users = " ".join(r.stdout.split()[5:]) if r.returncode == 0 else ""
        if users:
            return users
    return None


def require_free_port(host: str, port: int, flag: str = "--port") -> None:
    """Raise ConfigError (one line: the port, who holds it, the `flag` to use) when a server
    could not listen on (host, port)."""
    if port_free(host, port):
        return
    holder = port_holder(port)
    alt = next((p for p in range(port + 1, min(port + 200, 65536)) if port_free(host, p)), None)
    by = f"by {holder}" if holder else "by a process this user cannot see"
    use = f"stop it or use {flag} {alt}" if alt is not None else f"stop it or pick another {flag}"
    raise ConfigError(f"port {port} on {host} is taken {by}: {use}")
