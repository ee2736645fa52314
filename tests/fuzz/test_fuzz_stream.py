"""Fuzz target: the rover's streaming NMEA/UBX/RTCM3 decoder on mutated real captures and
shaped text, cut into random chunks. Nothing may escape; what it buffers stays bounded after
every chunk; any chunking gives the fixes and counts of one piece."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from navtest.logio import StreamDecoder, ubx
from navtest.logio.nmea import MAX_LINE
from navtest.logio.stream import MAX_EPOCH_RECORDS
from tests.fuzz.fuzzing import chunked, fuzz_tests, mutated, seed_files
from tests.fuzz.inputs import nmea_text

SEEDS = seed_files("gpsd/*", "pynmeagps/*", "pyubx2/*", "pyrtcm/*")
#: the most a decoder may hold between feeds: a text line, or a UBX frame and 2 bytes after
MAX_HELD = max(MAX_LINE, 8 + ubx.MAX_PAYLOAD + 2)

_data = [st.binary(max_size=3000), nmea_text()]
if SEEDS:
    _data.append(mutated(SEEDS))
INPUTS = st.one_of(_data).flatmap(lambda d: st.tuples(st.just(d), chunked(d, max_chunk=2000)))


def _decode(pieces: list[bytes]) -> tuple[StreamDecoder, list[np.ndarray]]:
    dec = StreamDecoder("fuzz", max_pending=None, date_fallback="epoch")
    parts = []
    for p in pieces:
        parts.append(dec.feed_array(p))
        assert dec.buffered_bytes <= MAX_HELD, dec.buffered_bytes
        assert dec.open_records <= MAX_EPOCH_RECORDS
    parts.append(dec.flush_array())
    assert dec.buffered_bytes == 0
    cols = [np.concatenate([getattr(p, c) for p in parts]) for c in ("t_ns", "lat_deg", "lon_deg")]
    return dec, cols


def stream_decoder(case: tuple[bytes, list[bytes]]) -> None:
    data, pieces = case
    dec, cols = _decode(pieces)
    one, ref = _decode([data])
    assert dec.bytes_total == len(data)
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(cols, ref, strict=True))
    assert dec.errors == one.errors and dec.messages == one.messages
    assert dec.epochs == one.epochs == cols[0].shape[0]


test_stream_decoder, test_stream_decoder_ci, test_stream_decoder_long = fuzz_tests(
    INPUTS, stream_decoder
)
