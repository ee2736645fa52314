"""The rover's MCAP journal: the shared convention, flushed often enough that kill -9 (a
power cut) loses at most a couple of seconds, per-hour rotation; and `navtest rover --file`
replaying a receiver log at its recorded pace."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import msgpack
from mcap.reader import NonSeekingReader, make_reader
from test_base import Collector, Procs, open_zenoh, procs, zargs

from navtest import schema
from navtest.journal import Journal

__all__ = ["procs"]

PORT = 17460


def _read_complete_chunks(path: Path) -> list[bytes]:
    out: list[bytes] = []
    with open(path, "rb") as f:
        try:
            for _s, c, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                if c.topic.endswith("/fix"):  # (the rover journals its statuses too)
                    out.append(m.data)
        except Exception:  # a file cut short raises after its last complete chunk
            pass
    return out


def test_kill_9_loses_at_most_seconds(procs: Procs, tmp_path: Path) -> None:
    z = open_zenoh(listen=f"tcp/127.0.0.1:{PORT}")
    jdir = tmp_path / "journal"
    try:
        col = Collector(z, "navtest/demo/rover/r2/fix")
        p = procs.start(
            "rover", "rover", "--sim", "--id", "r2", "--sim-rate", "10", "--journal", str(jdir),
            *zargs(PORT),
        )  # fmt: skip
        col.wait(lambda c: len(c.items) >= 50, 30, "50 fixes")
        time.sleep(1.0)
        p.send_signal(signal.SIGKILL)
        p.wait(5)
        published = [pl for _k, pl, _t in col.items]
    finally:
        z.close()
    files = list((jdir / "demo" / "r2").glob("*.mcap"))
    assert len(files) == 1
    got = _read_complete_chunks(files[0])
    # everything journaled was published, in order; at most ~2 s (20 fixes at 10 Hz) lost
    assert got == published[: len(got)]
    assert len(got) >= len(published) - 25, (len(got), len(published))


def test_journal_convention_and_hourly_rotation(tmp_path: Path) -> None:
    j = Journal(tmp_path, "tr", "rx", rotate="hour", flush_interval_s=0.0)
    hour_ns = 3_600_000_000_000
    t0 = 1_797_000_000 * 10**9 // hour_ns * hour_ns + hour_ns - 2 * 10**9  # 2 s before the hour
    payloads = []
    for k in range(4):
        t = t0 + k * 10**9
        fix = schema.Fix(rover="rx", seq=k, t_gnss_ns=t, t_pub_ns=t, lat_deg=1.0, lon_deg=2.0)
        pl = fix.encode()
        payloads.append(pl)
        j.write(
            "navtest/tr/rover/rx/fix", schema.Fix, pl, log_time_ns=t, publish_time_ns=t, sequence=k
        )
    j.close()
    assert len(j.files) == 2 and all(f.parent == tmp_path / "tr" / "rx" for f in j.files)
    got = []
    for f in j.files:
        with open(f, "rb") as fh:
            r = make_reader(fh)
            assert r.get_header().profile == "" and r.get_header().library == "navtest"
            for sc, ch, m in r.iter_messages():
                assert sc is not None and sc.name == "navtest.fix" and sc.encoding == "jsonschema"
                assert json.loads(sc.data) == schema.json_schema(schema.Fix)
                assert ch.topic == "navtest/tr/rover/rx/fix" and ch.message_encoding == "msgpack"
                assert m.log_time == m.publish_time == msgpack.unpackb(m.data)["t_pub_ns"]
                got.append((m.sequence, m.data))
    assert got == list(enumerate(payloads))


def test_rover_file_replay_at_recorded_pace(data_dir: Path, procs: Procs) -> None:
    # gpsd/nmea-rtk.log: 122 epochs at 10 Hz = 12.1 s recorded; at --rate 4 about 3 s
    z = open_zenoh(listen=f"tcp/127.0.0.1:{PORT + 1}")
    try:
        col = Collector(z, "navtest/tf/rover/rf/fix")
        t0 = time.monotonic()
        p = procs.start(
            "rover", "rover", "--id", "rf", "--trial", "tf", "--no-journal", "--rate", "4",
            "--file", str(data_dir / "gpsd" / "nmea-rtk.log"), "--exit-at-eof", *zargs(PORT + 1),
        )  # fmt: skip
        assert p.wait(40) == 0, procs.log("rover")
        col.wait(lambda c: len(c.items) == 122, 3, "122 fixes")
        ts = [t for _k, _pl, t in col.items]
        span_s = (ts[-1] - ts[0]) / 1e9
        assert 2.3 < span_s < 12.0, span_s  # paced, not dumped at once
        assert time.monotonic() - t0 < 30
    finally:
        z.close()


def test_several_simulated_rovers_in_one_process(procs: Procs, tmp_path: Path) -> None:
    """`--also`: three simulated rovers in one process, each with its own key, sequence,
    journal and status; SIGTERM stops them all with exit 0."""
    z = open_zenoh(listen=f"tcp/127.0.0.1:{PORT + 2}")
    jdir = tmp_path / "journal"
    try:
        col = Collector(z, "navtest/demo/rover/**")
        p = procs.start(
            "rovers", "rover", "--sim", "--id", "r1", "--also", "r3", "--also", "r5",
            "--sim-rate", "10", "--journal", str(jdir), *zargs(PORT + 2),
        )  # fmt: skip
        col.wait(
            lambda c: all(len(c.decoded(f"/{r}/fix")) >= 20 for r in ("r1", "r3", "r5")),
            30,
            "20 fixes from each rover",
        )
        col.wait(lambda c: all(c.decoded(f"/{r}/status") for r in ("r1", "r3", "r5")), 5, "st")
        assert procs.stop(p) == 0
    finally:
        z.close()
    for r in ("r1", "r3", "r5"):
        fx = col.decoded(f"/rover/{r}/fix")
        assert {f["rover"] for f in fx} == {r}
        assert [f["seq"] for f in fx] == list(range(fx[0]["seq"], fx[0]["seq"] + len(fx)))
        assert len(list((jdir / "demo" / r).glob("*.mcap"))) == 1
    pos = {r: (col.decoded(f"/rover/{r}/fix")[-1]["lat_deg"]) for r in ("r1", "r3", "r5")}
    assert len(set(pos.values())) == 3  # three different robots
