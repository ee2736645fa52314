"""Zenoh only (no navtest code): does a router's RSS grow with bursts of large messages?

A Python `mode: router` session, one process with N client sessions that each publish a
burst of `--per-burst` messages of `--size` bytes every `--period-s` (reliable, BLOCK), and a
subscriber process (FifoChannel) that takes them; the RSS of the router and the subscriber is
sampled every 2 s. The bursts mimic the rovers answering an evaluator's journal backfill.

    python bench/zenoh_burst_rss.py --size 80000 --seconds 120
    MALLOC_ARENA_MAX=2 python bench/zenoh_burst_rss.py --size 80000 --seconds 120
    BURST_SHM=0 python bench/zenoh_burst_rss.py --size 80000 --seconds 120   # no shared memory
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any


def zenoh_cfg(mode: str, port: int, shm: bool | None = None) -> Any:
    """A loopback Zenoh config (router listening / client connecting on `port`); shared
    memory off when `shm` is False (None: as the BURST_SHM environment variable says)."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    ep = json.dumps([f"tcp/127.0.0.1:{port}"])
    c.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", ep)
    c.insert_json5("scouting/multicast/enabled", "false")
    if shm is False or (shm is None and os.environ.get("BURST_SHM") == "0"):
        c.insert_json5("transport/shared_memory/enabled", "false")
    return c


def _role_router(port: int) -> None:
    import zenoh

    s = zenoh.open(zenoh_cfg("router", port))
    signal.sigwait({signal.SIGINT, signal.SIGTERM})
    s.close()


def _role_sub(port: int) -> None:
    import zenoh

    s = zenoh.open(zenoh_cfg("client", port))
    sub = s.declare_subscriber("burst/**", zenoh.handlers.FifoChannel(1 << 16))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    n = 0
    while not stop.is_set():
        x = sub.try_recv()
        if x is None:
            time.sleep(0.002)
            continue
        n += len(x.payload.to_bytes())
    s.close()


def _role_pub(port: int, n: int, size: int, per_burst: int, period_s: float) -> None:
    import zenoh

    sessions = [zenoh.open(zenoh_cfg("client", port)) for _ in range(n)]
    pubs = [
        s.declare_publisher(
            f"burst/{i}",
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        for i, s in enumerate(sessions)
    ]
    small = [s.declare_publisher(f"burst/{i}/live") for i, s in enumerate(sessions)]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def burst(p: Any) -> None:
        for _ in range(per_burst):
            p.put(os.urandom(size))

    next_burst = time.monotonic() + period_s
    while not stop.is_set():
        for p in small:  # the steady 10 Hz of small messages around the bursts
            p.put(os.urandom(150))
        if time.monotonic() >= next_burst:
            next_burst += period_s
            ts = [threading.Thread(target=burst, args=(p,)) for p in pubs]
            for t in ts:
                t.start()
            for t in ts:
                t.join()
        time.sleep(0.1)
    for s in sessions:
        s.close()


def _rss_mb(pid: int, field: str = "VmRSS") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return 0.0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--role", default=None)
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--publishers", type=int, default=20)
    ap.add_argument("--size", type=int, default=80_000)
    ap.add_argument("--per-burst", type=int, default=4)
    ap.add_argument("--period-s", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=120.0)
    a = ap.parse_args()
    if a.role == "router":
        _role_router(a.port)
        return 0
    if a.role == "sub":
        _role_sub(a.port)
        return 0
    if a.role == "pub":
        _role_pub(a.port, a.publishers, a.size, a.per_burst, a.period_s)
        return 0
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = int(sk.getsockname()[1])
    me = [sys.executable, __file__, "--port", str(port)]
    router = subprocess.Popen([*me, "--role", "router"])
    time.sleep(2.0)
    sub = subprocess.Popen([*me, "--role", "sub"])
    time.sleep(1.0)
    pub = subprocess.Popen(
        [*me, "--role", "pub", "--publishers", str(a.publishers), "--size", str(a.size),
         "--per-burst", str(a.per_burst), "--period-s", str(a.period_s)]
    )  # fmt: skip
    curves: dict[str, list[float]] = {"router": [], "sub": [], "pub": []}
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < a.seconds:
            for name, p in (("router", router), ("sub", sub), ("pub", pub)):
                curves[name].append(_rss_mb(p.pid))
            time.sleep(2.0)
        split = {
            n: f"RssAnon {_rss_mb(p.pid, 'RssAnon'):.0f} MB, RssShmem {_rss_mb(p.pid, 'RssShmem'):.0f} MB"
            for n, p in (("router", router), ("sub", sub), ("pub", pub))
        }
    finally:
        for p in (pub, sub, router):
            p.send_signal(signal.SIGTERM if p is not router else signal.SIGINT)
        for p in (pub, sub, router):
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
    arena = os.environ.get("MALLOC_ARENA_MAX", "unset")
    print(f"at the end: {split}; shared memory {os.environ.get('BURST_SHM', '1')}")
    print(f"size {a.size} B x {a.per_burst} per burst x {a.publishers} publishers every "
          f"{a.period_s} s, {a.seconds:.0f} s, MALLOC_ARENA_MAX={arena}")  # fmt: skip
    for name, v in curves.items():
        print(f"{name:>7} first/mid/last/peak MB {v[0]:.0f}/{v[len(v) // 2]:.0f}/{v[-1]:.0f}/"
              f"{max(v):.0f}  curve: {' '.join(f'{x:.0f}' for x in v[::5])}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
