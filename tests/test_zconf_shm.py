"""Zenoh's shared-memory transport stays off in navtest's sessions (issue 21, soak memory).

With it on, every session that sends a message of 3 KB or more creates a 16 MiB pool that every
receiving process on the host maps (and counts in its RSS): the soak's router, recorder,
evaluator and viewer carried one pool per rover. bench/zenoh_burst_rss.py shows it with Zenoh
alone; bench/probe_memory.py with navtest's processes."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from test_reconnect import free_port

from navtest.zconf import ZenohOptions, build_config, build_config_dict


def _rss_shmem_kb() -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("RssShmem:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


@pytest.mark.parametrize(
    "opts",
    [
        ZenohOptions(),
        ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7447",)),
        ZenohOptions(mode="router", listen=("tcp/127.0.0.1:7447",)),
    ],
)
def test_shared_memory_is_off_without_a_config_file(opts: ZenohOptions) -> None:
    assert build_config_dict(opts)["transport/shared_memory/enabled"] is False
    conf = json.loads(str(build_config(opts)))
    assert conf["transport"]["shared_memory"]["enabled"] is False


def test_large_messages_map_no_shared_memory_pool() -> None:
    """A peer sending 80 KB messages to another on loopback: no 16 MiB pool in this process."""
    before = _rss_shmem_kb()
    if before is None:
        pytest.skip("no RssShmem in /proc/self/status (not Linux)")
    port = free_port()
    a: Any = zenoh.open(
        build_config(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), default_endpoint=False))
    )
    b: Any = zenoh.open(
        build_config(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), default_endpoint=False))
    )
    try:
        got: list[int] = []
        sub = b.declare_subscriber("shm/probe", lambda s: got.append(len(s.payload.to_bytes())))
        time.sleep(0.5)
        pub = a.declare_publisher("shm/probe", congestion_control=zenoh.CongestionControl.BLOCK)
        for _ in range(10):
            pub.put(b"x" * 80_000)
        deadline = time.monotonic() + 5.0
        while len(got) < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert got == [80_000] * 10
        after = _rss_shmem_kb()
        assert after is not None
        # with shared memory on, the sender's pool alone adds ~16 MiB here
        assert after - before < 4 * 1024, f"RssShmem grew {before} -> {after} kB"
        sub.undeclare()
    finally:
        b.close()
        a.close()
