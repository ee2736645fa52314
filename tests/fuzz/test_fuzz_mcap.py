"""Fuzz target: the MCAP reader used by re-evaluation (`navtest.recording.read_recording`,
`iter_messages`, and a restarted recorder's `last_log_time_ns` + `since_log_ns` read) on
truncated, bit-flipped and chunk-corrupted recordings.

Seeds are real recordings in the recorder's convention (zstd, lz4 and uncompressed chunks,
fixes, controls, a final report, LocationFix channels, a fix_batch). Each input mutates one
seed: cut anywhere, bits flipped, a chunk's bytes overwritten, a record's length or a chunk's
declared size rewritten, bytes inserted. The reader may only count what it cannot read or
raise NavtestError (a file that is not MCAP at all); any other exception is a finding.
The three tiers (default run, CI, `make fuzz`) come from `fuzz_tests`."""

from __future__ import annotations

import atexit
import shutil
import struct
import tempfile
from collections.abc import Callable
from pathlib import Path

import msgpack
from hypothesis import strategies as st

from navtest import schema
from navtest.errors import NavtestError
from navtest.recording import RecordingWriter, iter_messages, last_log_time_ns, read_recording
from tests.fuzz.fuzzing import fuzz_tests

T0 = 1_780_272_000_000_000_000


def _seed(comp: str, chunk: int, n: int) -> bytes:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "seed.mcap"
        w = RecordingWriter(p, compression=comp, chunk_size=chunk)
        for i in range(n):
            f = schema.Fix(rover=f"r{i % 2}", seq=i, t_gnss_ns=T0 + i * 10**8, t_pub_ns=T0 + i,
                           lat_deg=41.76 + i * 1e-7, lon_deg=123.42, h_m=40.0, quality=4,
                           sats=12 if i % 3 else None, hdop=0.7)  # fmt: skip
            w.write(f"navtest/t/rover/{f.rover}/fix", f.encode(), msg_type="fix",
                    log_time_ns=T0 + i, publish_time_ns=T0 + i, sequence=i)  # fmt: skip
            w.write_location_fix("t", f.to_dict(), T0 + i)
            if i % 10 == 0:
                c = schema.Control(rover=f.rover, action="start", t_pub_ns=T0 + i)
                w.write(f"navtest/t/control/{f.rover}", c.encode(), msg_type="control",
                        log_time_ns=T0 + i)  # fmt: skip
        fb = schema.FixBatch(rover="r0", t_pub_ns=T0, fixes=[f.to_dict()])
        w.write("navtest/t/rover/r0/fix_batch", fb.encode(), msg_type="fix_batch", log_time_ns=T0)
        fr = schema.FinalReport(rover="r0", run=1, t_pub_ns=T0, report={"fixes": {"total": n}})
        w.write("navtest/t/eval/r0/final/1", fr.encode(), msg_type="final", log_time_ns=T0)
        w.write("navtest/t/junk", msgpack.packb([1, 2]), msg_type=None, log_time_ns=T0)
        w.close()
        return p.read_bytes()


SEEDS = [_seed("zstd", 4096, 40), _seed("lz4", 2048, 24), _seed("none", 3000, 16)]


def _chunks(data: bytes) -> list[tuple[int, int]]:
    pos, out = 8, []
    while pos + 9 <= len(data):
        ln = int.from_bytes(data[pos + 1 : pos + 9], "little")
        if data[pos] == 0x06:
            out.append((pos, ln))
        pos += 9 + ln
    return out


def _records(data: bytes) -> list[int]:
    pos, out = 8, []
    while pos + 9 <= len(data):
        out.append(pos)
        pos += 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
    return out


CHUNKS = [_chunks(s) for s in SEEDS]
RECORDS = [_records(s) for s in SEEDS]


@st.composite
def mutated(draw: Callable[..., object]) -> bytes:
    k = draw(st.integers(0, len(SEEDS) - 1))
    data = bytearray(SEEDS[k])
    kind = draw(st.sampled_from(["cut", "flip", "chunk", "length", "usize", "insert", "mix"]))
    kinds = [kind] if kind != "mix" else ["cut", "flip", "chunk", "length"]
    for kd in kinds:
        n = len(data)
        if kd == "cut" and n:
            data = data[: draw(st.integers(0, n))]  # type: ignore[misc]
        elif kd == "flip" and n:
            for _ in range(draw(st.integers(1, 8))):  # type: ignore[call-overload]
                i = draw(st.integers(0, n - 1))
                data[i] ^= 1 << draw(st.integers(0, 7))  # type: ignore[operator]
        elif kd == "chunk":
            pos, ln = CHUNKS[k][draw(st.integers(0, len(CHUNKS[k]) - 1))]  # type: ignore[misc]
            a = draw(st.integers(pos, pos + 9 + ln))
            junk = draw(st.binary(min_size=1, max_size=64))
            data[a : a + len(junk)] = junk  # type: ignore[index]
        elif kd == "length":
            pos = RECORDS[k][draw(st.integers(0, len(RECORDS[k]) - 1))]  # type: ignore[index]
            v = draw(st.sampled_from([0, 1, 5, 21, 22, 2**31, 2**63, 2**64 - 1]))
            if pos + 9 <= len(data):
                data[pos + 1 : pos + 9] = struct.pack("<Q", v)  # type: ignore[arg-type]
        elif kd == "usize":
            pos, _ln = CHUNKS[k][draw(st.integers(0, len(CHUNKS[k]) - 1))]  # type: ignore[misc]
            v = draw(st.sampled_from([0, 1, 2**31, 2**40, 2**64 - 1]))
            if pos + 9 + 24 <= len(data):
                data[pos + 9 + 16 : pos + 9 + 24] = struct.pack("<Q", v)  # type: ignore[arg-type]
        elif kd == "insert":
            a = draw(st.integers(0, n))
            data[a:a] = draw(st.binary(min_size=1, max_size=32))  # type: ignore[index]
    return bytes(data)


_DIR = Path(tempfile.mkdtemp(prefix="navtest-fuzz-mcap-"))
atexit.register(shutil.rmtree, _DIR, True)


def mcap_reader(data: bytes) -> None:
    """Read one mutated recording: it holds at most the seed's messages, and only
    NavtestError (a file that is not MCAP at all) may escape."""
    path = _DIR / "f.mcap"
    path.write_bytes(data)
    try:
        rec = read_recording(path)
        assert sum(len(v) for v in rec.fixes.values()) <= 200
        if len(data) % 4 == 0:  # the message iterator (replay, journal) shares the walk
            for _m in iter_messages(path):
                pass
        elif len(data) % 4 == 1:  # a restarted recorder's read: older chunks passed over
            t = last_log_time_ns(path)
            if t is not None:
                part = read_recording(path, since_log_ns=t)
                assert sum(len(v) for v in part.fixes.values()) <= 200
    except NavtestError:
        pass  # the documented error: not an MCAP file


test_fuzz_mcap_reader, test_fuzz_mcap_reader_ci, test_fuzz_mcap_reader_long = fuzz_tests(
    mutated(), mcap_reader
)


def test_seeds_read_cleanly() -> None:
    with tempfile.TemporaryDirectory() as d:
        for k, s in enumerate(SEEDS):
            p = Path(d) / f"{k}.mcap"
            p.write_bytes(s)
            rec = read_recording(p)
            assert not rec.errors and rec.controls and rec.finals
