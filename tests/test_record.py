"""`navtest record` as a real process: kill -9 loses at most the last chunk (about a second),
rotation by size, and what it records opens with the mcap package. Zenoh ports 17540-17549."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from navtest import keys, schema
from navtest.recording import read_recording
from navtest.zconf import ZenohOptions, open_session, publisher_fix

ROOT = Path(__file__).resolve().parent.parent
NAVTEST = [sys.executable, "-m", "navtest_cli.main"]


def start_recorder(port: int, out: Path, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [*NAVTEST, "record", "--trial", "rec", "-o", str(out), "--flush-s", "0.5",
         "--no-default-endpoint", "--listen", f"tcp/127.0.0.1:{port}", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip


def out_glob(out: Path) -> list[Path]:
    """The recorder's file(s) so far (rotation adds -NNN)."""
    return sorted(out.parent.glob(out.stem + "*.mcap"))


def publish_fixes(port: int, n: int, rate_hz: float, out: Path) -> tuple[list[int], Any]:
    """Publish n fixes of rover r1 at rate_hz once the recorder subscribes; returns the
    wall time (ns) each was published."""
    s = open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), default_endpoint=False))
    pub = publisher_fix(s, keys.rover_fix("rec", "r1"))
    t_end = time.monotonic() + 20
    while not pub.matching_status and time.monotonic() < t_end:
        time.sleep(0.05)
    assert pub.matching_status, "the recorder never subscribed"
    # when the subscriber is declared after this session connected, puts can be lost for a
    # while (measured ~0.6 s, longer on a loaded machine) although matching_status is true:
    # probe on another rover's key until a probe shows up in the recorder's file
    probe = publisher_fix(s, keys.rover_fix("rec", "probe"))
    t_end = time.monotonic() + 30
    k = 0
    while time.monotonic() < t_end:
        pf = schema.Fix(rover="probe", seq=k, t_gnss_ns=k, t_pub_ns=time.time_ns(),
                        lat_deg=0.0, lon_deg=0.0)  # fmt: skip
        probe.put(pf.encode())
        k += 1
        time.sleep(0.2)
        files = out_glob(out)
        if files and "probe" in read_recording(files).fixes:
            break
    else:
        raise AssertionError("the recorder never recorded a probe")
    sent = []
    t0 = time.time_ns()
    for i in range(n):
        now = time.time_ns()
        f = schema.Fix(rover="r1", seq=i, t_gnss_ns=t0 + i * 20_000_000, t_pub_ns=now,
                       lat_deg=41.76, lon_deg=123.42, h_m=40.0, quality=4)  # fmt: skip
        pub.put(f.encode())
        sent.append(now)
        time.sleep(1.0 / rate_hz)
    return sent, s


def test_kill_9_loses_at_most_the_last_chunk(tmp_path: Path) -> None:
    out = tmp_path / "k.mcap"
    p = start_recorder(17540, out)
    try:
        sent, s = publish_fixes(17540, 150, 50.0, out)  # 3 s of fixes
        t_kill = time.time_ns()
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        s.close()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    rec = read_recording(out)
    assert rec.truncated  # no footer: it was killed
    seqs = sorted(rec.fixes["r1"].seq.tolist())
    # every fix up to the last complete chunk, nothing missing inside
    first = seqs[0]
    assert first <= 5
    assert seqs == list(range(first, first + len(seqs)))
    lost = sent[first + len(seqs) :]
    # everything older than flush period + margin before the kill was on disk
    assert all(t > t_kill - 1_500_000_000 for t in lost), (len(seqs), len(sent))
    assert first + len(seqs) >= 150 - 50 * 1.5


def test_rotation_and_clean_stop(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    out = tmp_path / "rot.mcap"
    p = start_recorder(17541, out, "--rotate-mb", "0.02", "--chunk-kib", "4")
    try:
        _sent, s = publish_fixes(17541, 300, 150.0, out)
        time.sleep(1.0)
        s.close()
        p.send_signal(signal.SIGINT)
        assert p.wait(20) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    files = out_glob(out)
    assert len(files) >= 2, list(tmp_path.iterdir())
    for f in files:  # every rotated file is complete and readable by the mcap package
        with f.open("rb") as fh:
            assert make_reader(fh).get_summary() is not None
    rec = read_recording(files)
    assert not rec.truncated
    seqs = sorted(rec.fixes["r1"].seq.tolist())
    assert seqs == list(range(300))
    assert rec.topics["foxglove/rec/r1"] == len(seqs)


def test_record_needs_output_flag() -> None:
    r = subprocess.run(
        [*NAVTEST, "record", "--trial", "rec"], cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode == 2 and "-o" in r.stderr


@pytest.mark.parametrize("bad", ["bad trial name!"])
def test_record_rejects_bad_trial_name(tmp_path: Path, bad: str) -> None:
    r = subprocess.run(
        [*NAVTEST, "record", "--trial", bad, "-o", str(tmp_path / "x.mcap"), "--no-default-endpoint"],
        cwd=ROOT, capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert r.returncode == 2 and "--trial" in r.stderr
