"""navtest.recording: the write convention, the fast reader against the generic mcap reader,
damaged files (truncated, corrupt chunk, garbage payloads). No network."""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navtest import schema
from navtest.errors import NavtestError
from navtest.recording import (
    LOCATION_FIX_SCHEMA_NAME,
    RecordingWriter,
    iter_messages,
    read_fixes,
    read_recording,
)

T0 = 1_780_272_000_000_000_000


def make_fix(rover: str, i: int, **kw: object) -> schema.Fix:
    args: dict[str, object] = dict(
        rover=rover, seq=i, t_gnss_ns=T0 + i * 100_000_000, t_pub_ns=T0 + i * 100_000_000 + 7,
        lat_deg=41.76 + i * 1e-7, lon_deg=123.42 - i * 1e-7, h_m=40.0 + 0.001 * i, quality=4,
        sats=12 if i % 3 else None, hdop=0.7, h_acc_m=0.012 if i % 2 else None,
        speed_mps=1.25, course_deg=(i * 7.0) % 360.0, corr_age_s=1.0, base="base1",
    )  # fmt: skip
    args.update(kw)
    return schema.Fix(**args)  # type: ignore[arg-type]


def write(
    path: Path, fixes: list[schema.Fix], *, chunk: int = 16 * 1024, comp: str = "zstd"
) -> None:
    w = RecordingWriter(path, compression=comp, chunk_size=chunk)
    for f in fixes:
        p = f.encode()
        w.write(f"navtest/t/rover/{f.rover}/fix", p, msg_type="fix", log_time_ns=f.t_pub_ns + 1,
                publish_time_ns=f.t_pub_ns, sequence=f.seq)  # fmt: skip
        w.write_location_fix("t", msgpack.unpackb(p), f.t_pub_ns + 1)
    w.close()


def generic_fixes(path: Path) -> dict[str, list[dict[str, object]]]:
    """Fixes as the mcap package's own reader sees them (ground truth)."""
    from mcap.reader import make_reader

    out: dict[str, list[dict[str, object]]] = {}
    with path.open("rb") as f:
        for sch, _ch, m in make_reader(f).iter_messages():
            if sch is not None and sch.name == "navtest.fix":
                d = msgpack.unpackb(m.data)
                out.setdefault(d["rover"], []).append(d)
    return out


@pytest.mark.parametrize("comp", ["zstd", "lz4", "none"])
def test_roundtrip_matches_generic_reader(tmp_path: Path, comp: str) -> None:
    fixes = [make_fix(f"r{i % 3}", i // 3) for i in range(3000)]
    p = tmp_path / "a.mcap"
    write(p, fixes, comp=comp)
    truth = generic_fixes(p)
    rec = read_recording(p)
    assert not rec.errors and not rec.truncated
    assert set(rec.fixes) == set(truth) == {"r0", "r1", "r2"}
    for rover, ds in truth.items():
        fx = rec.fixes[rover]
        order = np.argsort(fx.t_ns, kind="stable")
        fx = fx.take(order)
        assert fx.t_ns.tolist() == [d["t_gnss_ns"] for d in ds]
        assert fx.lat_deg.tolist() == [d["lat_deg"] for d in ds]
        assert fx.h_m.tolist() == [d["h_m"] for d in ds]
        assert fx.sats.tolist() == [-1 if d["sats"] is None else d["sats"] for d in ds]
        h_acc = [np.nan if d["h_acc_m"] is None else d["h_acc_m"] for d in ds]
        assert np.array_equal(fx.h_acc_m, np.array(h_acc), equal_nan=True)
        assert fx.course_deg.tolist() == [d["course_deg"] for d in ds]
        assert rec.fix_t_pub_ns[rover][order].tolist() == [d["t_pub_ns"] for d in ds]


def test_convention_schemas_and_location_fix(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    p = tmp_path / "c.mcap"
    write(p, [make_fix("r1", i) for i in range(10)])
    with p.open("rb") as f:
        r = make_reader(f)
        header = r.get_header()
        summary = r.get_summary()
        assert header.profile == "" and header.library == "navtest"
        assert summary is not None
        chans = {c.topic: c for c in summary.channels.values()}
        fix_ch = chans["navtest/t/rover/r1/fix"]
        sch = summary.schemas[fix_ch.schema_id]
        assert fix_ch.message_encoding == "msgpack"
        assert sch.name == "navtest.fix" and sch.encoding == "jsonschema"
        assert json.loads(sch.data) == schema.json_schema(schema.Fix)
        loc = chans["foxglove/t/r1"]
        assert summary.schemas[loc.schema_id].name == LOCATION_FIX_SCHEMA_NAME
        assert loc.message_encoding == "json"
        msgs = [m for _s, c, m in r.iter_messages() if c.topic == "foxglove/t/r1"]
    lf = json.loads(msgs[1].data)
    assert lf["latitude"] == pytest.approx(41.76 + 1e-7) and lf["frame_id"] == "r1"
    assert lf["position_covariance_type"] == 2 and len(lf["position_covariance"]) == 9
    assert lf["timestamp"] == {"sec": (T0 + 100_000_000) // 10**9, "nsec": 100_000_000}
    m0 = next(
        m for _s, c, m in make_reader(p.open("rb")).iter_messages() if c.topic.endswith("/fix")
    )
    assert m0.publish_time == T0 + 7 and m0.log_time == T0 + 8 and m0.sequence == 0


def test_truncated_file_yields_every_complete_chunk(tmp_path: Path) -> None:
    """As after kill -9: the file is cut anywhere; every complete chunk is read, as the mcap
    package's NonSeekingReader reads it, and nothing raises."""
    from mcap.stream_reader import StreamReader

    p = tmp_path / "full.mcap"
    write(p, [make_fix("r1", i) for i in range(5000)], chunk=8 * 1024)
    data = p.read_bytes()
    # cut inside the summary section (after DataEnd): every message is there
    q = tmp_path / "cut-summary.mcap"
    q.write_bytes(data[:-40])
    assert len(read_recording(q).fixes["r1"]) == 5000
    for cut in (len(data) // 3, len(data) // 2 + 17):
        q = tmp_path / f"cut{cut}.mcap"
        q.write_bytes(data[:cut])
        rec = read_recording(q)
        assert rec.truncated and rec.errors["truncated"] == 1
        n_lib = 0
        with q.open("rb") as f:
            try:
                for rec_ in StreamReader(f, emit_chunks=True).records:
                    if type(rec_).__name__ == "Chunk":
                        n_lib += 1
            except Exception:
                pass  # the library raises at the cut; what it read before counts
        assert rec.chunks == n_lib > 0
        fx = rec.fixes["r1"].sorted_by_time()
        assert len(fx) > 0 and fx.seq.tolist() == list(range(len(fx)))
    assert len(read_fixes(p)["r1"]) == 5000


def test_corrupt_chunk_and_garbage_payloads_are_counted(tmp_path: Path) -> None:
    p = tmp_path / "bad.mcap"
    w = RecordingWriter(p, chunk_size=4 * 1024)
    good = [make_fix("r1", i) for i in range(400)]
    for i, f in enumerate(good):
        w.write("navtest/t/rover/r1/fix", f.encode(), msg_type="fix", log_time_ns=i)
        if i == 100:
            w.write("navtest/t/rover/r1/fix", b"\xc1\xc1not msgpack", msg_type="fix", log_time_ns=i)
            bad = make_fix("r1", 10_000).to_dict()
            bad["lat_deg"] = 123.0  # out of range
            w.write("navtest/t/rover/r1/fix", msgpack.packb(bad), msg_type="fix", log_time_ns=i)
            odd = make_fix("r1", 10_001).to_dict()
            odd["future_field"] = [1, 2]  # unknown extra key: fine, by the general path
            w.write("navtest/t/rover/r1/fix", msgpack.packb(odd), msg_type="fix", log_time_ns=i)
    w.close()
    rec = read_recording(p)
    assert rec.errors["fix_not_msgpack"] == 1 and rec.errors["fix_bad_field"] == 1
    assert len(rec.fixes["r1"]) == 401
    # flip bytes inside a chunk in the middle: that chunk is skipped (CRC), the rest read
    data = bytearray(p.read_bytes())
    pos, chunks = 8, []
    while pos + 9 <= len(data):
        op = data[pos]
        ln = int.from_bytes(data[pos + 1 : pos + 9], "little")
        if op == 0x06:
            chunks.append((pos, ln))
        pos += 9 + ln
    c_pos, c_len = chunks[len(chunks) // 2]
    mid = c_pos + 9 + c_len // 2
    data[mid : mid + 8] = bytes(b ^ 0x5A for b in data[mid : mid + 8])
    q = tmp_path / "flipped.mcap"
    q.write_bytes(bytes(data))
    rec2 = read_recording(q)
    assert rec2.errors["bad_crc"] + rec2.errors["bad_chunk"] + rec2.errors["truncated"] >= 1
    assert 0 < len(rec2.fixes["r1"]) < 401


def test_not_mcap_is_a_clear_error(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"$GPGGA,not an mcap file\r\n")
    with pytest.raises(NavtestError, match="not an MCAP file"):
        read_recording(p)
    with pytest.raises(NavtestError, match="cannot read"):
        read_recording(tmp_path / "missing.mcap")


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 2**40),
            st.floats(-90, 90),
            st.one_of(st.none(), st.integers(0, 200)),
            st.one_of(st.none(), st.floats(0, 1e3), st.integers(0, 5)),
            st.integers(0, 9),
        ),
        min_size=1,
        max_size=60,
    )
)
def test_fast_path_equals_schema_validation(
    rows: list[tuple[int, float, int | None, float | int | None, int]],
) -> None:
    """Any mix of value encodings (ints of every width, nil, ints in float fields) decodes
    exactly as schema.decode does."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "h.mcap"
        w = RecordingWriter(p)
        expect = []
        for i, (seq, lat, sats, hdop, q) in enumerate(rows):
            f = make_fix("rx", i, seq=seq, lat_deg=lat, sats=sats, hdop=hdop, quality=q)
            payload = f.encode()
            w.write("navtest/t/rover/rx/fix", payload, msg_type="fix", log_time_ns=i)
            expect.append(schema.decode(payload, schema.Fix))
        w.close()
        rec = read_recording(p)
    fx = rec.fixes["rx"]
    order = np.argsort(fx.t_ns, kind="stable")
    fx = fx.take(order)
    assert fx.seq.tolist() == [e.seq for e in expect]
    assert fx.lat_deg.tolist() == [e.lat_deg for e in expect]
    assert fx.sats.tolist() == [-1 if e.sats is None else e.sats for e in expect]
    assert np.array_equal(
        fx.hdop, np.array([np.nan if e.hdop is None else e.hdop for e in expect]), equal_nan=True
    )
    assert fx.quality.tolist() == [e.quality for e in expect]


def test_iter_messages_keeps_payload_bytes(tmp_path: Path) -> None:
    p = tmp_path / "i.mcap"
    fixes = [make_fix("r1", i) for i in range(50)]
    write(p, fixes)
    got = [m.data for m in iter_messages(p) if m.schema_name == "navtest.fix"]
    assert got == [f.encode() for f in fixes]


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, file offset, length) of the top-level records of an MCAP file."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        op = data[pos]
        ln = int.from_bytes(data[pos + 1 : pos + 9], "little")
        out.append((op, pos, ln))
        pos += 9 + ln
    return out


def test_chunk_declaring_a_huge_size_is_refused_and_counted(tmp_path: Path) -> None:
    """64 KB of zstd that inflates to 2 GB: the chunk's declared size is over the cap, so it
    is skipped (counted, with its byte offset) without inflating; the other chunks are read."""
    import struct
    import tracemalloc

    import zstandard

    from navtest.recording import MAX_CHUNK_BYTES

    p = tmp_path / "a.mcap"
    write(p, [make_fix("r1", i) for i in range(600)], chunk=8 * 1024)
    data = p.read_bytes()
    chunks = [(pos, ln) for op, pos, ln in _records(data) if op == 0x06]
    pos, ln = chunks[1]
    usize = 2 << 30
    bomb = zstandard.ZstdCompressor(level=19).compress(b"\0" * (64 << 20))
    body = struct.pack("<QQQI", 0, 0, usize, 0) + struct.pack("<I", 4) + b"zstd"
    body += struct.pack("<Q", len(bomb)) + bomb
    rec_bytes = bytes([0x06]) + struct.pack("<Q", len(body)) + body
    q = tmp_path / "bomb.mcap"
    q.write_bytes(data[:pos] + rec_bytes + data[pos + 9 + ln :])
    assert usize > MAX_CHUNK_BYTES
    tracemalloc.start()
    rec = read_recording(q)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert rec.errors["chunk_too_large"] == 1
    assert any(f"@byte {pos}" in e and "chunk declares" in e for e in rec.error_examples)
    assert peak < 64 << 20
    assert 0 < len(rec.fixes["r1"]) < 600  # the other chunks are read
    # a modest declared size, but a frame that says (and holds) 64 MB: stopped at the
    # declared size, counted as a bad chunk
    body = struct.pack("<QQQI", 0, 0, 1000, 0) + struct.pack("<I", 4) + b"zstd"
    body += struct.pack("<Q", len(bomb)) + bomb
    rec_bytes = bytes([0x06]) + struct.pack("<Q", len(body)) + body
    q.write_bytes(data[:pos] + rec_bytes + data[pos + 9 + ln :])
    tracemalloc.start()
    rec = read_recording(q)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert rec.errors["bad_chunk"] == 1 and peak < 16 << 20
    assert 0 < len(rec.fixes["r1"]) < 600


@pytest.mark.parametrize("op", [0x03, 0x04, 0x05])
def test_short_schema_channel_and_message_records_are_counted(tmp_path: Path, op: int) -> None:
    """Short schema, channel or message records (a fuzz finding: struct.error, a BufferError)
    are counted as bad_record with their byte offset; the rest of the file is read."""
    import struct

    p = tmp_path / "a.mcap"
    write(p, [make_fix("r1", i) for i in range(300)], chunk=8 * 1024, comp="none")
    data = p.read_bytes()
    # a short record of each length 0..5 placed before the first chunk
    first_chunk = next(pos for o, pos, _ln in _records(data) if o == 0x06)
    junk = b"".join(bytes([op]) + struct.pack("<Q", n) + b"\x07" * n for n in range(6))
    q = tmp_path / "short.mcap"
    q.write_bytes(data[:first_chunk] + junk + data[first_chunk:])
    rec = read_recording(q)
    n_bad = 6 if op != 0x05 else 0  # loose short messages: counted below
    assert rec.errors["bad_record"] >= n_bad
    assert len(rec.fixes["r1"]) == 300
    if op != 0x05:
        assert any(f"@byte {first_chunk}" in e for e in rec.error_examples)
    else:
        assert rec.errors["bad_record"] == 6


def test_recover_keeps_every_readable_chunk_and_says_what_it_dropped(tmp_path: Path) -> None:
    """A file cut short with a corrupt chunk inside: the copy holds every message of the
    readable chunks (payloads unchanged), is valid and indexed, and the result counts the
    corrupt chunk and the cut."""
    import subprocess
    import sys

    from mcap.reader import make_reader

    from navtest.recording.recover import recover

    p = tmp_path / "a.mcap"
    write(p, [make_fix("r1", i) for i in range(800)], chunk=4 * 1024)
    data = bytearray(p.read_bytes())
    chunks = [(pos, ln) for op, pos, ln in _records(bytes(data)) if op == 0x06]
    c_pos, c_len = chunks[3]
    mid = c_pos + 9 + c_len - 20
    data[mid : mid + 4] = bytes(b ^ 0xFF for b in data[mid : mid + 4])
    q = tmp_path / "crashed.mcap"
    q.write_bytes(bytes(data[: chunks[-2][0] + 100]))
    before = read_recording(q)
    res = recover(q)
    assert res.output == tmp_path / "crashed.recovered.mcap"
    assert res.messages == before.messages and res.dropped["truncated"] == 1
    assert res.dropped["bad_crc"] + res.dropped["bad_chunk"] == 1 and res.tail_bytes > 0
    after = read_recording(res.output)
    assert not after.errors
    assert after.fixes["r1"].seq.tolist() == before.fixes["r1"].seq.tolist()
    with res.output.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == res.messages and summary.chunk_indexes
    assert [m.data for m in iter_messages(res.output)] == [m.data for m in iter_messages(q)]
    # the CLI: one line, exit 2 on a user's mistake
    cli = [sys.executable, "-m", "navtest_cli.main", "recover"]
    r = subprocess.run([*cli, str(tmp_path / "none.mcap")], capture_output=True, text=True)
    assert r.returncode == 2 and "cannot read recording" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([*cli, str(q), "-o", str(q)], capture_output=True, text=True)
    assert r.returncode == 2 and "another file" in r.stderr
