"""Receiver-log readers (navtest.logio): every real capture, malformed input, epochs and
dates, stream == batch for any chunking, fast path == careful path."""

from __future__ import annotations

import io
import math
import struct
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pynmeagps import NMEAReader
from pyubx2 import UBXMessage, UBXReader

from navtest.errors import ParseError
from navtest.fixes import FixArray
from navtest.logio import StreamDecoder, parse_log_bytes, read_log
from navtest.logio.nmea import MAX_LINE, xor_checksum
from navtest.logio.stream import MAX_EPOCH_RECORDS
from navtest.logio.ubx import checksum as pvt_checksum
from navtest.logio.ubx import pvt_quality
from navtest.quality import count_by_quality
from tests.conftest import DATA, needs_captures

NS_DAY = 86_400_000_000_000


def nmea(body: str) -> bytes:
    return f"${body}*{xor_checksum(body.encode()):02X}\r\n".encode()


def gga(t: str, q: int = 4, lat: str = "4134.49795459", talker: str = "GN") -> bytes:
    return nmea(f"{talker}GGA,{t},{lat},N,09345.03431408,W,{q},10,0.9,278.161,M,-31.442,M,6.6,0133")


def rmc(t: str, date: str = "180320", sog: str = "0.148", mode: str = "R") -> bytes:
    return nmea(
        f"GNRMC,{t},A,4134.49795459,N,09345.03431408,W,{sog},124.888,{date},11.5985,E,{mode}"
    )


def same(a: FixArray, b: FixArray) -> bool:
    return all(np.array_equal(x, b.columns()[k], equal_nan=True) for k, x in a.columns().items())


# --------------------------------------------------------------------------------------------
# real captures: expected numbers checked independently (pynmeagps / pyubx2 / by hand)
# --------------------------------------------------------------------------------------------

CAPTURES = {
    # name: (format, epochs, by_quality subset, errors)
    "gpsd/nmea-rtk.log": ("nmea", 122, {"dgps": 104, "rtk_fixed": 18}, {}),
    "gpsd/nmea-fuzzy-cases.log": ("nmea", 14, {"dgps": 10, "rtk_fixed": 4}, {}),
    "gpsd/ublox-zed-f9p-nmea.log": ("nmea", 29, {"single": 29}, {}),
    "gpsd/ublox-zed-f9p-rtk.log": ("ubx", 10, {"rtk_float": 10}, {}),
    "gpsd/ublox-zed-f9r.log": ("nmea+ubx+rtcm3", 30, {"rtk_float": 30}, {}),
    "gpsd/ublox-zed-f9t-rtcm3.log": ("ubx+rtcm3", 26, {"invalid": 26}, {"truncated": 1}),
    "gpsd/unicore-um621.log": (
        "nmea",
        20,
        {"single": 16, "invalid": 4},
        {"unknown_sentence": 220, "proprietary_sentence": 1},
    ),
    "gpsd/skytraq-PX1172RH_DS.log": ("nmea", 9, {"rtk_float": 9}, {"proprietary_sentence": 54}),
    "pynmeagps/pygpsdata-BADHDR.log": ("nmea", 2, {"single": 2}, {"bad_header": 1}),
    "pynmeagps/pygpsdata-nmeabadck.log": ("nmea", 1, {"single": 1}, {"bad_checksum": 2}),
    "pynmeagps/pygpsdata-nmea4.log": (
        "nmea",
        1,
        {"single": 1},
        {"proprietary_sentence": 6, "unknown_sentence": 5},
    ),
    "pynmeagps/pygpsdata-mixed.log": ("nmea+ubx", 2, {"single": 2}, {}),
    "pyubx2/pygpsdata-MIXED.log": ("nmea+ubx", 39, {"single": 39}, {}),
    "pyubx2/pygpsdata-BADCK2.log": ("ubx", 1, {"dgps": 1}, {"bad_ubx_checksum": 1}),
    "pyrtcm/pygpsdata-MIXED-RTCM3BADCRC.log": ("nmea+ubx+rtcm3", 1, {"invalid": 1}, {"bad_crc": 1}),
    "pyrtcm/pygpsdata-RTCM3.log": ("nmea+ubx+rtcm3", 1, {"invalid": 1}, {}),
    "pyrtcm/pygpsdata-1230.bin": ("rtcm3", 0, {}, {}),
    # a walking Pixel 6, Android GnssLogger's "NMEA,<sentence>,<unix ms>" lines
    "nmea-others/gnss_lib_py_pixel6.nmea": ("nmea", 48, {"single": 48}, {}),
}


@pytest.mark.parametrize("name", sorted(CAPTURES))
def test_real_capture(data_dir: Path, name: str) -> None:
    fmt, epochs, quality, errors = CAPTURES[name]
    fixes, rep = read_log(data_dir / name)
    assert rep.format == fmt
    assert len(fixes) == epochs == rep.epochs
    by_q = count_by_quality(fixes.quality)
    for k, v in quality.items():
        assert by_q[k] == v, (k, by_q)
    assert {k: v for k, v in rep.errors.items() if k != "garbage_bytes"} == errors
    assert len(rep.error_examples) == min(20, len(rep.error_examples))
    for ex in rep.error_examples:
        assert name in ex and "@byte" in ex
    assert np.all(np.diff(fixes.t_ns) >= 0) or name.endswith("fuzzy-cases.log")
    js = rep.to_json()
    assert set(js) == {
        "source",
        "format",
        "bytes_total",
        "epochs",
        "messages",
        "errors",
        "error_examples",
        "notes",
    }
    assert js["errors"] == rep.errors and js["epochs"] == epochs


def test_every_capture_parses_without_exception(data_dir: Path) -> None:
    for p in sorted(data_dir.glob("*/*")):
        if p.suffix == ".md" or p.is_dir():  # paths/ holds folders of path files
            continue
        fixes, rep = read_log(p)
        assert rep.bytes_total == p.stat().st_size
        assert len(fixes) == rep.epochs


def test_gga_and_nav_pvt_counts_agree_with_pynmeagps_and_pyubx2(data_dir: Path) -> None:
    """Independent reference: the maintained parsers count the same GGA and NAV-PVT."""
    for name in ("gpsd/nmea-rtk.log", "gpsd/ublox-zed-f9p-nmea.log", "pyubx2/pygpsdata-MIXED.log"):
        data = (data_dir / name).read_bytes()
        _, rep = read_log(data_dir / name)
        if not name.startswith("pyubx2"):
            c: Counter[str] = Counter()
            for _raw, msg in NMEAReader(io.BytesIO(data), quitonerror=0):
                if msg is not None:
                    c[msg.msgID] += 1
            assert rep.messages["GGA"] == c["GGA"] and rep.messages["RMC"] == c["RMC"]
        else:
            n = sum(
                1
                for _raw, msg in UBXReader(io.BytesIO(data), protfilter=7, quitonerror=0)
                if msg is not None and msg.identity == "NAV-PVT"
            )
            assert rep.messages["UBX-NAV-PVT"] == n


def test_nav_pvt_fields_match_pyubx2(data_dir: Path) -> None:
    data = (data_dir / "gpsd/ublox-zed-f9p-rtk.log").read_bytes()
    pvts = [
        m
        for _r, m in UBXReader(io.BytesIO(data), protfilter=7, quitonerror=0)
        if m is not None and m.identity == "NAV-PVT"
    ]
    fixes, _ = read_log(data_dir / "gpsd/ublox-zed-f9p-rtk.log")
    assert len(pvts) == len(fixes) == 10
    for i, m in enumerate(pvts):
        assert fixes.lat_deg[i] == pytest.approx(m.lat, abs=1e-12)
        assert fixes.lon_deg[i] == pytest.approx(m.lon, abs=1e-12)
        assert fixes.h_m[i] == pytest.approx(m.height / 1000.0)  # ellipsoidal, not hMSL
        assert fixes.h_acc_m[i] == pytest.approx(m.hAcc / 1000.0)
        assert fixes.speed_mps[i] == pytest.approx(m.gSpeed / 1000.0)
        assert fixes.course_deg[i] == pytest.approx(m.headMot)
        assert fixes.sats[i] == m.numSV
        assert fixes.quality[i] == 5 and m.carrSoln == 1
        t = np.datetime64(int(fixes.t_ns[i]), "ns")
        want = np.datetime64(
            f"{m.year:04d}-{m.month:02d}-{m.day:02d}T{m.hour:02d}:{m.min:02d}:{m.second:02d}", "ns"
        ) + np.timedelta64(m.nano, "ns")
        assert t == want


def test_nmea_rtk_capture_values(data_dir: Path) -> None:
    fixes, rep = read_log(data_dir / "gpsd/nmea-rtk.log")
    # first epoch: $GNGGA,132819.60,4134.49795459,N,09345.03431408,W,2,10,0.9,278.161,M,-31.442
    assert fixes.t_ns[0] == np.datetime64("2020-03-18T13:28:19.600", "ns").astype(np.int64)
    assert fixes.lat_deg[0] == pytest.approx(41 + 34.49795459 / 60, abs=1e-12)
    assert fixes.lon_deg[0] == pytest.approx(-(93 + 45.03431408 / 60), abs=1e-12)
    assert fixes.h_m[0] == pytest.approx(278.161 - 31.442)
    assert fixes.speed_mps[0] == pytest.approx(0.148 * 1852 / 3600)
    assert fixes.course_deg[0] == pytest.approx(124.888)
    assert fixes.corr_age_s[0] == pytest.approx(6.6)
    assert fixes.hdop[0] == pytest.approx(0.9) and fixes.sats[0] == 10
    assert list(fixes.quality[:104]) == [2] * 104 and list(fixes.quality[104:]) == [4] * 18
    assert rep.notes == []


# --------------------------------------------------------------------------------------------
# epochs, dates, midnight
# --------------------------------------------------------------------------------------------


def test_midnight_rollover_with_date() -> None:
    data = rmc("235959.50", "311226") + gga("235959.50") + gga("000000.00") + gga("000000.50")
    fixes, rep = parse_log_bytes(data)
    day = np.datetime64("2026-12-31", "ns").astype(np.int64)
    want = [day + (86399500 * 10**6), day + NS_DAY, day + NS_DAY + 500 * 10**6]
    assert fixes.t_ns.tolist() == want
    assert rep.notes == []


def test_date_arriving_later_places_earlier_epochs_backwards() -> None:
    # GGA-only epochs before midnight, first RMC (with the new day's date) after midnight
    data = gga("235959.00") + gga("235959.50") + gga("000000.00") + rmc("000000.00", "010127")
    fixes, _ = parse_log_bytes(data)
    d = np.datetime64("2027-01-01", "ns").astype(np.int64)
    assert fixes.t_ns.tolist() == [d - 1000 * 10**6, d - 500 * 10**6, d]
    assert len(fixes) == 3  # GGA + RMC of 00:00:00.00 merged into one epoch


def test_no_date_is_noted_and_rollover_still_handled() -> None:
    fixes, rep = parse_log_bytes(gga("235959.00") + gga("000001.00"))
    assert fixes.t_ns.tolist() == [86399 * 10**9, NS_DAY + 10**9]
    assert any("no date" in n and "1970-01-01" in n for n in rep.notes)


def test_epoch_merge_gga_rmc_vtg_gst() -> None:
    data = (
        gga("120000.00", q=5)
        + rmc("120000.00", sog="10.0")
        + nmea("GNVTG,45.0,T,,M,9.0,N,16.668,K,D")
        + nmea("GNGST,120000.00,0.5,0.3,0.2,10.0,0.030,0.040,0.05")
        + gga("120001.00", q=4)
        + nmea("GNVTG,46.0,T,,M,9.0,N,18.0,K,D")
    )
    fixes, rep = parse_log_bytes(data)
    assert len(fixes) == 2
    assert fixes.quality.tolist() == [5, 4]
    # RMC speed wins over VTG in the first epoch; VTG alone in the second
    assert fixes.speed_mps[0] == pytest.approx(10.0 * 1852 / 3600)
    assert fixes.speed_mps[1] == pytest.approx(18.0 / 3.6)
    assert fixes.course_deg[1] == pytest.approx(46.0)
    assert fixes.h_acc_m[0] == pytest.approx(0.05) and math.isnan(fixes.h_acc_m[1])
    assert rep.messages == {"GGA": 2, "RMC": 1, "VTG": 2, "GST": 1}


def _nav_pvt(hour: int, minute: int, sec: int, nano: int, carr: int = 2) -> bytes:
    msg = UBXMessage(
        "NAV",
        "NAV-PVT",
        0,
        year=2026,
        month=12,
        day=31,
        hour=hour,
        min=minute,
        second=sec,
        validDate=1,
        validTime=1,
        nano=nano,
        fixType=3,
        gnssFixOk=1,
        diffSoln=1,
        carrSoln=carr,
        numSV=21,
        lon=123.42,  # pyubx2 scales to 1e-7 deg itself
        lat=41.76,
        height=40123,
        hMSL=31000,
        hAcc=14,
        gSpeed=1500,
        headMot=90.0,
    )
    return bytes(msg.serialize())


def test_nav_pvt_and_gga_of_the_same_time_are_one_epoch() -> None:
    data = (
        _nav_pvt(12, 0, 0, -20_000)  # 11:59:59.99998 rounds to 12:00:00.000
        + gga("120000.00", q=4, lat="4145.60000")
        + _nav_pvt(12, 0, 0, 999_100_000, carr=1)  # 12:00:00.9991: 0.9 ms off the GGA
        + gga("120001.00", q=5, lat="4145.60000")
    )
    fixes, rep = parse_log_bytes(data)
    assert len(fixes) == 2 and rep.format == "nmea+ubx"
    assert fixes.lat_deg[0] == pytest.approx(41.76)  # from NAV-PVT (1e-7 deg)
    assert fixes.h_m[0] == pytest.approx(40.123)  # ellipsoidal height, not hMSL
    assert fixes.quality.tolist() == [4, 5]
    assert fixes.corr_age_s[0] == pytest.approx(6.6)  # only GGA carries it
    assert fixes.speed_mps[0] == pytest.approx(1.5) and fixes.course_deg[0] == pytest.approx(90.0)
    day = np.datetime64("2026-12-31T12:00:00", "ns").astype(np.int64)
    assert fixes.t_ns[0] == day - 20_000  # NAV-PVT's exact time


def test_pvt_quality_mapping() -> None:
    assert pvt_quality(3, 0x01 | (2 << 6)) == 4
    assert pvt_quality(3, 0x01 | (1 << 6)) == 5
    assert pvt_quality(3, 0x03) == 2
    assert pvt_quality(3, 0x01) == 1
    assert pvt_quality(2, 0x01) == 1
    assert pvt_quality(3, 0x00) == 0  # gnssFixOK clear
    assert pvt_quality(0, 0x01) == 0
    assert pvt_quality(5, 0x01) == 0  # time only
    assert pvt_quality(1, 0x00) == 6  # dead reckoning only


# --------------------------------------------------------------------------------------------
# malformed input
# --------------------------------------------------------------------------------------------


def test_malformed_lines_are_counted_and_good_fixes_kept() -> None:
    good = [gga(f"1200{i:02d}.00") + rmc(f"1200{i:02d}.00") for i in range(6)]
    bad_ck = bytearray(gga("120010.00"))
    bad_ck[-4:-2] = b"00"
    data = b"".join(
        [
            b"# header comment\n",
            good[0],
            bytes(bad_ck),  # bad checksum
            good[1],
            b"\x00\x01 noise ~~~\r\n",  # garbage
            nmea("GNGGA,120020.00,41xx.1,N,09345.0,W,4,10,0.9,1.0,M,0.0,M,,"),  # bad field
            good[2],
            b"$GNGGA,120030.00,4134.4\r\n",  # truncated (no checksum)
            nmea("PUBX,00,foo"),  # proprietary
            nmea("GNXYZ,1,2"),  # unknown
            b"$&bTXT,01*00\r\n",  # bad header
            good[3],
            good[4][:30] + good[5],  # truncated sentence run into the next one
        ]
    )
    fixes, rep = parse_log_bytes(data, "t.log")
    # epoch 4 is lost (its GGA is cut short and its RMC cut away); 0, 1, 2, 3, 5 are kept
    assert [round(t / 1e9) % 60 for t in fixes.t_ns.tolist()] == [0, 1, 2, 3, 5]
    assert rep.errors["bad_checksum"] == 1
    assert rep.errors["bad_field"] == 1
    assert rep.errors["truncated"] == 2
    assert rep.errors["proprietary_sentence"] == 1
    assert rep.errors["unknown_sentence"] == 1
    assert rep.errors["bad_header"] == 1
    assert rep.errors["garbage_bytes"] == len(b"\x01noise~~~")
    assert any(ex.startswith("t.log:4@byte") and "bad_checksum" in ex for ex in rep.error_examples)
    # the stream decoder counts exactly the same
    dec = StreamDecoder("t.log", max_pending=None, date_fallback="epoch")
    recs = dec.feed(data) + dec.flush()
    assert len(recs) == 5 and dec.errors == Counter(rep.errors)


def test_binary_garbage_between_frames(data_dir: Path) -> None:
    data = (data_dir / "pyubx2/pygpsdata-MIXED.log").read_bytes()
    ref, ref_rep = parse_log_bytes(data)
    rng = np.random.default_rng(5)
    junk = (
        bytes(rng.integers(0, 256, 300, dtype=np.uint8).tolist())
        .replace(b"$", b"")
        .replace(b"\xb5", b"")
        .replace(b"\xd3", b"")
    )
    # insert junk before every NAV-PVT frame
    spliced = data.replace(b"\xb5\x62\x01\x07", junk + b"\xb5\x62\x01\x07")
    fixes, rep = parse_log_bytes(spliced)
    assert same(fixes, ref)
    assert rep.messages == ref_rep.messages
    assert rep.errors.get("garbage_bytes", 0) > 0


def test_unknown_format_is_a_clear_error() -> None:
    with pytest.raises(ParseError, match="first data line"):
        parse_log_bytes(b"hello world\nthis is not a log\n", "x.txt")


def _reasons(line: bytes) -> tuple[dict[str, int], dict[str, int]]:
    """(messages, errors) of one line through the stream decoder."""
    dec = StreamDecoder("x", max_pending=None, date_fallback="epoch")
    dec.feed(line + b"\r\n")
    dec.flush()
    return dict(dec.messages), dict(dec.errors)


def test_sentence_reasons() -> None:
    assert _reasons(gga("120000.00").strip()) == ({"GGA": 1}, {})
    assert _reasons(nmea("GPGSV,1,1,00").strip()) == ({"GSV": 1}, {})
    for line, reason in [
        (b"$GPGGA,1*00", "bad_checksum"),
        (b"$GPGGA,120000", "truncated"),
        (b"$GPGGA,120000*1", "truncated"),
        (b"$G*GA,120000*1", "truncated"),
        (nmea("GPgga,120000").strip(), "bad_header"),
        (nmea("GP").strip(), "bad_header"),
        (nmea("GNRMC,120000.00,A,5327.0,N,00214.4,W,XXXXX,,060321,,,A").strip(), "bad_field"),
        (nmea("GNGGA,250000.00,,,,,0,,,,,,,,").strip(), "bad_field"),
        (nmea("GNGGA,120000.00,9100.0,N,00214.4,W,1,5,,,,,,,").strip(), "bad_field"),
        (nmea("GNGGA,120000.00,5327.0,N,18100.0,W,1,5,,,,,,,").strip(), "bad_field"),
        (nmea("GNGGA,120000.00,5327.0,X,00214.4,W,1,5,,,,,,,").strip(), "bad_field"),
        (nmea("GNGGA,120000.00,5327.0,N,00214.4,W,12,5,,,,,,,").strip(), "bad_field"),
        (nmea("GNGGA,120000.00,5327.0,N,00214.4,W,1,99999,,,,,,,").strip(), "bad_field"),
        (
            nmea("GNGGA,120000.00,5327.0,N,00214.4,W,1,5,,1" + "0" * 30 + ",,,,,").strip(),
            "bad_field",
        ),
        (nmea("GNGGA,120000.00,5327.0,N,00214.4,W,1").strip(), "bad_field"),
        (nmea("GNRMC,120000.00,A,5327.0,N,00214.4,W,,,310221,,,A").strip(), "bad_field"),
        (nmea("GNVTG,x,T,,M,1.0,N,,K,A").strip(), "bad_field"),
        (nmea("GNGST,120000.00,,,,,y,0.1,").strip(), "bad_field"),
        (nmea("GNGGA,120000.00,5327.0,N,00214.4,W,1,5,,200000.0,M,,,,").strip(), "bad_field"),
        (nmea("GNXYZ,1").strip(), "unknown_sentence"),
        (nmea("PXYZ,1").strip(), "proprietary_sentence"),
    ]:
        messages, errors = _reasons(line)
        assert errors == {reason: 1} and not messages, (line, errors, messages)


def test_vtg_knots_only_count_without_kmh() -> None:
    # km/h present: the knots field is not read; missing: knots are the speed
    assert _reasons(nmea("GPVTG,10.0,T,,M,junk,N,3.6,K,A").strip()) == ({"VTG": 1}, {})
    assert _reasons(nmea("GPVTG,10.0,T,,M,junk,N,,K,A").strip())[1] == {"bad_field": 1}


def test_synthetic_log_counts() -> None:
    fixes, rep = parse_log_bytes(SYNTH, "s")
    assert rep.format == "nmea" and len(fixes) == 200
    assert rep.messages == {"GGA": 200, "RMC": 133, "VTG": 40}
    assert rep.errors["bad_checksum"] + rep.errors.get("bad_field", 0) == 12
    assert rep.errors["garbage_bytes"] > 0


# --------------------------------------------------------------------------------------------
# stream == batch, fast path == careful path
# --------------------------------------------------------------------------------------------


def _synthetic_log(n: int = 200) -> bytes:
    rng = np.random.default_rng(3)
    parts = [b"# comment\n", b"\n"]
    for i in range(n):
        tod = 86390 + i * 0.2  # crosses midnight
        tod %= 86400
        h, rem = divmod(tod, 3600)
        m, s = divmod(rem, 60)
        t = f"{int(h):02d}{int(m):02d}{s:05.2f}"
        parts.append(gga(t, q=int(rng.choice([1, 2, 4, 5]))))
        if i % 3:
            parts.append(rmc(t, "311226" if tod > 80000 else "010127"))
        if i % 5 == 0:
            parts.append(nmea(f"GPVTG,{i % 360}.0,T,,M,1.0,N,1.852,K,A"))
        if i % 17 == 0:
            parts.append(b"$GNGGA,garbage*12\r\n")
        if i % 23 == 0:
            parts.append(bytes(rng.integers(32, 127, 7, dtype=np.uint8).tolist()) + b"\n")
    return b"".join(parts)


SYNTH = _synthetic_log()


@needs_captures
@settings(max_examples=25, deadline=None)
@given(
    which=st.sampled_from(
        [
            "synthetic",
            "gpsd/ublox-zed-f9r.log",
            "gpsd/nmea-rtk.log",
            "pyubx2/pygpsdata-MIXED.log",
            "nmea-others/gnss_lib_py_pixel6.nmea",
        ]
    ),
    cuts=st.lists(st.integers(min_value=0, max_value=200_000), max_size=30),
)
def test_stream_equals_batch_for_any_chunking(which: str, cuts: list[int]) -> None:
    data = SYNTH if which == "synthetic" else (DATA / which).read_bytes()
    ref, rep = parse_log_bytes(data, "x")
    dec = StreamDecoder("x", max_pending=None, date_fallback="epoch")
    parts = []
    prev = 0
    for c in [*sorted(c % (len(data) + 1) for c in cuts), len(data)]:
        parts.append(dec.feed_array(data[prev:c]))
        prev = max(prev, c)
    parts.append(dec.flush_array())
    got = FixArray.concat(parts)
    assert same(got, ref)
    assert dict(dec.errors) == rep.errors
    assert dict(dec.messages) == rep.messages


def test_stream_records_are_dicts_and_host_date_fallback() -> None:
    dec = StreamDecoder("rx", max_pending=2)  # GGA-only receiver: host date after 2 epochs
    out = []
    for i in range(4):
        out += dec.feed(gga(f"1200{i:02d}.00"))
    out += dec.flush()
    assert len(out) == 4
    assert set(out[0]) == set(FixArray.empty(0).columns())
    assert out[0]["quality"] == 4 and out[0]["seq"] is None
    assert out[0]["t_ns"] > 1_600_000_000 * 10**9  # placed on a recent (host) date
    assert any("no date" in n for n in dec.notes)


@needs_captures
@settings(max_examples=40, deadline=None)
@given(
    which=st.sampled_from(
        ["gpsd/ublox-zed-f9r.log", "pyubx2/pygpsdata-MIXED.log", "gpsd/nmea-rtk.log"]
    ),
    flips=st.lists(
        st.tuples(st.integers(min_value=0, max_value=10**6), st.integers(0, 255)), max_size=25
    ),
    cut=st.integers(min_value=0, max_value=10**6),
    seed=st.integers(min_value=0, max_value=2**31),
)
def test_corrupted_captures_never_crash_and_stream_equals_batch(
    which: str, flips: list[tuple[int, int]], cut: int, seed: int
) -> None:
    data = bytearray((DATA / which).read_bytes())
    for pos, val in flips:
        data[pos % len(data)] = val
    data = data[: len(data) - cut % 2000]
    try:
        ref, rep = parse_log_bytes(bytes(data), "c")
    except ParseError as e:
        assert e.reason == "unknown_format"
        return
    assert len(ref) == rep.epochs
    rng = np.random.default_rng(seed)
    dec = StreamDecoder("c", max_pending=None, date_fallback="epoch")
    parts = []
    i = 0
    while i < len(data):
        j = i + int(rng.integers(1, 4000))
        parts.append(dec.feed_array(bytes(data[i:j])))
        i = j
    parts.append(dec.flush_array())
    assert same(FixArray.concat(parts), ref)
    assert dict(dec.errors) == rep.errors


@settings(max_examples=40, deadline=None)
@given(st.binary(max_size=3000))
def test_random_bytes_never_crash_the_stream_decoder(data: bytes) -> None:
    dec = StreamDecoder("r", max_pending=3)
    for k in range(0, len(data), 97):
        dec.feed(data[k : k + 97])
    dec.flush()
    assert dec.bytes_total == len(data)


def test_stray_high_bytes_in_nmea_text_cost_only_their_sentence(data_dir: Path) -> None:
    buf = bytearray((data_dir / "gpsd/nmea-rtk.log").read_bytes())
    for k, pos in enumerate(range(700, len(buf), 1500)):
        buf[pos] = 0x80 + (k * 37) % 0x50
    # never a UBX sync or an RTCM3 frame start
    data = bytes(buf).replace(b"\xb5", b"\x81").replace(b"\xd3", b"\x82")
    from navtest.logio.reader import detect_format

    assert detect_format(data) == "nmea"
    fast, rep = parse_log_bytes(data, "s")
    # a corrupted sentence is lost, but its epoch survives through the other one (GGA/RMC)
    assert rep.messages["GGA"] + rep.messages["RMC"] < 244 and len(fast) == 122
    assert rep.errors["garbage_bytes"] > 0


# --------------------------------------------------------------------------------------------
# every reader is linear and bounded; values out of range are rejects (issue 21)
# --------------------------------------------------------------------------------------------


def test_a_20_mb_line_without_newline_is_one_reject_at_its_offset() -> None:
    head = gga("120000.00") + gga("120001.00")
    data = head + b"$GNGGA," + b"1" * (20 << 20) + b"\n" + gga("120002.00")
    fixes, rep = parse_log_bytes(data, "long.log")
    assert len(fixes) == 3
    assert rep.errors == {"line_too_long": 1}
    assert rep.error_examples == [
        f"long.log:3@byte {len(head)}: line_too_long: a text line longer than {MAX_LINE} bytes "
        "skipped to its end"
    ]
    # streamed, the decoder holds at most one line's worth of bytes beyond the chunk
    dec = StreamDecoder("s", max_pending=None, date_fallback="epoch")
    held = 0
    for i in range(0, len(data), 1 << 16):
        dec.feed(data[i : i + (1 << 16)])
        held = max(held, dec.buffered_bytes)
    assert len(dec.flush()) == 3 and held <= MAX_LINE + (1 << 16)
    assert dec.errors == Counter({"line_too_long": 1}) and dec.epochs == 3


def test_a_header_comment_without_newline_is_not_buffered() -> None:
    dec = StreamDecoder("s")
    dec.feed(b"# gpsd header that never ends ")
    for _ in range(200):
        dec.feed(b"x" * (1 << 16))
        assert dec.buffered_bytes == 0
    # the comment ends; the data after it decodes
    out = dec.feed(b"\n" + gga("120000.00") + rmc("120000.00") + gga("120001.00"))
    assert len(out + dec.flush()) == 2 and not dec.errors


def test_one_time_of_day_repeated_keeps_a_bounded_epoch() -> None:
    dec = StreamDecoder("s", max_pending=None, date_fallback="epoch")
    s = gga("120000.00")
    n = 3000
    for _ in range(n):
        assert not dec.feed(s)
        assert dec.open_records <= MAX_EPOCH_RECORDS
    assert dec.errors == Counter({"stuck_time": n - MAX_EPOCH_RECORDS})
    assert any("stuck_time" in ex and "@byte" in ex for ex in dec.error_examples)
    out = dec.feed(gga("120001.00")) + dec.flush()
    assert len(out) == 2
    # in one piece, the same counts
    fixes, rep = parse_log_bytes(s * n + gga("120001.00"), "x")
    assert len(fixes) == 2 and rep.errors == {"stuck_time": n - MAX_EPOCH_RECORDS}


@pytest.mark.parametrize(
    ("row", "why"),
    [
        (b"4\r,5,6", "new-line character"),  # a bare carriage return inside a row
        (b"99999999999999999999999,5,6", "int64"),
        (b"1e300,5,6", "infinity"),
        (b"4,214.0,6", "out of range"),
        (b"4,45.0,-181", "out of range"),
        (b"4,45.0,6,1e30", "satellite count"),
        (b"4,45.0,6,-5", "satellite count"),
        (b"4,45.0,6,3,inf", "infinite"),
        (b"4,45.0,6,3,1,99999999999999999999999", "seq"),
    ],
)
def test_csv_values_out_of_range_are_bad_rows(row: bytes, why: str) -> None:
    cells = row.split(b",")
    row = b",".join(cells + [b""] * (6 - len(cells)))
    data = b"t_s,lat,lon,sats,hdop,seq\n1,45,6,,,\n" + row + b"\n7,45,6,,,\n"
    fixes, rep = parse_log_bytes(data, "f.csv")
    assert len(fixes) == 2 and rep.errors == {"bad_row": 1}, rep.error_examples
    assert rep.error_examples[0].startswith("f.csv:3: bad_row:") and why in rep.error_examples[0]


def _nav_pvt_frame(data_dir: Path) -> bytes:
    data = (data_dir / "pyubx2/pygpsdata-MIXED.log").read_bytes()
    i = data.index(b"\xb5\x62\x01\x07\x5c\x00")
    return data[i : i + 100]


@pytest.mark.parametrize(
    ("offset", "value", "what"),
    [
        (24 + 4, 2_140_000_000, "position"),  # lat +214 deg
        (24 + 4, -2_140_000_000, "position"),  # lat -214 deg
        (24, 1_900_000_000, "position"),  # lon 190 deg
        (32, 200_000_000, "height"),  # 200 km
        (60, -5, "ground speed"),
        (64, 40_000_000, "heading"),
        (16, 2_000_000_000, "nano"),
    ],
)
def test_nav_pvt_values_out_of_range_are_bad_fields(
    data_dir: Path, offset: int, value: int, what: str
) -> None:
    frame = bytearray(_nav_pvt_frame(data_dir))
    good, rep0 = parse_log_bytes(bytes(frame), "p.ubx")
    assert len(good) == 1 and not rep0.errors
    payload = bytearray(frame[6:-2])
    struct.pack_into("<i", payload, offset, value)
    body = bytes(frame[2:6]) + bytes(payload)
    bad = b"\xb5\x62" + body + pvt_checksum(body)
    fixes, rep = parse_log_bytes(bad + bytes(frame), "p.ubx")
    assert len(fixes) == 1 and rep.errors == {"bad_field": 1}
    assert what in rep.error_examples[0] and "p.ubx:1@byte 0" in rep.error_examples[0]


def test_tum_values_out_of_range_name_the_row() -> None:
    with pytest.raises(ParseError, match="data row 2: latitude") as ei:
        parse_log_bytes(b"# timestamp lat lon h\n1 2 3 4 0 0 0 1\n2 214 3 4 0 0 0 1\n", "t.tum")
    assert ei.value.reason == "out_of_range"
    with pytest.raises(ParseError, match="int64 nanosecond"):
        parse_log_bytes(b"# timestamp lat lon h\n1e300 2 3 4 0 0 0 1\n", "t.tum")


def test_enu_csv_row_without_up_lies_on_the_frame_plane() -> None:
    """An empty up_m cell is the frame's plane, as a CSV without the column: the fix keeps its
    east/north position instead of becoming NaN; an empty east is a fix without a position."""
    from navtest.frame import LocalFrame, Origin

    frame = LocalFrame(Origin(41.76, 123.42, 40.0))
    data = b"t_s,east_m,north_m,up_m,quality\n100,1.0,2.0,0.0,4\n101,1.5,2.5,,4\n102,,3.0,0.1,4\n"
    fixes, rep = parse_log_bytes(data, "enu.csv", frame=frame)
    assert len(fixes) == 3 and not rep.errors
    e, n, u = frame.to_enu(fixes.lat_deg[:2], fixes.lon_deg[:2], fixes.h_m[:2])
    assert np.allclose(e, [1.0, 1.5], atol=1e-6) and np.allclose(n, [2.0, 2.5], atol=1e-6)
    assert np.allclose(u, 0.0, atol=1e-6)
    assert np.isnan(fixes.lat_deg[2])


def test_gnsslogger_lines_are_their_sentences_and_malformed_ones_counted() -> None:
    """Android GnssLogger writes "NMEA,<sentence>,<unix ms>": such a line is its sentence.
    Only that exact prefix and a time of digits are taken off; anything else about such a
    line is judged by the sentence rules, and a time suffix without the prefix stays a
    truncated sentence."""
    s = [gga(f"1200{i:02d}.00").rstrip() for i in range(6)]
    bad_ck = bytearray(s[3])
    bad_ck[-2:] = b"00"
    data = b"".join(
        [
            b"NMEA," + s[0] + b",1699400577561\n",
            b"NMEA," + s[1] + b",1699400577562\r\n",
            b"NMEA," + s[2] + b"\n",  # no time: the sentence alone
            b"NMEA," + bytes(bad_ck) + b",1699400577564\n",  # bad_checksum
            b"NMEA," + s[4] + b",16994x0577565\n",  # a time that is not digits: truncated
            s[5] + b",1699400577566\n",  # no prefix: truncated
            b"NMEX," + s[5] + b",1699400577566\n",  # another prefix: garbage + truncated
        ]
    )
    fixes, rep = parse_log_bytes(data, "phone.nmea")
    assert [round(t / 1e9) % 60 for t in fixes.t_ns.tolist()] == [0, 1, 2]
    assert rep.errors == {"bad_checksum": 1, "truncated": 3, "garbage_bytes": len(b"NMEX,")}
    assert rep.messages == {"GGA": 3}
    dec = StreamDecoder("phone.nmea", max_pending=None, date_fallback="epoch")
    recs = dec.feed(data) + dec.flush()
    assert len(recs) == 3 and dec.errors == Counter(rep.errors)


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("field", ["99999999999999999999", "9" * 400, "nan", "-1"])
def test_a_quality_beyond_int64_is_a_bad_field_without_a_cast_warning(field: str) -> None:
    """A GGA quality of 20 digits read as a float beyond int64: its sentence is rejected
    (bad_field) and no NaN or huge float is cast into an integer column on the way (numpy's
    "invalid value encountered in cast", met by the fuzzer)."""
    bad = nmea(f"GNGGA,120001.00,4134.49795459,N,09345.0,W,{field},10,0.9,1.0,M,0.0,M,,")
    fixes, rep = parse_log_bytes(gga("120000.00") + bad + gga("120002.00"), "q.log")
    assert fixes.quality.tolist() == [4, 4] and rep.errors == {"bad_field": 1}
