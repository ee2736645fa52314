"""Zenoh only (no navtest code): what one queued sample costs in a FifoChannel.

A Python router, one process with 20 client sessions publishing 150-byte messages at 10 Hz
each, and a subscriber (FifoChannel of `CAP`) that does not read for `STALL_S` seconds; it
prints its RSS growth per queued sample (shared memory off, as navtest's sessions have it).

    python bench/zenoh_stall_rss.py [CAP [STALL_S]]      (defaults 65536, 30)
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from zenoh_burst_rss import zenoh_cfg


def _cfg(mode: str, port: int) -> Any:
    return zenoh_cfg(mode, port, shm=False)


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _router(port: int) -> None:
    import zenoh

    s = zenoh.open(_cfg("router", port))
    signal.sigwait({signal.SIGTERM, signal.SIGINT})
    s.close()


def _publishers(port: int) -> None:
    import zenoh

    sessions = [zenoh.open(_cfg("client", port)) for _ in range(20)]
    pubs = [
        s.declare_publisher(f"stall/{i}", congestion_control=zenoh.CongestionControl.BLOCK)
        for i, s in enumerate(sessions)
    ]
    while True:
        for p in pubs:
            p.put(os.urandom(150))
        time.sleep(0.1)


def _subscriber(port: int, cap: int, stall_s: float) -> None:
    import zenoh

    s = zenoh.open(_cfg("client", port))
    sub = s.declare_subscriber("stall/**", zenoh.handlers.FifoChannel(cap))
    time.sleep(1.0)
    r0 = _rss_mb()
    time.sleep(stall_s)
    r1 = _rss_mb()
    n = 0
    while sub.try_recv() is not None:
        n += 1
    time.sleep(1.0)
    print(
        f"FifoChannel({cap}), {stall_s:.0f} s without reading: {n} samples queued, RSS "
        f"{r0:.1f} -> {r1:.1f} MB ({1024 * (r1 - r0) / max(n, 1):.2f} kB per queued sample); "
        f"{_rss_mb():.1f} MB after reading them"
    )
    s.close()


def main() -> int:
    if len(sys.argv) > 2 and sys.argv[1] in ("--router", "--publishers"):
        port = int(sys.argv[2])
        if sys.argv[1] == "--router":
            _router(port)
        else:
            _publishers(port)
        return 0
    cap = int(sys.argv[1]) if len(sys.argv) > 1 else 65536
    stall_s = float(sys.argv[2]) if len(sys.argv) > 2 else 30.0
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = int(sk.getsockname()[1])
    router = subprocess.Popen([sys.executable, __file__, "--router", str(port)])
    time.sleep(1.5)
    pubs = subprocess.Popen([sys.executable, __file__, "--publishers", str(port)])
    time.sleep(2.0)
    try:
        _subscriber(port, cap, stall_s)
    finally:
        for p in (pubs, router):
            p.send_signal(signal.SIGTERM)
        for p in (pubs, router):
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())
