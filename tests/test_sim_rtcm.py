"""The simulated base's RTCM3: every frame valid (CRC, pyrtcm parses it with no error), 1005
carries the trial antenna, MSM4/MSM7 of realistic size for four constellations, 1230; the
base's own 1005/1006 and epoch decoding, and the replay schedule of a real capture."""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyrtcm import RTCMReader

from base_station.rtcmgen import (
    BitWriter,
    ecef_to_geodetic,
    frame_epoch,
    geodetic_to_ecef,
    get_bits,
    msg_1005,
    parse_station,
)
from base_station.sim import SimBaseSource, gps_tow_ms
from base_station.station import rtcm_schedule
from navtest.frame import Origin
from navtest.rtcm import RtcmFramer, crc24q, frame_payload, iter_frames

ANTENNA = Origin(41.76, 123.42, 40.0)


@pytest.mark.parametrize("msm", [4, 7])
def test_every_sim_frame_parses_with_pyrtcm(msm: int) -> None:
    sim = SimBaseSource(ANTENNA, station_id=321, msm=msm)
    t0 = 1_797_000_000.0
    stream = b"".join(sim.epoch_bytes(t0 + k) for k in range(12))
    frames, framer = iter_frames(stream)
    assert sum(framer.errors.values()) == 0
    assert all(crc24q(f.data) == 0 for f in frames)
    # pyrtcm, in its strict mode (quitonerror=2 raises on any problem), reads all of them
    rd = RTCMReader(io.BytesIO(stream), quitonerror=2)
    parsed = [m for _raw, m in rd]
    assert len(parsed) == len(frames)
    types = [m.identity for m in parsed]
    obs = {"4": ["1074", "1084", "1094", "1124"], "7": ["1077", "1087", "1097", "1127"]}[str(msm)]
    assert types[:6] == ["1005", "1230", *obs]  # first epoch: ARP at once
    assert types.count("1005") == 3  # every 5 s over 12 s
    assert all(types.count(t) == 12 for t in obs)
    sizes = {m.identity: len(f.data) for m, f in zip(parsed, frames, strict=True)}
    for t in obs:
        # a real 10-satellite dual-frequency MSM4 is ~150-200 bytes, MSM7 ~250-300
        assert (100 if msm == 4 else 170) < sizes[t] < (260 if msm == 4 else 400), sizes
    m1005 = parsed[0]
    assert m1005.DF003 == 321
    pos = ecef_to_geodetic(m1005.DF025, m1005.DF026, m1005.DF027)
    assert abs(pos.lat_deg - ANTENNA.lat_deg) < 1e-8 and abs(pos.h_m - ANTENNA.h_m) < 1e-3
    gps = next(m for m in parsed if m.identity == obs[0])
    assert gps.NSat == 10 and gps.NCell == 20 and gps.DF393 == 1
    assert gps_tow_ms(t0) == gps.DF004
    bds = next(m for m in parsed if m.identity == obs[-1])
    assert bds.DF393 == 0  # last MSM of the epoch


def test_epoch_bits_and_station_decoding() -> None:
    sim = SimBaseSource(ANTENNA, station_id=5)
    data = sim.epoch_bytes(1_797_000_000.0)
    frames, _ = iter_frames(data)
    eps = [frame_epoch(f.data) for f in frames]
    assert eps[0] is None and eps[1] is None  # 1005, 1230
    assert [e[1] for e in eps[2:] if e] == [True, True, True, False]
    st_ = parse_station(frame_payload(frames[0]))
    assert st_ is not None and st_.station_id == 5
    g = st_.geodetic()
    assert abs(g.lon_deg - ANTENNA.lon_deg) < 1e-8


@settings(max_examples=50, deadline=None)
@given(lat=st.floats(-89.9, 89.9), lon=st.floats(-179.9, 179.9), h=st.floats(-100.0, 5000.0))
def test_1005_round_trip(lat: float, lon: float, h: float) -> None:
    ecef = geodetic_to_ecef(Origin(lat, lon, h))
    st_ = parse_station(frame_payload(msg_1005(4095, ecef)))
    assert st_ is not None
    for a, b in zip(st_.ecef_m, ecef, strict=True):
        assert abs(a - b) <= 0.00005 + 1e-9


def test_bit_writer_reader_agree() -> None:
    w = BitWriter().u(5, 3).s(-3, 7).u(1, 1).s(123456, 38)
    b = w.to_bytes()
    assert get_bits(b, 0, 3) == 5
    assert get_bits(b, 3, 7, signed=True) == -3
    assert get_bits(b, 10, 1) == 1
    assert get_bits(b, 11, 38, signed=True) == 123456
    with pytest.raises(ValueError):
        BitWriter().u(8, 3)
    with pytest.raises(ValueError):
        get_bits(b, 40, 20)


def test_schedule_of_real_capture(data_dir: Path) -> None:
    raw = (data_dir / "gpsd" / "ublox-zed-f9t-rtcm3.log").read_bytes()
    from navtest.sources import strip_comment_header

    data, _ = strip_comment_header(raw)
    sched = rtcm_schedule(data)
    frames, _f = iter_frames(data)
    assert len(sched) >= 2
    offs = [o for o, _t in sched]
    assert offs == sorted(offs) and offs[0] == 0
    # every boundary falls on a frame start, and epochs are ~1 s apart in this capture
    starts = {f.offset for f in frames} | {0}
    assert all(o in starts for o in offs)
    dts = [b - a for (_o1, a), (_o2, b) in itertools.pairwise(sched)]
    assert all(0.5 <= dt <= 1.5 for dt in dts), dts


def test_sim_stream_through_framer_in_small_chunks() -> None:
    sim = SimBaseSource(ANTENNA, msm=7)
    data = b"".join(sim.epoch_bytes(1_797_000_000.0 + k) for k in range(3))
    fr = RtcmFramer()
    got = []
    for i in range(0, len(data), 7):
        got += fr.feed(data[i : i + 7])
    assert b"".join(f.data for f in got) == data and not fr.errors
