"""Soak (slow): a base and the five demo rovers at 20 Hz for a minute, the base restarted
midway. Every fix arrives once and in order (no sequence gap), every rover's journal holds
exactly what it published, statuses keep coming, memory does not grow."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from test_base import Collector, Procs, open_zenoh, procs, zargs

__all__ = ["procs"]

PORT = 17470
ROVERS = ["r1", "r2", "r3", "r4", "r5"]


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


@pytest.mark.slow
def test_soak_five_rovers_20hz(procs: Procs, tmp_path: Path) -> None:
    z = open_zenoh(listen=f"tcp/127.0.0.1:{PORT}")
    jdir = tmp_path / "journal"
    try:
        col = Collector(z, "navtest/demo/rover/**")
        base = procs.start("base", "base", "--sim", *zargs(PORT))
        rp = {
            r: procs.start(
                r,
                "rover",
                "--sim",
                "--id",
                r,
                "--sim-rate",
                "20",
                "--journal",
                str(jdir),
                *zargs(PORT),
            )
            for r in ROVERS
        }
        col.wait(lambda c: all(c.decoded(f"/{r}/fix") for r in ROVERS), 60, "all rovers")
        time.sleep(5)
        rss0 = {r: _rss_kb(p.pid) for r, p in rp.items()}
        time.sleep(25)
        assert procs.stop(base) == 0
        time.sleep(8)
        procs.start("base2", "base", "--sim", *zargs(PORT))
        time.sleep(25)
        rss1 = {r: _rss_kb(p.pid) for r, p in rp.items()}
        for p in rp.values():
            assert procs.stop(p) == 0
        time.sleep(0.5)
    finally:
        z.close()
    for r in ROVERS:
        fixes = col.decoded(f"/rover/{r}/fix")
        seqs = [f["seq"] for f in fixes]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"{r}: gap or duplicate"
        assert len(fixes) > 20 * 55, (r, len(fixes))
        assert {f["quality"] for f in fixes} >= {4, 5}  # fixed, and float while the base was off
        statuses = col.decoded(f"/rover/{r}/status")
        assert len(statuses) >= 55
        files = list((jdir / "demo" / r).glob("*.mcap"))
        assert len(files) == 1
        with open(files[0], "rb") as fh:
            journaled = [
                m.data for _s, c, m in make_reader(fh).iter_messages() if c.topic.endswith("/fix")
            ]
        published = [pl for k, pl, _t in col.items if k.endswith(f"/{r}/fix")]
        # the journal starts with the first fix; the subscriber may have missed none after
        assert journaled[-len(published) :] == published
        assert rss1[r] - rss0[r] < 20_000, (r, rss0[r], rss1[r])  # < 20 MB growth in 50 s
