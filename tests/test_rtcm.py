"""RTCM3 framing (navtest.rtcm) on real captures, checked against pyrtcm, and on corrupted and
randomly chunked streams."""

from __future__ import annotations

import io
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyrtcm import RTCMReader

from navtest.rtcm import (
    MAX_PAYLOAD,
    RtcmFramer,
    build_frame,
    crc24q,
    frame_payload,
    iter_frames,
    message_type,
)
from tests.conftest import needs_captures


def _pyrtcm(data: bytes) -> tuple[list[bytes], list[str]]:
    """Frames and errors as pyrtcm's own reader sees them (independent reference)."""
    errors: list[str] = []
    raws = []
    rdr = RTCMReader(io.BytesIO(data), quitonerror=1, errorhandler=lambda e: errors.append(str(e)))
    for raw, _parsed in rdr:
        if raw is not None:
            raws.append(raw)
    return raws, errors


def test_crc24q_known_values() -> None:
    assert crc24q(b"") == 0
    # CRC-24Q check value for "123456789" (poly 0x864CFB, init 0, no reflection)
    assert crc24q(b"123456789") == 0xCDE703
    f = build_frame(b"\x3e\xd0" + bytes(17))
    assert f[0] == 0xD3 and ((f[1] & 3) << 8 | f[2]) == 19
    assert crc24q(f) == 0  # a whole good frame checks to zero


def test_build_frame_round_trip_and_pyrtcm_accepts(data_dir: Path) -> None:
    frames, _ = iter_frames((data_dir / "pyrtcm/pygpsdata-RTCM3.log").read_bytes())
    for f in frames:
        payload = frame_payload(f)
        assert build_frame(payload) == f.data  # header + CRC rebuilt byte-exact
        assert message_type(payload) == f.msg_type
    built = b"".join(build_frame(frame_payload(f)) for f in frames)
    raws, errors = _pyrtcm(built)
    assert raws == [f.data for f in frames] and errors == []
    with pytest.raises(ValueError, match="1023"):
        build_frame(bytes(MAX_PAYLOAD + 1))


@pytest.mark.parametrize(
    ("name", "frames", "types", "errors"),
    [
        # u-blox ZED-F9T base: RTCM3 interleaved with UBX; 3 false 0xD3 inside UBX payloads
        # fail CRC (pyrtcm reports the same 3), and the capture ends inside a frame.
        (
            "gpsd/ublox-zed-f9t-rtcm3.log",
            182,
            dict.fromkeys((1005, 1077, 1087, 1097, 1127, 1230, 4072), 26),
            {"bad_crc": 3, "truncated": 1, "bad_length": 2},
        ),
        ("pyrtcm/pygpsdata-RTCM3.log", 11, None, {}),
        ("pyrtcm/pygpsdata-MIXED-RTCM3BADCRC.log", 6, None, {"bad_crc": 1}),
        ("pyrtcm/pygpsdata-1230.bin", 5, {1230: 5}, {}),
        ("pyrtcm/pygpsdata-NTRIP-4076.log", 11, {4076: 11}, {}),
    ],
)
def test_real_captures_match_pyrtcm(
    data_dir: Path, name: str, frames: int, types: dict[int, int] | None, errors: dict[str, int]
) -> None:
    data = (data_dir / name).read_bytes()
    got, framer = iter_frames(data, name)
    assert len(got) == frames
    counted = {k: v for k, v in framer.errors.items() if k != "garbage_bytes"}
    assert counted == errors
    if types is not None:
        assert dict(Counter(f.msg_type for f in got)) == types
    for f in got:  # byte-exact, at the offset given
        assert data[f.offset : f.offset + len(f.data)] == f.data
        assert crc24q(f.data) == 0
    raws, perr = _pyrtcm(data)
    if name.endswith("NTRIP-4076.log"):
        return  # pyrtcm does not decode 4076 here; the CRCs are checked above
    assert [f.data for f in got] == raws
    assert sum("CRC" in e for e in perr) == errors.get("bad_crc", 0)


def _stream(data_dir: Path) -> bytes:
    return (data_dir / "gpsd/ublox-zed-f9t-rtcm3.log").read_bytes()


@needs_captures
@settings(max_examples=15, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=33096), max_size=40))
def test_any_chunking_gives_the_same_frames(cuts: list[int]) -> None:
    from tests.conftest import DATA

    data = (DATA / "gpsd/ublox-zed-f9t-rtcm3.log").read_bytes()
    ref, ref_framer = iter_frames(data)
    framer = RtcmFramer()
    got = []
    prev = 0
    for c in [*sorted(cuts), len(data)]:
        got += framer.feed(data[prev:c])
        prev = max(prev, c)
    got += framer.flush()
    assert got == ref
    assert framer.errors == ref_framer.errors


def test_garbage_and_corruption_resynchronise(data_dir: Path) -> None:
    data = (data_dir / "pyrtcm/pygpsdata-1230.bin").read_bytes()
    good, _ = iter_frames(data)
    frames = [f.data for f in good]
    junk = b"hello \x00\xff\x10 garbage"
    corrupt = bytearray(frames[2])
    corrupt[5] ^= 0x40
    stream = frames[0] + junk + frames[1] + bytes(corrupt) + frames[3] + b"\xd3\xff" + frames[4]
    got, framer = iter_frames(stream, "test")
    assert [f.data for f in got] == [frames[i] for i in (0, 1, 3, 4)]
    assert framer.errors["bad_crc"] == 1
    assert framer.errors["bad_length"] == 1  # 0xD3 0xFF: reserved bits set
    assert framer.errors["garbage_bytes"] == len(junk) + 2
    assert framer.last_error is not None and "byte" in framer.last_error


def test_truncated_tail_is_counted() -> None:
    frame = build_frame(b"\x4c\xe0" + bytes(10))
    framer = RtcmFramer("tail")
    assert len(framer.feed(frame + frame[:7])) == 1
    assert framer.pending == 7
    framer.flush()
    assert framer.errors["truncated"] == 1
    assert "tail@byte" in (framer.last_error or "")
