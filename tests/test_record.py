"""`navtest record` as a real process: kill -9 loses at most the last chunk (about a second),
rotation by size, and what it records opens with the mcap package. Zenoh ports 17540-17549."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from navtest import keys, schema
from navtest.proc import child_env
from navtest.recording import read_recording
from navtest.zconf import ZenohOptions, open_session, publisher_fix

ROOT = Path(__file__).resolve().parent.parent
NAVTEST = [sys.executable, "-m", "navtest_cli.main"]


def start_recorder(port: int, out: Path, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [*NAVTEST, "record", "--trial", "rec", "-o", str(out), "--flush-s", "0.5",
         "--no-default-endpoint", "--listen", f"tcp/127.0.0.1:{port}", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        env=child_env({**os.environ, "PYTHONUNBUFFERED": "1"}),
    )  # fmt: skip


def out_glob(out: Path) -> list[Path]:
    """The recorder's file(s) so far (rotation adds -NNN)."""
    return sorted(out.parent.glob(out.stem + "*.mcap"))


def publish_fixes(
    port: int, n: int, rate_hz: float, out: Path, north_step_m: float = 0.0
) -> tuple[list[int], Any]:
    """Publish n fixes of rover r1 at rate_hz (each `north_step_m` north of the one before)
    once the recorder subscribes; returns the wall time (ns) each was published."""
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
                       lat_deg=41.76 + i * north_step_m / 111_050.0, lon_deg=123.42, h_m=40.0,
                       quality=4)  # fmt: skip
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


TRIAL = """
name = "rec"
origin = { lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }
[[rover]]
id = "r1"
path = { kind = "line", from_m = [0.0, 0.0], to_m = [0.0, 60.0] }
"""


def evaluate_json(trial: Path, mcap: Path, out: Path) -> dict[str, Any]:
    r = subprocess.run(
        [*NAVTEST, "evaluate", "--trial", str(trial), str(mcap), "--json", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    d: dict[str, Any] = json.loads(out.read_text())
    return d


def without_file_names(d: Any, names: tuple[str, ...]) -> Any:
    """The report with the recording's file name replaced (it is the one thing that differs)."""
    if isinstance(d, dict):
        return {k: without_file_names(v, names) for k, v in d.items()}
    if isinstance(d, list):
        return [without_file_names(v, names) for v in d]
    if isinstance(d, str):
        for n in names:
            d = d.replace(n, "FILE")
    return d


def test_kill_9_then_recover_gives_a_valid_file_and_the_same_report(tmp_path: Path) -> None:
    """kill -9 in the middle of recording: every complete chunk is readable, `navtest recover`
    writes a valid indexed MCAP (summary, statistics, chunk index) with every readable message,
    and `navtest evaluate` reports the same on the crashed file and on its recovered copy."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader

    out = tmp_path / "crash.mcap"
    p = start_recorder(17542, out)
    try:
        _sent, s = publish_fixes(17542, 200, 50.0, out, north_step_m=0.25)
        p.send_signal(signal.SIGKILL)  # by its PID, mid-recording
        p.wait(10)
        s.close()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    crashed = read_recording(out)
    assert crashed.truncated and len(crashed.fixes["r1"]) > 100
    with out.open("rb") as f:  # the mcap package reads the same complete chunks
        n_lib = 0
        with contextlib.suppress(Exception):  # it raises at the cut
            for r in StreamReader(f, emit_chunks=True).records:
                n_lib += type(r).__name__ == "Chunk"
    assert crashed.chunks == n_lib > 0
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run([*NAVTEST, "recover", str(out), "-o", str(fixed)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"kept {crashed.messages} messages" in r.stdout, r.stdout
    assert "dropped: truncated 1" in r.stdout
    with fixed.open("rb") as f:
        rd = make_reader(f)
        summary = rd.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == crashed.messages
        assert summary.chunk_indexes
        n_fix = sum(1 for _s, c, _m in rd.iter_messages() if c.topic.endswith("/r1/fix"))
    rec2 = read_recording(fixed)
    assert not rec2.errors and not rec2.truncated
    assert n_fix == len(rec2.fixes["r1"]) == len(crashed.fixes["r1"])
    assert rec2.fixes["r1"].seq.tolist() == crashed.fixes["r1"].seq.tolist()
    trial = tmp_path / "rec.toml"
    trial.write_text(TRIAL)
    a = evaluate_json(trial, out, tmp_path / "a.json")
    b = evaluate_json(trial, fixed, tmp_path / "b.json")
    names = (str(out), str(fixed), out.name, fixed.name)
    a, b = without_file_names(a, names), without_file_names(b, names)
    # the input section says how the file read: cut on the crashed file, clean on its copy
    damage = ("chunks", "truncated", "errors", "error_examples")
    assert a["input"][0]["truncated"] and not b["input"][0]["truncated"]
    for inp in a["input"] + b["input"]:
        for k in damage:
            inp.pop(k, None)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k], k
    r1 = next(r for r in a["runs"] if r["rover"] == "r1")
    assert r1["fixes"]["total"] == len(crashed.fixes["r1"])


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


def test_a_restarted_recorder_keeps_the_crashed_file(tmp_path: Path) -> None:
    """Started again with the same command line (after a crash), the recorder writes the next
    free name instead of truncating the earlier recording; rotated files go on numbering."""
    from evaluator.recorder import Recorder, RecorderConfig

    out = tmp_path / "day.mcap"
    out.write_bytes(b"the crashed morning")
    rec = Recorder(RecorderConfig(trial="rec", output=out, zenoh=ZenohOptions()))
    assert rec._path() == tmp_path / "day.1.mcap"
    (tmp_path / "day.1.mcap").write_bytes(b"x")
    assert rec._path() == tmp_path / "day.2.mcap"
    assert out.read_bytes() == b"the crashed morning"
    for k in range(3):
        (tmp_path / f"day-{k:03d}.mcap").write_bytes(b"x")
    rot = Recorder(RecorderConfig(trial="rec", output=out, zenoh=ZenohOptions(), rotate_s=60.0))
    assert rot._path() == tmp_path / "day-003.mcap"


def test_a_fresh_rotated_recording_says_nothing_of_an_earlier_one(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Rotated files start at OUT-000.mcap: that the name is not OUT.mcap itself is no sign
    of an earlier recording (the warning is for a name already taken)."""
    from evaluator.recorder import Recorder, RecorderConfig

    out = tmp_path / "day.mcap"
    rot = Recorder(RecorderConfig(trial="rec", output=out, zenoh=ZenohOptions(), rotate_s=60.0))
    with caplog.at_level(logging.WARNING, logger="navtest.record"):
        assert rot._path() == tmp_path / "day-000.mcap"
        assert not caplog.messages
        (tmp_path / "day-000.mcap").write_bytes(b"x")
        assert rot._path() == tmp_path / "day-001.mcap"
    assert any("day-000.mcap exists" in m for m in caplog.messages)
