"""Planned paths from mission, map and field files (navtest.pathio) and the trial keys that
use them. Every real file in ../shared/data/paths/ is loaded and its vertices compared with
the same file read here independently (plain json / xml.etree / text splitting)."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from evaluator.paths import path_model
from navtest.errors import TrialError
from navtest.frame import LocalFrame, Origin
from navtest.pathio import PathFileError, path_spec, read_path_file, static_target
from navtest.trial import LinePath, PolygonPath, PolylinePath, load_trial
from navtest_cli.main import main

LatLon = list[tuple[float, float]]


# --------------------------------------------------------------- independent readers


def _geojson_truth(p: Path) -> list[LatLon]:
    doc = json.loads(p.read_text())
    feats = doc["features"] if doc["type"] == "FeatureCollection" else [doc]
    out: list[LatLon] = []
    for f in feats:
        g = f["geometry"] if f["type"] == "Feature" else f
        c = g["coordinates"]
        if g["type"] == "LineString":
            out.append([(q[1], q[0]) for q in c])
        elif g["type"] == "Polygon":
            out.append([(q[1], q[0]) for q in c[0]])
        elif g["type"] == "Point":
            out.append([(c[1], c[0])])
    return out


def _kml_truth(p: Path) -> list[LatLon]:
    root = ET.parse(p).getroot()
    out: list[LatLon] = []
    for pm in (e for e in root.iter() if e.tag.split("}")[-1] == "Placemark"):
        for el in pm.iter():
            tag = el.tag.split("}")[-1]
            if tag == "coordinates" and "innerBoundaryIs" not in _ancestors(pm, el):
                pts = [t.split(",") for t in (el.text or "").split()]
                out.append([(float(a[1]), float(a[0])) for a in pts])
            elif tag == "Track":
                pts = [c.text.split() for c in el if c.tag.endswith("}coord") and c.text]
                out.append([(float(a[1]), float(a[0])) for a in pts])
    return out


def _ancestors(root: ET.Element, target: ET.Element) -> list[str]:
    parents = {c: p for p in root.iter() for c in p}
    names = []
    while target in parents:
        target = parents[target]
        names.append(target.tag.split("}")[-1])
    return names


def _gpx_truth(p: Path) -> list[LatLon]:
    root = ET.parse(p).getroot()
    ns = root.tag.split("}")[0] + "}"
    out: list[LatLon] = []
    for seg in root.iter(ns + "trkseg"):
        pts = [(float(q.get("lat", "")), float(q.get("lon", ""))) for q in seg.iter(ns + "trkpt")]
        if pts:
            out.append(pts)
    for rte in root.iter(ns + "rte"):
        pts = [(float(q.get("lat", "")), float(q.get("lon", ""))) for q in rte.iter(ns + "rtept")]
        if pts:
            out.append(pts)
    out += [[(float(w.get("lat", "")), float(w.get("lon", "")))] for w in root.iter(ns + "wpt")]
    return out


def _plan_truth(p: Path) -> list[LatLon]:
    doc = json.loads(p.read_text())
    pts: LatLon = []

    def walk(items: list[dict]) -> None:  # type: ignore[type-arg]
        for it in items:
            if it["type"] == "ComplexItem":
                if "TransectStyleComplexItem" in it:
                    walk(it["TransectStyleComplexItem"]["Items"])
                else:
                    ring = [(a, b) for a, b in it["polygon"]]
                    pts.extend([*ring, ring[0]])
            elif (
                it["frame"] != 2
                and it["command"] in (16, 17, 18, 19, 21, 22, 82)
                and any(it["params"][4:6])
            ):
                pts.append((it["params"][4], it["params"][5]))

    walk(doc["mission"]["items"])
    return [pts]


def _wpl_truth(p: Path) -> list[LatLon]:
    rows = [ln.split("\t") for ln in p.read_text().splitlines()[1:] if ln.strip()]
    return [
        [
            (float(r[8]), float(r[9]))
            for r in rows
            if r[0] != "0"
            and r[3] in ("16", "17", "18", "19", "21", "22", "82")
            and float(r[8]) != 0.0
        ]
    ]


def _agopengps_truth(folder: Path) -> list[list[tuple[float, float]]]:
    """(easting, northing) as written in TrackLines.txt / Boundary.txt."""
    out: list[list[tuple[float, float]]] = []
    tl = (folder / "TrackLines.txt").read_text().splitlines()
    i = 1
    while i < len(tl):
        n = int(tl[i + 7])
        pts = tl[i + 8 : i + 8 + n] if int(tl[i + 5]) != 2 and n >= 2 else tl[i + 2 : i + 4]
        out.append([(float(a.split(",")[0]), float(a.split(",")[1])) for a in pts])
        i += 8 + n
    bd = (folder / "Boundary.txt").read_text().splitlines()
    n = int(bd[2])
    out.append([(float(a.split(",")[0]), float(a.split(",")[1])) for a in bd[3 : 3 + n]])
    return out


TRUTH = {
    "geojson": _geojson_truth,
    "kml": _kml_truth,
    "gpx": _gpx_truth,
    "qgc_plan": _plan_truth,
    "qgc_wpl": _wpl_truth,
}


def _real_files(data: Path) -> list[Path]:
    return sorted(
        p
        for d in ("geojson", "kml", "gpx", "qgc_plan", "qgc_wpl")
        for p in (data / "paths" / d).iterdir()
    )


def test_every_real_path_file_loads_as_read_independently(data_dir: Path) -> None:
    files = _real_files(data_dir)
    assert len(files) >= 20
    for p in files:
        fmt, feats = read_path_file(p)
        assert fmt == p.parent.name, p
        truth = TRUTH[fmt](p)
        got = [list(zip(f.lat_deg.tolist(), f.lon_deg.tolist(), strict=True)) for f in feats]
        assert len(got) == len(truth), (p, len(got), len(truth))
        for g, t in zip(got, truth, strict=True):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(t), err_msg=str(p))


def test_agopengps_fields_load_in_its_own_local_plane(data_dir: Path) -> None:
    for folder in sorted((data_dir / "paths" / "agopengps").iterdir()):
        fmt, feats = read_path_file(folder)
        assert fmt == "agopengps"
        # the same folder through one of its files
        assert read_path_file(folder / "Field.txt")[0] == "agopengps"
        truth = _agopengps_truth(folder)
        assert len(feats) == len(truth)
        text = (folder / "Field.txt").read_text().splitlines()
        sf = text[text.index("StartFix") + 1].split(",")
        lat0, lon0 = (
            (float(sf[0]), float(sf[1]))
            if len(sf) == 2
            else (float(f"{sf[0]}.{sf[1]}"), float(f"{sf[2]}.{sf[3]}"))
        )
        r0 = math.radians(lat0)
        m_lat = (
            111132.92
            - 559.82 * math.cos(2 * r0)
            + 1.175 * math.cos(4 * r0)
            - 0.0023 * math.cos(6 * r0)
        )
        for f, t in zip(feats, truth, strict=True):
            # back to AgOpenGPS's local metres by its ConvertWGS84ToLocal
            r = np.radians(f.lat_deg)
            m_lon = 111412.84 * np.cos(r) - 93.5 * np.cos(3 * r) + 0.118 * np.cos(5 * r)
            north = (f.lat_deg - lat0) * m_lat
            east = (f.lon_deg - lon0) * m_lon
            np.testing.assert_allclose(np.c_[east, north], np.asarray(t), atol=1e-6)
            # and within a few cm of the trial's own ENU frame at StartFix (a field is small)
            e, n, _u = LocalFrame(Origin(lat0, lon0)).to_enu(f.lat_deg, f.lon_deg)
            np.testing.assert_allclose(np.c_[e, n], np.asarray(t), atol=0.05)
    user = read_path_file(data_dir / "paths" / "agopengps" / "agopenweb_UserField")[1]
    assert user[0].ab_line and user[1].geometry == "polygon" and len(user[1].lat_deg) == 260


def test_real_files_become_paths(data_dir: Path) -> None:
    d = data_dir / "paths"
    fr = LocalFrame(Origin(47.3977, 8.5456))
    plan = path_spec(d / "qgc_plan" / "mavsdk_qgroundcontrol_sample_with_survey.plan", fr)
    assert isinstance(plan, PolylinePath) and len(plan.vertices_m) == 8 and not plan.closed
    ab = path_spec(
        d / "agopengps" / "agopenweb_TestField",
        LocalFrame(Origin(42.0308, -93.6319)),
        feature="AB_0.0 Test",
    )
    assert isinstance(ab, LinePath)
    assert ab.from_m == pytest.approx((6.0, 0.0), abs=0.01) and ab.to_m[1] == pytest.approx(
        100.0, abs=0.01
    )
    bnd = path_spec(
        d / "agopengps" / "agopenweb_TestField",
        LocalFrame(Origin(42.0308, -93.6319)),
        feature="boundary",
    )
    assert isinstance(bnd, PolygonPath) and len(bnd.vertices_m) == 4
    # the boundary as an open polyline, and a loop closing on itself
    op = path_spec(
        d / "agopengps" / "agopenweb_TestField",
        LocalFrame(Origin(42.0308, -93.6319)),
        feature=1,
        closed=False,
    )
    assert isinstance(op, PolylinePath) and not op.closed
    kml = path_spec(d / "kml" / "togeojson_polygon.kml", LocalFrame(Origin(37.42, -122.08)))
    assert isinstance(kml, PolygonPath) and len(kml.vertices_m) == 4  # closing vertex dropped
    route = path_spec(d / "geojson" / "turf_along_route.geojson", LocalFrame(Origin(36.98, -79.25)))
    assert isinstance(route, PolylinePath) and len(route.vertices_m) > 4000
    t = static_target(d / "gpx" / "togeojson_blue_hills.gpx", LocalFrame(Origin(42.21, -71.11)))
    assert all(math.isfinite(v) for v in t)


def test_real_one_vertex_mission_is_a_clear_error(data_dir: Path) -> None:
    p = (
        data_dir
        / "paths"
        / "qgc_wpl"
        / "ardupilot_rover_PolyFenceObjectAvoidance_rover-path-planning-mission.txt"
    )
    with pytest.raises(PathFileError, match=r"feature 'mission': fewer than two distinct vertices"):
        path_spec(p, LocalFrame(Origin(40.07, -105.23)))


def _write(tmp: Path, name: str, text: str) -> Path:
    p = tmp / name
    p.write_text(text)
    return p


def _line_geojson(coords: list[list[float]], name: str = "A") -> str:
    return json.dumps(
        {
            "type": "FeatureCollection",
            "features": [
                {
                    "type": "Feature",
                    "properties": {"name": name},
                    "geometry": {"type": "LineString", "coordinates": coords},
                },
                {
                    "type": "Feature",
                    "properties": {"name": "T3"},
                    "geometry": {"type": "Point", "coordinates": coords[0]},
                },
            ],
        }
    )


def test_antimeridian_and_far_paths_keep_their_shape(tmp_path: Path) -> None:
    # 0.002 deg of longitude across 180 at latitude -17 (Fiji): ~213 m, not half the Earth
    p = _write(
        tmp_path,
        "am.geojson",
        _line_geojson([[179.999, -17.0], [-179.999, -17.0], [-179.998, -17.001]]),
    )
    spec = path_spec(p, LocalFrame(Origin(-17.0, 179.9995)))
    assert isinstance(spec, PolylinePath)
    m = path_model(spec)
    assert 300 < m.length_m < 400
    # 30 km from the trial origin: fixes on the path's vertices match it within a millimetre
    q = _write(
        tmp_path, "far.geojson", _line_geojson([[8.9, 47.6], [8.9005, 47.6], [8.9005, 47.6005]])
    )
    fr = LocalFrame(Origin(47.4, 8.6))
    far = path_spec(q, fr)
    fm = path_model(far)
    e, n, _u = fr.to_enu([47.6, 47.6, 47.60025], [8.90025, 8.9005, 8.9005])
    assert np.max(np.abs(fm.match(e, n).error_m)) < 1e-3
    assert fm.length_m == pytest.approx(37.7 + 55.6, abs=0.5)


TRIAL = """name = "byo"
origin = {{ lat_deg = 47.0, lon_deg = 8.0 }}
[[rover]]
id = "r1"
path = {path}
[[rover]]
id = "s1"
static = {static}
"""


def test_trial_path_and_static_from_files(tmp_path: Path) -> None:
    sub = tmp_path / "maps"
    sub.mkdir()
    _write(
        sub, "m.geojson", _line_geojson([[8.0, 47.0], [8.001, 47.0], [8.001, 47.001], [8.0, 47.0]])
    )
    t = _write(
        tmp_path,
        "t.toml",
        TRIAL.format(
            path='{ file = "maps/m.geojson", feature = "A" }',
            static='{ file = "maps/m.geojson", feature = "T3", capture_radius_m = 0.5 }',
        ),
    )
    trial = load_trial(t)
    r1 = trial.rovers[0].path
    assert isinstance(r1, PolylinePath) and r1.closed and len(r1.vertices_m) == 3
    s = trial.rovers[1].static
    assert (
        s is not None
        and s.capture_radius_m == 0.5
        and s.target_m == pytest.approx((0.0, 0.0), abs=1e-6)
    )
    t2 = _write(
        tmp_path,
        "t2.toml",
        TRIAL.format(
            path='{ file = "maps/m.geojson", feature = 0, kind = "line" }',
            static='{ file = "maps/m.geojson" }',
        ),
    )
    r1b = load_trial(t2).rovers[0].path
    assert isinstance(r1b, LinePath)


@pytest.mark.parametrize(
    ("path", "needle"),
    [
        (
            '{ file = "nope.geojson" }',
            r"key 'rover\[0\].path.file': .*nope.geojson: no such path file",
        ),
        (
            '{ file = "m.geojson", feature = "B" }',
            r"feature 'B': no feature of that name; features: 'A' \(line\), 'T3' \(point\)",
        ),
        ('{ file = "m.geojson", feature = 7 }', r"feature 7: no such index"),
        (
            '{ file = "m.geojson", feature = "T3" }',
            r"feature 'T3': is a point, expected a line or polygon",
        ),
        (
            '{ file = "m.geojson", kind = "circle" }',
            r"key 'rover\[0\].path.kind': expected one of line \| polyline \| polygon",
        ),
        (
            '{ file = "m.geojson", closed = "yes" }',
            r"key 'rover\[0\].path.closed': expected true or false",
        ),
        ('{ file = "m.geojson", color = 1 }', r"key 'rover\[0\].path.color': unknown key"),
        (
            '{ file = "same.geojson" }',
            r"same.geojson: feature 'A': fewer than two distinct vertices",
        ),
        ('{ file = "pts.geojson" }', r"pts.geojson: no usable geometry: no line or polygon"),
        ('{ file = "bad.json" }', r"bad.json: invalid JSON"),
        ('{ file = "t.toml" }', r"t.toml: not a path file"),
    ],
)
def test_path_file_mistakes_are_one_line_exit_2(
    tmp_path: Path, path: str, needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    _write(tmp_path, "m.geojson", _line_geojson([[8.0, 47.0], [8.001, 47.0]]))
    _write(tmp_path, "same.geojson", _line_geojson([[8.0, 47.0], [8.0, 47.0]]))
    _write(tmp_path, "pts.geojson", json.dumps({"type": "Point", "coordinates": [8.0, 47.0]}))
    _write(tmp_path, "bad.json", "{ not json")
    t = _write(tmp_path, "t.toml", TRIAL.format(path=path, static="{ target_m = [0.0, 0.0] }"))
    with pytest.raises(TrialError, match=needle):
        load_trial(t)
    log = _write(tmp_path, "r1.nmea", "")
    rc = main(["evaluate", "--trial", str(t), "--log", f"r1={log}"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert str(t) in err


def test_malformed_format_files_name_the_problem(tmp_path: Path) -> None:
    cases = {
        "a.kml": "<kml><Placemark><name>x</name><LineString><coordinates>8,47 8,abc</coordinates></LineString></Placemark></kml>",
        "b.gpx": "<gpx><trk><trkseg><trkpt lat='95' lon='8'/></trkseg></trk></gpx>",
        "c.plan": json.dumps({"fileType": "Plan", "mission": {"items": 3}}),
        "d.waypoints": "QGC WPL 110\n0\t1\t0\t16\n",
        "e.csv": "lat,lon\n47.0,8.0\n47.0,east\n",
        "f.kml": "<kml><Placemark>",
        "g.geojson": json.dumps({"type": "LineString", "coordinates": [[8.0, 47.0], [8.0, "x"]]}),
    }
    for name, text in cases.items():
        p = _write(tmp_path, name, text)
        with pytest.raises(PathFileError) as ei:
            read_path_file(p)
        msg = str(ei.value)
        assert name in msg and "\n" not in msg.strip(), msg


def test_csv_and_wpl_paths(tmp_path: Path) -> None:
    c = _write(
        tmp_path,
        "v.csv",
        "# planned\nname;latitude;longitude\nA;47.0;8.0\nA;47.0;8.001\nB;47.001;8.0\n",
    )
    fmt, feats = read_path_file(c)
    assert fmt == "csv" and [f.name for f in feats] == ["A", "B"] and feats[1].geometry == "point"
    w = _write(
        tmp_path,
        "m.waypoints",
        "QGC WPL 110\r\n0\t1\t0\t16\t0\t0\t0\t0\t47.0\t8.0\t500\t1\r\n"
        "1\t0\t3\t16\t0\t0\t0\t0\t47.001\t8.0\t10\t1\r\n2\t0\t3\t178\t0\t2\t0\t0\t0\t0\t0\t1\r\n"
        "3\t0\t3\t16\t0\t0\t0\t0\t47.001\t8.001\t10\t1\r\n",
    )
    fmt, feats = read_path_file(w)
    assert fmt == "qgc_wpl" and feats[0].lat_deg.tolist() == [47.001, 47.001]
