"""Fuzz target: the trial-file loader and the path files it reads (hypothesis, derandomized,
so CI is repeatable). Only the documented error (TrialError; PathFileError is one) may
escape: structured trials with wrong values of every type, byte-mutated trial files, and
byte-mutated path files of every format: three targets, each in the three tiers of
`fuzz_tests`."""

from __future__ import annotations

import atexit
import json
import math
import shutil
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import strategies as st

from navtest.errors import TrialError
from navtest.pathio import read_path_file
from navtest.trial import Trial, load_trial, parse_trial, valid_id
from tests.fuzz.fuzzing import fuzz_tests

GEOJSON = json.dumps(
    {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {"name": "A"},
                "geometry": {
                    "type": "LineString",
                    "coordinates": [[8.0, 47.0], [8.001, 47.0], [8.001, 47.001]],
                },
            },
            {
                "type": "Feature",
                "properties": {"name": "T3"},
                "geometry": {"type": "Point", "coordinates": [8.0, 47.0]},
            },
            {
                "type": "Feature",
                "properties": {"name": "F"},
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [[[8.0, 47.0], [8.001, 47.0], [8.001, 47.001], [8.0, 47.0]]],
                },
            },
        ],
    }
)
PATH_FILES = {
    "m.geojson": GEOJSON,
    "m.kml": '<?xml version="1.0"?><kml xmlns="http://www.opengis.net/kml/2.2"><Document><Placemark><name>L</name><LineString><coordinates>8,47,0 8.001,47,0 8.001,47.001,0</coordinates></LineString></Placemark><Placemark><name>P</name><Point><coordinates>8,47</coordinates></Point></Placemark></Document></kml>',
    "m.gpx": '<?xml version="1.0"?><gpx version="1.1" creator="t" xmlns="http://www.topografix.com/GPX/1/1"><trk><name>T</name><trkseg><trkpt lat="47.0" lon="8.0"/><trkpt lat="47.0" lon="8.001"/></trkseg></trk><wpt lat="47.0" lon="8.0"><name>W</name></wpt></gpx>',
    "m.plan": json.dumps(
        {
            "fileType": "Plan",
            "mission": {
                "items": [
                    {
                        "type": "SimpleItem",
                        "command": 16,
                        "frame": 3,
                        "params": [0, 0, 0, None, 47.0, 8.0, 10],
                    },
                    {
                        "type": "SimpleItem",
                        "command": 16,
                        "frame": 3,
                        "params": [0, 0, 0, None, 47.001, 8.0, 10],
                    },
                ]
            },
            "geoFence": {"polygons": []},
            "rallyPoints": {"points": []},
        }
    ),
    "m.waypoints": "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.0\t8.0\t0\t1\n1\t0\t3\t16\t0\t0\t0\t0\t47.001\t8.0\t10\t1\n2\t0\t3\t16\t0\t0\t0\t0\t47.001\t8.001\t10\t1\n",
    "m.csv": "name,lat,lon\nA,47.0,8.0\nA,47.0,8.001\nB,47.001,8.0\n",
}
AGO = {
    "Field.txt": "2026-March-28\n$FieldDir\nF\n$Offsets\n0,0\nConvergence\n0\nStartFix\n47.0,8.0\n",
    "TrackLines.txt": "$TrackLines\nAB 1\n0\n0.000,0.000\n0.000,100.000\n0.0\n2\nTrue\n0\n",
    "Boundary.txt": "$Boundary\nFalse\n3\n0,0,0\n10,0,0\n10,10,0\n",
}
TRIAL = """name = "fz"
origin = { lat_deg = 47.0, lon_deg = 8.0, h_m = 400.0 }
min_quality = "rtk_fixed"
ros_gbas_quality = "rtk_fixed"
[runs]
mode = "auto"
[[rover]]
id = "r1"
path = { file = "m.geojson", feature = "A", closed = false }
[[rover]]
id = "r2"
path = { file = "field", feature = "boundary", kind = "polygon" }
[[rover]]
id = "s1"
static = { file = "m.geojson", feature = "T3", capture_radius_m = 0.5 }
[[rover]]
id = "r3"
path = { kind = "polyline", vertices_m = [[0.0, 0.0], [10.0, 0.0]] }
"""


def _make_world() -> Path:
    """A directory with the seed trial and clean path files (`t.toml` references them
    beside itself), and `mut/`, where the mutated path files go: a mutated path file never
    reaches a later input, so every input is repeatable on its own."""
    d = Path(tempfile.mkdtemp(prefix="navtest-fuzz-trial-"))
    atexit.register(shutil.rmtree, d, True)
    for root in (d, d / "mut"):
        (root / "field").mkdir(parents=True)
        for name, text in PATH_FILES.items():
            (root / name).write_text(text)
        for name, text in AGO.items():
            (root / "field" / name).write_text(text)
    (d / "t.toml").write_text(TRIAL)
    assert isinstance(load_trial(d / "t.toml"), Trial)  # the seed itself is valid
    return d


WORLD = _make_world()


@pytest.fixture(scope="module")
def world() -> Path:
    return WORLD


def _one_line(e: Exception) -> None:
    """The CLI prints the error as one line: it must not hold a line break."""
    assert "\n" not in str(e) and "\r" not in str(e), repr(str(e))


def _check_trial(t: Trial) -> None:
    """A loaded trial holds only whole ids and finite numbers."""
    assert valid_id(t.name)
    for r in t.rovers:
        assert valid_id(r.id), r.id
        if r.static is not None:
            assert all(math.isfinite(v) for v in r.static.target_m)


# values of every TOML type, wrong ones included
_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(
        [
            "r1",
            "r1\n",
            " r1",
            "",
            "rtk_fixed",
            "polyline",
            "polygon",
            "line",
            "circle",
            "sine",
            "m.geojson",
            "field",
            "A",
            "T3",
            "\x00",
            "../t.toml",
        ]
    ),
)
_values = st.recursive(
    _scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(
            st.sampled_from(
                [
                    "kind",
                    "file",
                    "feature",
                    "closed",
                    "vertices_m",
                    "from_m",
                    "to_m",
                    "center_m",
                    "radius_m",
                    "lat_deg",
                    "lon_deg",
                    "target_m",
                    "id",
                    "x",
                ]
            ),
            inner,
            max_size=4,
        ),
    ),
    max_leaves=12,
)
_KEYS = [
    ("name",),
    ("origin",),
    ("origin", "lat_deg"),
    ("origin", "lon_deg"),
    ("min_quality",),
    ("bin_width_m",),
    ("ros_gbas_quality",),
    ("ros_fixed_max_std_m",),
    ("runs",),
    ("runs", "mode"),
    ("base",),
    ("rover",),
    ("rover", 0),
    ("rover", 0, "id"),
    ("rover", 0, "path"),
    ("rover", 0, "path", "file"),
    ("rover", 0, "path", "feature"),
    ("rover", 0, "path", "kind"),
    ("rover", 0, "path", "closed"),
    ("rover", 1, "path", "feature"),
    ("rover", 2, "static"),
    ("rover", 2, "static", "feature"),
    ("rover", 2, "static", "capture_radius_m"),
    ("rover", 3, "path", "vertices_m"),
    ("rover", 3, "path", "vertices_m", 1),
    ("rover", 3, "sim"),
    ("unknown",),
]


def _has(data: Any, k: Any) -> bool:
    if isinstance(data, dict):
        return k in data
    return isinstance(data, list) and isinstance(k, int) and k < len(data)


def _set(data: Any, key: tuple[Any, ...], value: Any) -> None:
    for k in key[:-1]:
        if not _has(data, k):
            return
        data = data[k]
    if isinstance(data, dict) or _has(data, key[-1]):
        data[key[-1]] = value


def trial_structured(edits: list[tuple[int, Any]]) -> None:
    """A parsed seed trial with values of every type set at its keys."""
    world = WORLD
    data = tomllib.loads(TRIAL)
    for i, v in edits:
        _set(data, _KEYS[i % len(_KEYS)], v)
    try:
        t = parse_trial(data, str(world / "t.toml"), world)
    except TrialError as e:
        _one_line(e)
        return
    _check_trial(t)


def _mutate(seed: bytes, ops: list[tuple[int, int, bytes]]) -> bytes:
    b = bytearray(seed)
    for kind, pos, chunk in ops:
        p = pos % (len(b) + 1)
        if kind == 0:
            b[p:p] = chunk
        elif kind == 1:
            del b[p : p + 1 + len(chunk)]
        elif b:
            b[p % len(b)] ^= chunk[0] if chunk else 0xFF
    return bytes(b)


_ops = st.lists(
    st.tuples(st.integers(0, 2), st.integers(0, 1 << 16), st.binary(max_size=6)), max_size=6
)


def trial_file(ops: list[tuple[int, int, bytes]]) -> None:
    """The seed trial file, byte-mutated, beside clean path files."""
    p = WORLD / "mut" / "t.toml"
    p.write_bytes(_mutate(TRIAL.encode(), ops))
    try:
        _check_trial(load_trial(p))
    except TrialError as e:
        _one_line(e)


_NAMES = [*PATH_FILES, *(f"field/{n}" for n in AGO)]


def path_file(which_ops: tuple[int, list[tuple[int, int, bytes]]]) -> None:
    """One path file of every format (an AgOpenGPS field is a directory), byte-mutated."""
    which, ops = which_ops
    name = _NAMES[which % len(_NAMES)]
    dst = WORLD / "mut" / name
    dst.write_bytes(_mutate((WORLD / name).read_bytes(), ops))
    try:
        read_path_file(dst.parent if name.startswith("field/") else dst)
    except TrialError as e:
        _one_line(e)
    finally:
        dst.write_bytes((WORLD / name).read_bytes())


_edits = st.lists(st.tuples(st.integers(0, 200), _values), min_size=1, max_size=4)
test_fuzz_trial_loader, test_fuzz_trial_loader_ci, test_fuzz_trial_loader_long = fuzz_tests(
    _edits, trial_structured
)
test_fuzz_trial_file, test_fuzz_trial_file_ci, test_fuzz_trial_file_long = fuzz_tests(
    _ops, trial_file
)
test_fuzz_path_file, test_fuzz_path_file_ci, test_fuzz_path_file_long = fuzz_tests(
    st.tuples(st.integers(0, 100), _ops), path_file
)


@pytest.mark.parametrize("bad", ["r1\n", "r1\r\n", "\nr1", "r 1", "r1\x00", "", "-r1", "r" * 65])
def test_ids_are_whole_matches(world: Path, bad: str) -> None:
    """Found by fuzzing: "r1\n" passed the id check (`$` matches before a final newline)
    and reached keys and the ACL. Every id check is a full match now."""
    from navtest.trial import ID_RE

    assert not valid_id(bad) and ID_RE.match(bad) is None
    data = tomllib.loads(TRIAL)
    data["rover"][3]["id"] = bad
    with pytest.raises(TrialError, match=r"rover\[3\]\.id"):
        parse_trial(data, "t.toml", world)
    data = tomllib.loads(TRIAL)
    data["name"] = bad
    with pytest.raises(TrialError, match="key 'name'"):
        parse_trial(data, "t.toml", world)


def test_numbers_beyond_float_range_are_trial_errors(world: Path) -> None:
    data = tomllib.loads(TRIAL)
    data["rover"][3]["path"]["vertices_m"][1] = [10**400, 0.0]
    with pytest.raises(TrialError, match="expected a finite number"):
        parse_trial(data, "t.toml", world)


@pytest.mark.parametrize("data", [b'<\x00?xml version="1.0"?><kml/>', b"<kml>\x00</kml>"])
def test_a_parser_message_with_a_line_break_is_one_line(tmp_path: Path, data: bytes) -> None:
    """Found by fuzzing (CI tier, path files): libxml2's message for a NUL byte holds a line
    break ("Invalid character: Char 0x0 out of allowed range\\n, line 1, ..."), and the
    error quoted it: the CLI's one-line error became two."""
    p = tmp_path / "m.kml"
    p.write_bytes(data)
    with pytest.raises(TrialError, match="invalid XML: Invalid character") as ei:
        read_path_file(p)
    _one_line(ei.value)
