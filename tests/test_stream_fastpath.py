"""A live stream decodes as a file does, and the live simulator's helpers are exact.

- a stream fed one line at a time == the whole-file reader, on real captures, and its dicts
  are the FixArray records;
- the simulator's plain-Python ENU -> geodetic == the pyproj pipeline of navtest.frame.
"""

from __future__ import annotations

import numpy as np
import pytest

from navtest.fixes import FixArray
from navtest.frame import LocalFrame, Origin
from navtest.logio import StreamDecoder, parse_log_bytes
from rover_agent.simrx import EnuToGeodetic
from tests.conftest import DATA, needs_captures


def same(a: FixArray, b: FixArray) -> bool:
    return all(np.array_equal(x, b.columns()[k], equal_nan=True) for k, x in a.columns().items())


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
