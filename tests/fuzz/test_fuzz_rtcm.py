"""Fuzz target: the RTCM3 framer (navtest.rtcm.RtcmFramer) on mutated real base-station
streams and frames built around random payloads, cut into random chunks. Nothing may escape;
it buffers at most one frame; every frame it returns passes its CRC; any chunking gives the
frames and counts of one piece."""

from __future__ import annotations

from hypothesis import strategies as st

from navtest import rtcm
from tests.fuzz.fuzzing import chunked, fuzz_tests, mutated, seed_files

SEEDS = seed_files("pyrtcm/*", "gpsd/ublox-zed-f9t-rtcm3.log")


@st.composite
def framed(draw: st.DrawFn) -> bytes:
    """Good frames of random payloads between pieces of junk (often 0xD3 bytes)."""
    out = b""
    for _ in range(draw(st.integers(0, 8))):
        out += draw(st.binary(max_size=8).map(lambda b: b.replace(b"\x00", b"\xd3")))
        out += rtcm.build_frame(draw(st.binary(max_size=200)))
    return out


_data = [st.binary(max_size=3000), framed()]
if SEEDS:
    _data.append(mutated(SEEDS))
INPUTS = st.one_of(_data).flatmap(lambda d: st.tuples(st.just(d), chunked(d, max_chunk=2000)))


def _frame(pieces: list[bytes]) -> tuple[rtcm.RtcmFramer, list[rtcm.RtcmFrame]]:
    f = rtcm.RtcmFramer("fuzz")
    frames = []
    for p in pieces:
        frames += f.feed(p)
        assert f.pending <= rtcm.MAX_FRAME + 1, f.pending
    frames += f.flush()
    assert f.pending == 0
    return f, frames


def rtcm_framer(case: tuple[bytes, list[bytes]]) -> None:
    data, pieces = case
    f, frames = _frame(pieces)
    one, ref = _frame([data])
    assert [(x.offset, x.data) for x in frames] == [(x.offset, x.data) for x in ref]
    assert f.errors == one.errors and f.messages == one.messages
    for x in frames:
        assert rtcm.crc24q(x.data) == 0
        assert len(x.data) == rtcm.HEADER_LEN + x.payload_len + rtcm.CRC_LEN
        assert data[x.offset : x.offset + len(x.data)] == x.data
    assert f.frames == len(frames) and f.bytes_total == len(data)


test_rtcm_framer, test_rtcm_framer_ci, test_rtcm_framer_long = fuzz_tests(INPUTS, rtcm_framer)
