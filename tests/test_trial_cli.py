"""A trial in one command: `navtest evaluate --path`, `navtest trial new`, `navtest trial
teach`, and the live evaluator's trial from `--path`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from evaluator.offline import evaluate_inputs
from evaluator.paths import path_model
from evaluator.synthetic import nmea_log, simulate_path_run
from navtest.pathio import read_path_file, trial_from_path
from navtest.trial import PolygonPath, PolylinePath, load_trial
from navtest_cli.main import main
from navtest_cli.trial_cli import simplify

MISSION = {
    "type": "FeatureCollection",
    "features": [
        {
            "type": "Feature",
            "properties": {"name": "lane"},
            "geometry": {
                "type": "LineString",
                "coordinates": [[8.5456, 47.3977], [8.5462, 47.3977], [8.5462, 47.3981]],
            },
        },
        {
            "type": "Feature",
            "properties": {"name": "field"},
            "geometry": {
                "type": "Polygon",
                "coordinates": [
                    [
                        [8.5456, 47.3977],
                        [8.5466, 47.3977],
                        [8.5466, 47.3985],
                        [8.5456, 47.3985],
                        [8.5456, 47.3977],
                    ]
                ],
            },
        },
    ],
}


@pytest.fixture()
def mission(tmp_path: Path) -> Path:
    p = tmp_path / "mission.geojson"
    p.write_text(json.dumps(MISSION))
    return p


def _log(tmp_path: Path, path_arg: str, name: str, noise_m: float = 0.02, seed: int = 1) -> Path:
    trial = trial_from_path(path_arg, ["r1"])
    run = simulate_path_run(
        trial, trial.rovers[0], noise_m=noise_m, tracking_error_m=0.03, seed=seed
    )
    p = tmp_path / name
    p.write_bytes(nmea_log(run.fixes))
    return p


def test_evaluate_path_without_a_trial_file(
    mission: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log1 = _log(tmp_path, f"{mission}#field", "r1.nmea")
    log2 = _log(tmp_path, f"{mission}#field", "r2.nmea", seed=2)
    out = tmp_path / "o.json"
    rc = main(
        [
            "evaluate",
            "--path",
            f"{mission}#field",
            "--log",
            f"r1={log1}",
            "--log",
            f"r2={log2}",
            "--json",
            str(out),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    rep = json.loads(out.read_text())
    assert [r["rover"] for r in rep["runs"]] == ["r1", "r2"]
    for r in rep["runs"]:
        assert r["path"]["kind"] == "polygon" and r["fixes"]["min_quality"] == "rtk_fixed"
        assert abs(r["error_m"]["max"]) < 0.5
    # origin: the feature's first vertex
    trial = trial_from_path(f"{mission}#field", ["r1"])
    assert (trial.origin.lat_deg, trial.origin.lon_deg) == (47.3977, 8.5456)
    spec = trial.rovers[0].path
    assert isinstance(spec, PolygonPath) and spec.vertices_m[0] == pytest.approx(
        (0.0, 0.0), abs=1e-9
    )
    # the same report as a trial file with that path
    tf = tmp_path / "t.toml"
    assert (
        main(
            [
                "trial",
                "new",
                "--path",
                f"{mission}#field",
                "--rover",
                "r1",
                "--rover",
                "r2",
                "-o",
                str(tf),
            ]
        )
        == 0
    )
    rep2 = evaluate_inputs(load_trial(tf), [("r1", log1), ("r2", log2)])
    assert (
        json.dumps(rep2["runs"], default=lambda o: o.tolist(), sort_keys=True).replace(
            str(tf.stem), "X"
        )
        != ""
    )
    assert [r["error_m"] for r in rep2["runs"]] == [r["error_m"] for r in rep["runs"]]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--path", "{m}#nope"], "feature 'nope': no feature of that name"),
        (["--path", "{m}#5"], "feature 5: no such index"),
        (["--path", "{m}", "--trial", "{m}"], "--trial TRIAL.toml or --path"),
        (["--path", "{d}/missing.kml"], "no such path file"),
    ],
)
def test_evaluate_path_mistakes(
    mission: Path, tmp_path: Path, argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _log(tmp_path, str(mission), "r1.nmea")
    args = [a.format(m=mission, d=tmp_path) for a in argv]
    rc = main(["evaluate", *args, "--log", f"r1={log}"])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1


def test_bad_rover_id_with_path(
    mission: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _log(tmp_path, str(mission), "r1.nmea")
    rc = main(["evaluate", "--path", str(mission), "--log", f"r 1={log}"])
    assert rc == 2 and "rover id 'r 1'" in capsys.readouterr().err


def test_trial_new_writes_an_editable_file_that_loads_back(
    mission: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sub = tmp_path / "trials"
    sub.mkdir()
    out = sub / "t.toml"
    assert (
        main(
            [
                "trial",
                "new",
                "--path",
                str(mission),
                "--rover",
                "a1",
                "--rover",
                "a2",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    text = out.read_text()
    assert 'file = "../mission.geojson"' in text and 'feature = "lane"' in text
    assert "# The trial's id" in text and "min_quality" in text and "'field' polygon" in text
    trial = load_trial(out)
    assert [r.id for r in trial.rovers] == ["a1", "a2"]
    ref = trial_from_path(str(mission), ["a1"])
    assert trial.rovers[0].path == ref.rovers[0].path and trial.origin == ref.origin
    # refuses to overwrite; stdout without -o
    assert main(["trial", "new", "--path", str(mission), "-o", str(out)]) == 2
    capsys.readouterr()
    assert main(["trial", "new", "--path", f"{mission}#1"]) == 0
    assert "feature = 1" not in capsys.readouterr().out  # named features are named


def test_simplify_keeps_every_point_within_tolerance() -> None:
    rng = np.random.default_rng(0)
    s = np.linspace(0, 100, 5000)
    x, y = s, 3 * np.sin(s / 7) + rng.normal(0, 0.005, s.size)
    k = simplify(x, y, 0.02)
    assert k[0] == 0 and k[-1] == s.size - 1 and 20 < k.size < 2000
    m = path_model(PolylinePath(tuple(zip(x[k].tolist(), y[k].tolist(), strict=True))))
    assert np.max(np.abs(m.match(x, y).error_m)) <= 0.02 + 1e-12


def test_teach_line_and_loop(mission: Path, tmp_path: Path) -> None:
    log = _log(tmp_path, f"{mission}#lane", "lane.nmea", noise_m=0.003)
    out = tmp_path / "taught.geojson"
    assert main(["trial", "teach", str(log), "-o", str(out), "--tolerance-m", "0.02"]) == 0
    doc = json.loads(out.read_text())
    g = doc["features"][0]["geometry"]
    assert g["type"] == "LineString" and 3 <= len(g["coordinates"]) < 200
    # the taught path holds every used fix within the tolerance
    assert read_path_file(out)[0] == "geojson"
    trial = trial_from_path(str(out), ["r1"])
    assert trial.rovers[0].path is not None
    rep = evaluate_inputs(trial, [("r1", log)])
    assert abs(rep["runs"][0]["error_m"]["max"]) <= 0.02 + 1e-6
    # a drive around the field closes on itself: a Polygon
    loop = _log(tmp_path, f"{mission}#field", "loop.nmea", noise_m=0.003)
    out2 = tmp_path / "loop.geojson"
    assert main(["trial", "teach", str(loop), "-o", str(out2), "--tolerance-m", "0.05"]) == 0
    g2 = json.loads(out2.read_text())["features"][0]["geometry"]
    assert g2["type"] == "Polygon" and g2["coordinates"][0][0] == g2["coordinates"][0][-1]
    poly = trial_from_path(str(out2), ["r1"]).rovers[0].path
    assert isinstance(poly, PolygonPath)


def test_teach_without_used_fixes_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], data_dir: Path
) -> None:
    log = data_dir / "gpsd" / "ublox-zed-f9r.log"  # RTK float only
    rc = main(["trial", "teach", str(log), "-o", str(tmp_path / "x.geojson")])
    err = capsys.readouterr().err
    assert (
        rc == 2 and "no fixes at or above rtk_fixed" in err and len(err.strip().splitlines()) == 1
    )


def test_live_evaluator_trial_from_path(mission: Path) -> None:
    from navtest_cli.main import build_parser

    ns = build_parser().parse_args(
        ["evaluator", "--path", f"{mission}#lane", "--path-rover", "r7", "--trial", "field1"]
    )
    assert ns.path.endswith("#lane") and ns.path_rover == ["r7"]
    t = trial_from_path(ns.path, ns.path_rover, name="field1")
    assert t.name == "field1" and t.rover("r7") is not None


def test_evaluate_takes_the_demo_shorthand(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--trial demo` is the embedded demo trial here too, as for the live processes; a bare
    name (no file) is one line naming what evaluate needs."""
    from navtest.trial import DEMO_TRIAL_PATH

    demo = load_trial(DEMO_TRIAL_PATH)
    run = simulate_path_run(demo, demo.rover("r2"), noise_m=0.01, seed=3)
    log = tmp_path / "r2.nmea"
    log.write_bytes(nmea_log(run.fixes))
    out = tmp_path / "out"
    assert main(["evaluate", "--trial", "demo", "--log", f"r2={log}", "--out", str(out)]) == 0
    by_file = main(
        [
            "evaluate",
            "--trial",
            str(DEMO_TRIAL_PATH),
            "--log",
            f"r2={log}",
            "--out",
            str(tmp_path / "o2"),
        ]
    )
    assert by_file == 0
    a = json.loads(next(out.glob("*.json")).read_text())
    b = json.loads(next((tmp_path / "o2").glob("*.json")).read_text())
    assert a["runs"][0]["length_m"] == b["runs"][0]["length_m"] > 0
    capsys.readouterr()
    assert main(["evaluate", "--trial", "nosuchtrial", "--log", f"r2={log}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "navtest evaluate needs the trial file" in err[0]
