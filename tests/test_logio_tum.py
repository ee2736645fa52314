"""TUM trajectories and CSV fixes (navtest.logio.tum, navtest.logio.reader)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navtest.errors import ParseError
from navtest.frame import LocalFrame, Origin
from navtest.logio import parse_log_bytes, parse_tum_bytes, read_log, read_tum, write_tum

FRAME = LocalFrame(Origin(41.76, 123.42, 40.0))


def test_write_read_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 1000
    t = 1.7e9 + np.cumsum(rng.uniform(0.01, 0.2, n))
    xyz = rng.normal(size=(n, 3)) * 123.456
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    p = tmp_path / "a.tum"
    write_tum(p, t, xyz, q)
    tr = read_tum(p)
    assert not tr.latlon
    assert np.array_equal(tr.t_s, t) and np.array_equal(tr.xyz_m, xyz)
    assert np.array_equal(tr.quat_xyzw, q)


def test_identity_quaternion_when_none_and_comments_anywhere(tmp_path: Path) -> None:
    p = tmp_path / "b.tum"
    write_tum(p, [1.0, 2.0], [[1, 2, 3], [4, 5, 6]])
    text = p.read_text().replace("\n2.0", "\n# a comment in the middle\n\n2.0")
    tr = parse_tum_bytes(text.encode())
    assert tr.quat_xyzw.tolist() == [[0, 0, 0, 1], [0, 0, 0, 1]]
    assert tr.xyz_m.tolist() == [[1, 2, 3], [4, 5, 6]]


def test_latlon_from_header_or_flag() -> None:
    body = b"100.0 41.76 123.42 40.0 0 0 0 1\n"
    assert parse_tum_bytes(b"# timestamp lat lon h qx qy qz qw\n" + body).latlon
    assert parse_tum_bytes(b"# timestamp latitude longitude height\n" + body).latlon
    assert not parse_tum_bytes(b"# timestamp x y z qx qy qz qw\n" + body).latlon
    assert parse_tum_bytes(body, latlon=True).latlon
    four = parse_tum_bytes(b"# timestamp lat lon h\n100.0 41.76 123.42 40.0\n")
    assert four.latlon and np.isnan(four.quat_xyzw).all()


@pytest.mark.parametrize(
    ("text", "reason", "line"),
    [
        (b"1 2 3 4 5 6 7 8\n2 2 3 4 5 6 7\n", "bad_columns", 2),
        (b"# h\n1 2 3 4 5 6 7 8\n\n2 2 x 4 5 6 7 8\n", "bad_field", 4),
        (b"1 2 3 4 5\n", "bad_columns", 1),
    ],
)
def test_bad_lines_are_named(text: bytes, reason: str, line: int) -> None:
    with pytest.raises(ParseError) as ei:
        parse_tum_bytes(text, "f.tum")
    assert ei.value.reason == reason and ei.value.line == line
    assert f"f.tum:{line}" in str(ei.value)


def test_tum_as_log_enu_through_frame_and_latlon(tmp_path: Path) -> None:
    p = tmp_path / "enu.tum"
    write_tum(p, [10.0, 11.0], [[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    fixes, rep = read_log(p, frame=FRAME)
    assert rep.format == "tum" and len(fixes) == 2 and rep.notes
    assert fixes.lat_deg[0] == pytest.approx(41.76) and fixes.lon_deg[0] == pytest.approx(123.42)
    e, n, _u = FRAME.to_enu(fixes.lat_deg, fixes.lon_deg, fixes.h_m)
    assert e[1] == pytest.approx(100.0, abs=1e-6) and n[1] == pytest.approx(0.0, abs=1e-6)
    assert fixes.t_ns.tolist() == [10_000_000_000, 11_000_000_000]
    assert fixes.quality.tolist() == [4, 4]
    with pytest.raises(ParseError, match="frame"):
        read_log(p)
    q = tmp_path / "ll.tum"
    write_tum(q, [1.0], [[41.7, 123.4, 5.0]], latlon=True)
    fx, _ = read_log(q)
    assert (fx.lat_deg[0], fx.lon_deg[0], fx.h_m[0]) == (41.7, 123.4, 5.0)


# --------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------


def test_csv_unix_seconds_iso_and_quality_names() -> None:
    data = (
        b"# exported\n"
        b"time,lat_deg,lon_deg,h_m,quality,speed_mps,course_deg,sats,extra\n"
        b"1700000000.5,41.76,123.42,40.0,rtk_fixed,1.5,90.0,20,x\n"
        b"2023-11-14T22:13:21.5Z,41.7601,123.42,40.1,5,1.4,,19,y\n"
        b"not-a-time,41.7,123.4,40,4,1,1,1,z\n"
        b"1700000002.5,41.7602,123.42,40.2,float,,,,\n"
    )
    fixes, rep = parse_log_bytes(data, "f.csv")
    assert rep.format == "csv" and len(fixes) == 3
    assert fixes.t_ns.tolist() == [
        1_700_000_000_500_000_000,
        1_700_000_001_500_000_000,
        1_700_000_002_500_000_000,
    ]
    assert fixes.quality.tolist() == [4, 5, 5]
    assert math.isnan(fixes.course_deg[1]) and fixes.sats.tolist() == [20, 19, -1]
    assert rep.errors == {"bad_row": 1}
    assert rep.error_examples[0].startswith("f.csv:5:")
    assert any("extra" in n for n in rep.notes)


def test_csv_enu_needs_frame_and_header_errors() -> None:
    data = b"t_s,east_m,north_m\n1.0,10.0,20.0\n"
    fixes, rep = parse_log_bytes(data, "e.csv", frame=FRAME)
    e, n, _ = FRAME.to_enu(fixes.lat_deg, fixes.lon_deg, fixes.h_m)
    assert e[0] == pytest.approx(10.0, abs=1e-6) and n[0] == pytest.approx(20.0, abs=1e-6)
    assert any("no solution type" in x for x in rep.notes)
    with pytest.raises(ParseError, match="frame"):
        parse_log_bytes(data, "e.csv")
    with pytest.raises(ParseError, match="no position"):
        parse_log_bytes(b"time,speed_mps,foo\n1,2,3\n", "p.csv")


def test_unreadable_file_is_a_source_error(tmp_path: Path) -> None:
    from navtest.errors import SourceError

    with pytest.raises(SourceError, match="cannot read"):
        read_log(tmp_path / "missing.log")
    with pytest.raises(SourceError, match="cannot read"):
        read_tum(tmp_path / "missing.tum")


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(*[st.floats(-1e7, 1e7, allow_nan=False, allow_infinity=False)] * 8),
        min_size=1,
        max_size=40,
    ),
    st.sampled_from(["{!r}", "{:.9f}", "{:.3e}", "{:.17g}"]),
    st.sampled_from([" ", "  ", "\t", " \t "]),
)
def test_every_tum_layout_parses_to_exact_floats(
    rows: list[tuple[float, ...]], fmt: str, sep: str
) -> None:
    """The single-space fast reader and the whitespace fallback give the floats Python's own
    float() gives, for any number format and separator (exact equality, as evo's loadtxt)."""
    text = "".join(sep.join(fmt.format(v) for v in r) + "\n" for r in rows)
    traj = parse_tum_bytes(text.encode("ascii"), "h.tum")
    want = np.array([[float(fmt.format(v)) for v in r] for r in rows])
    got = np.column_stack([traj.t_s, traj.xyz_m, traj.quat_xyzw])
    assert np.array_equal(got, want)
