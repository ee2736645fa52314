"""The live decoding fast paths give exactly what the careful / vectorised paths give.

- `assemble_rows` (plain Python, a live epoch's few records) == `assemble` (numpy), for random
  records: kinds, missing values, midnight, dates, NAV-PVT exact times, carried state;
- `fast_sentence` (one regex per GGA/RMC/GST) == `parse_sentence` whenever it takes a
  sentence, on every line of the real captures and on corrupted variants of them; it leaves
  every sentence the careful path rejects to the careful path;
- a stream fed one line at a time == the batch reader, on real captures;
- the simulator's plain-Python ENU -> geodetic == the pyproj pipeline of navtest.frame.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navtest.fixes import FixArray
from navtest.frame import LocalFrame, Origin
from navtest.logio import StreamDecoder, parse_log_bytes
from navtest.logio.nmea import SentenceError, fast_sentence, parse_sentence
from navtest.logio.records import (
    K_GGA,
    K_GST,
    K_PVT,
    K_RMC,
    K_VTG,
    NO_TIME,
    NS_PER_DAY,
    DayState,
    Record,
    assemble,
    assemble_rows,
    fixes_of_rows,
    records_from_tuples,
)
from rover_agent.simrx import EnuToGeodetic
from tests.conftest import DATA, needs_captures

NAN = math.nan


def same(a: FixArray, b: FixArray) -> bool:
    return all(np.array_equal(x, b.columns()[k], equal_nan=True) for k, x in a.columns().items())


def same_record(a: Record, b: Record) -> bool:
    return all((x != x and y != y) or x == y for x, y in zip(a, b, strict=True))


_float = st.one_of(st.just(NAN), st.floats(-1e3, 1e3, allow_nan=False))
# times of day clustered so that epochs share times, fall within 4 ms and cross midnight
_tod = st.one_of(
    st.sampled_from([0, 1, 3, 4, 5, 1000, 43_200_000, 86_399_000, 86_399_998, 36_800_000]),
    st.integers(0, 86_399_999),
)


@st.composite
def _row(draw: st.DrawFn) -> Record:
    kind = draw(st.sampled_from([K_GGA, K_RMC, K_VTG, K_GST, K_PVT]))
    tod = -1 if kind == K_VTG else draw(_tod)
    day = draw(st.one_of(st.just(-1), st.integers(0, 40_000))) if kind in (K_RMC, K_PVT) else -1
    t_ns = NO_TIME
    if kind == K_PVT and day >= 0 and draw(st.booleans()):
        t_ns = day * NS_PER_DAY + tod * 1_000_000 + draw(st.integers(-999_999, 999_999))
    q = draw(st.integers(-1, 9)) if kind in (K_GGA, K_RMC, K_PVT) else -1
    sats = draw(st.integers(-1, 40)) if kind in (K_GGA, K_PVT) else -1
    return (
        kind,
        tod,
        day,
        t_ns,
        draw(_float),
        draw(_float),
        draw(_float),
        q,
        sats,
        draw(_float),
        draw(_float),
        draw(_float),
        draw(_float),
        draw(_float),
    )


@settings(max_examples=300, deadline=None)
@given(
    rows=st.lists(_row(), max_size=40),
    state=st.one_of(
        st.just(DayState()),
        st.builds(DayState, st.integers(0, 40_000), st.integers(0, 86_399_999), st.booleans()),
    ),
    fallback=st.integers(0, 30_000),
)
def test_assemble_rows_equals_assemble(rows: list[Record], state: DayState, fallback: int) -> None:
    ref, st_ref, used_ref = assemble(records_from_tuples(rows), state, fallback_day=fallback)
    got, st_got, used_got = assemble_rows(rows, state, fallback_day=fallback)
    assert same(fixes_of_rows(got), ref)
    assert st_got == st_ref and used_got == used_ref


LOGS = [
    "gpsd/nmea-rtk.log",
    "gpsd/nmea-fuzzy-cases.log",
    "gpsd/ublox-zed-f9p-nmea.log",
    "gpsd/ublox-zed-f9r.log",
    "gpsd/unicore-um621.log",
    "gpsd/skytraq-PX1172RH_DS.log",
    "pynmeagps/pygpsdata-nmea4.log",
    "pynmeagps/pygpsdata-nmeabadck.log",
    "pynmeagps/pygpsdata-mixed.log",
    "pynmeagps/pygpsdata-um981.log",
]


def _sentences() -> list[bytes]:
    out: list[bytes] = []
    if not DATA.is_dir():
        return out  # the tests that need the captures skip (conftest.needs_captures)
    for name in LOGS:
        for line in (DATA / name).read_bytes().split(b"\n"):
            i = line.find(b"$")
            if i >= 0:
                seg = line[i:].rstrip(b" \t\r\x00")
                if seg.isascii() and b"$" not in seg[1:]:
                    out.append(seg)
    return out


SENTENCES = _sentences()


def _check(seg: bytes) -> bool:
    """fast_sentence agrees with parse_sentence on seg; True when the fast path took it."""
    fast = fast_sentence(seg)
    try:
        ref = parse_sentence(seg)
    except SentenceError:
        assert fast is None, seg
        return False
    if fast is None:
        return False
    assert fast[0] == ref[0] and ref[1] is not None and same_record(fast[1], ref[1]), seg
    return True


@needs_captures
def test_fast_sentence_equals_careful_on_real_captures() -> None:
    assert len(SENTENCES) > 1000
    taken = sum(_check(s) for s in SENTENCES)
    # the real captures are mostly GGA/RMC/GST the fast path takes
    types = [s[3:6] for s in SENTENCES]
    common = sum(t in (b"GGA", b"RMC", b"GST") for t in types)
    assert taken >= 0.8 * common, (taken, common)


@needs_captures
@settings(max_examples=400, deadline=None)
@given(
    i=st.integers(0, 10**6),
    edits=st.lists(
        st.tuples(st.integers(0, 200), st.sampled_from(list(b"0123456789.,-+*$NSEWAVM9 xF"))),
        min_size=1,
        max_size=3,
    ),
    fix_checksum=st.booleans(),
)
def test_fast_sentence_equals_careful_on_corrupted_sentences(
    i: int, edits: list[tuple[int, int]], fix_checksum: bool
) -> None:
    seg = bytearray(SENTENCES[i % len(SENTENCES)])
    for pos, val in edits:
        seg[pos % len(seg)] = val
    if fix_checksum and len(seg) > 4 and seg[-3] == ord("*"):
        # keep the checksum right so the field checks are what is exercised
        x = 0
        for b in seg[1:-3]:
            x ^= b
        seg[-2:] = b"%02X" % x
    _check(bytes(seg))


@needs_captures
@pytest.mark.parametrize("name", ["gpsd/nmea-rtk.log", "gpsd/ublox-zed-f9r.log"])
def test_stream_fed_line_by_line_equals_batch(name: str) -> None:
    data = (DATA / name).read_bytes()
    ref, rep = parse_log_bytes(data, "x")
    dec = StreamDecoder("x", max_pending=None, date_fallback="epoch")
    parts = []
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        end = len(data) if nl < 0 else nl + 1
        parts.append(dec.feed_array(data[pos:end]))
        pos = end
    parts.append(dec.flush_array())
    assert same(FixArray.concat(parts), ref)
    assert dict(dec.errors) == rep.errors and dict(dec.messages) == rep.messages


@needs_captures
def test_feed_dicts_equal_fixarray_records() -> None:
    data = (DATA / "gpsd/nmea-rtk.log").read_bytes()
    ref, _rep = parse_log_bytes(data, "x")
    dec = StreamDecoder("x", max_pending=None, date_fallback="epoch")
    out = []
    for line in data.splitlines(keepends=True):
        out += dec.feed(line)
    out += dec.flush()
    assert out == [ref.record(i) for i in range(len(ref))]


@pytest.mark.parametrize(
    "origin", [Origin(41.76, 123.42, 40.0), Origin(-33.9, 18.4, 10.0), Origin(78.2, -15.6, 300.0)]
)
def test_sim_geodetic_equals_pyproj(origin: Origin) -> None:
    rng = np.random.default_rng(1)
    e, n, u = rng.uniform(-5000, 5000, (3, 500))
    u /= 50.0
    lat, lon, h = LocalFrame(origin).to_geodetic(e, n, u)
    g = EnuToGeodetic(origin.lat_deg, origin.lon_deg, origin.h_m)
    got = np.array([g(a, b, c) for a, b, c in zip(e, n, u, strict=True)])
    assert np.abs(got[:, 0] - lat).max() < 1e-11  # degrees: < 1 micrometre
    assert np.abs(got[:, 1] - lon).max() < 1e-11
    assert np.abs(got[:, 2] - h).max() < 1e-6


def test_encode_fix_is_byte_exact() -> None:
    from navtest import schema
    from rover_agent.agent import encode_fix

    for kw in (
        {},
        {"sats": 12, "hdop": 0.7, "h_acc_m": 0.01, "corr_age_s": 1.5, "base": "b1"},
        {"speed_mps": 1.25, "course_deg": 359.9, "quality": 4},
    ):
        fix = schema.Fix(
            rover="r1", seq=7, t_gnss_ns=1, t_pub_ns=2, lat_deg=41.7, lon_deg=123.4, h_m=3.0, **kw
        )
        assert encode_fix(fix) == fix.encode()
