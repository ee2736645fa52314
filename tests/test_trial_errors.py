"""Trial files with every kind of mistake: one line naming the file, the key and what is
expected (the fix), exit code 2, never a traceback (`navtest evaluate --trial`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from navtest_cli.main import main

GOOD = """name = "t1"
origin = { lat_deg = 47.0, lon_deg = 8.0 }
[[rover]]
id = "r1"
path = { kind = "line", from_m = [0.0, 0.0], to_m = [10.0, 0.0] }
"""

CASES = [
    ('name = "t1"\norigin = { lat_deg = 47.0, lon_deg = 8.0 \n', "invalid TOML", "t.toml"),
    (GOOD.replace('name = "t1"', 'name = "t 1"'), "key 'name'", "expected letters"),
    (GOOD.replace('name = "t1"\n', ""), "key 'name'", "missing required key"),
    ("colour = 3\n" + GOOD, "key 'colour'", "unknown key; expected one of"),
    (GOOD.replace("lat_deg = 47.0", "lat_deg = 97.0"), "key 'origin.lat_deg'", "expected -90..90"),
    (
        GOOD.replace("lat_deg = 47.0", 'lat_deg = "47"'),
        "key 'origin.lat_deg'",
        "expected a finite number",
    ),
    (
        GOOD.replace("lat_deg = 47.0", "lat_deg = nan"),
        "key 'origin.lat_deg'",
        "expected a finite number",
    ),
    (
        GOOD.replace("lat_deg = 47.0", "lat_deg = 1" + "0" * 400),
        "key 'origin.lat_deg'",
        "expected a finite number",
    ),
    ('min_quality = "best"\n' + GOOD, "key 'min_quality'", "expected one of rtk_fixed"),
    (GOOD.replace('id = "r1"', 'id = "r1\\n"'), "key 'rover[0].id'", "expected letters"),
    (GOOD + GOOD[GOOD.index("[[rover]]") :], "key 'rover[1].id'", "duplicate rover id"),
    (
        GOOD.replace('kind = "line"', 'kind = "spiral"'),
        "key 'rover[0].path.kind'",
        "expected one of",
    ),
    (
        GOOD.replace("to_m = [10.0, 0.0]", "to_m = [0.0, 0.0]"),
        "key 'rover[0].path.to_m'",
        "two distinct points",
    ),
    (
        GOOD.replace("to_m = [10.0, 0.0]", "to_m = [10.0]"),
        "key 'rover[0].path.to_m'",
        "expected [east_m, north_m]",
    ),
    (
        GOOD.replace("path = {", "static = { target_m = [0.0, 0.0] }\npath = {"),
        "key 'rover[0]'",
        "exactly one of 'path' or 'static'",
    ),
    ("ros_gbas_quality = 4\n" + GOOD, "key 'ros_gbas_quality'", "expected a string"),
    ("ros_fixed_max_std_m = -1.0\n" + GOOD, "key 'ros_fixed_max_std_m'", "expected a number > 0"),
    (GOOD + '[runs]\nmode = "sometimes"\n', "key 'runs.mode'", "expected one of auto"),
    (
        GOOD.replace(
            'path = { kind = "line", from_m = [0.0, 0.0], to_m = [10.0, 0.0] }',
            'path = { file = "" }',
        ),
        "key 'rover[0].path.file'",
        "expected a file name",
    ),
    (
        GOOD.replace(
            'path = { kind = "line", from_m = [0.0, 0.0], to_m = [10.0, 0.0] }',
            'path = { file = "p.geojson", feature = true }',
        ),
        "key 'rover[0].path.feature'",
        "expected a feature name or a 0-based index",
    ),
    (
        GOOD.replace(
            'path = { kind = "line", from_m = [0.0, 0.0], to_m = [10.0, 0.0] }',
            'path = { file = "p.geojson", feature = -1 }',
        ),
        "key 'rover[0].path.feature'",
        "expected an index >= 0",
    ),
    (
        GOOD.replace(
            'path = { kind = "line", from_m = [0.0, 0.0], to_m = [10.0, 0.0] }',
            'static = { file = "p.geojson", target_m = [0, 0] }',
        ),
        "key 'rover[0].static.target_m'",
        "unknown key",
    ),
    (
        GOOD.replace(
            'path = { kind = "line", from_m = [0.0, 0.0], to_m = [10.0, 0.0] }',
            'static = { file = "p.geojson" }',
        ),
        "key 'rover[0].static.file'",
        "no point",
    ),
    ("\xff\xfe", "not UTF-8", "t.toml"),
]


@pytest.mark.parametrize(("text", "key", "fix"), CASES)
def test_trial_mistake_is_one_line_exit_2(
    tmp_path: Path, text: str, key: str, fix: str, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "p.geojson").write_text(
        '{"type": "LineString", "coordinates": [[8.0, 47.0], [8.001, 47.0]]}'
    )
    t = tmp_path / "t.toml"
    if text == "\xff\xfe":
        t.write_bytes(b"\xff\xfe")
    else:
        t.write_text(text)
    log = tmp_path / "r1.nmea"
    log.write_text("")
    rc = main(["evaluate", "--trial", str(t), "--log", f"r1={log}"])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert str(t) in lines[0] and key in lines[0] and fix in lines[0], lines[0]
