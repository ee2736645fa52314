"""Input strategies of the receiver-log fuzz targets: text shaped like NMEA, CSV and TUM from
pieces that real and broken receivers write (and a few no receiver should), with right
checksums most of the time so that the field rules are what gets exercised."""

from __future__ import annotations

from hypothesis import strategies as st

from navtest.logio.nmea import xor_checksum

_CELLS = [
    b"",
    b"0",
    b"1",
    b"4",
    b"9",
    b"12",
    b"-1",
    b"120000.00",
    b"235959.99",
    b"250000",
    b"4134.49795459",
    b"09345.03431408",
    b"9100.0",
    b"18100.0",
    b"N",
    b"S",
    b"E",
    b"W",
    b"X",
    b"A",
    b"V",
    b"R",
    b"M",
    b"311226",
    b"290223",
    b"999999",
    b"1.2.3",
    b"-",
    b".",
    b"+.5",
    b"1e30",
    b"nan",
    b"inf",
    b"99999999999999999999999",
    b"1" * 30,
    b"*",
    b"$",
    b"\r",
    b"\x00",
    b"200000.0",
]
_TYPES = [b"GGA", b"RMC", b"VTG", b"GST", b"GSV", b"TXT", b"XYZ"]
_TALKERS = [b"GN", b"GP", b"P", b"", b"gn", b"G"]


@st.composite
def nmea_sentence(draw: st.DrawFn) -> bytes:
    """One sentence: a talker and type, up to 16 fields of pieces, mostly a right checksum."""
    addr = draw(st.sampled_from(_TALKERS)) + draw(st.sampled_from(_TYPES))
    fields = draw(st.lists(st.sampled_from(_CELLS), max_size=16))
    body = b",".join([addr, *fields])
    ck = xor_checksum(body)
    tail = draw(
        st.sampled_from([b"*%02X" % ck, b"*%02x" % ck, b"*%02X" % (ck ^ 1), b"", b"*", b"*1"])
    )
    return b"$" + body + tail


@st.composite
def nmea_text(draw: st.DrawFn) -> bytes:
    """Lines of sentences and junk, with assorted line ends."""
    out = []
    for _ in range(draw(st.integers(0, 25))):
        piece = draw(st.one_of(nmea_sentence(), st.binary(max_size=12)))
        out.append(piece + draw(st.sampled_from([b"\r\n", b"\n", b"", b"\r", b" \r\n"])))
    return b"".join(out)


_CSV_NAMES = ["t_s", "t_ns", "time", "lat", "lon", "h_m", "east_m", "north_m", "quality"]
_CSV_NAMES += ["sats", "hdop", "speed_mps", "speed_kmh", "course", "age", "seq", "junk"]
_CSV_CELLS = [c.decode("latin-1") for c in _CELLS] + [
    "2026-12-19T01:02:03Z",
    "99999-01-01",
    "rtk_fixed",
    "float",
    '"1,2"',
    "1e400",
    "-1e400",
    "41.76",
    "123.42",
    "1766000000.5",
]


@st.composite
def csv_text(draw: st.DrawFn) -> bytes:
    """A header of known and unknown column names, then rows of assorted cells."""
    names = draw(st.lists(st.sampled_from(_CSV_NAMES), min_size=1, max_size=8))
    sep = draw(st.sampled_from([",", ";", "\t"]))
    rows = [sep.join(names)]
    for _ in range(draw(st.integers(0, 12))):
        cells = draw(st.lists(st.sampled_from(_CSV_CELLS), max_size=len(names) + 1))
        rows.append(sep.join(cells))
    end = draw(st.sampled_from(["\n", "\r\n"]))
    return end.join(rows).encode("utf-8")


@st.composite
def tum_text(draw: st.DrawFn) -> bytes:
    """TUM-shaped lines (4 or 8 values), an optional lat/lon header, comments."""
    n_cols = draw(st.sampled_from([4, 8, 3]))
    lines = [draw(st.sampled_from(["", "# timestamp lat lon h", "# timestamp x y z"]))]
    for _ in range(draw(st.integers(0, 10))):
        vals = draw(
            st.lists(
                st.sampled_from(["0", "1.5", "-3", "1e300", "nan", "91", "200", "x", "1766000000"]),
                min_size=n_cols,
                max_size=n_cols,
            )
        )
        lines.append(" ".join(vals))
    return "\n".join(lines).encode("ascii")
