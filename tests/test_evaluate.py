"""`navtest evaluate` on the real captures and on synthetic logs of known truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evaluator.example import offline_example
from evaluator.offline import evaluate_inputs, parse_split
from evaluator.synthetic import T0_NS, nmea_log, simulate_path_run
from navtest.errors import ConfigError
from navtest.fixes import FixArray
from navtest.trial import load_trial
from navtest_cli.main import main

NMEA_RTK_TRIAL = """name = "real"
origin = { lat_deg = 41.574965, lon_deg = -93.750571, h_m = 240.0 }
min_quality = "rtk_fixed"
[[rover]]
id = "r1"
path = { kind = "line", from_m = [0.0, 0.0], to_m = [100.0, 0.0] }
[[rover]]
id = "s1"
static = { target_m = [0.0, 0.0] }
"""

LINE_TRIAL = """name = "syn"
origin = {{ lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }}
min_quality = "rtk_fixed"
bin_width_m = 0.1
{runs}
[[rover]]
id = "r2"
path = {{ kind = "line", from_m = [-60.0, -20.0], to_m = [0.0, -20.0] }}
"""


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture()
def real_trial(tmp_path: Path) -> Path:
    p = tmp_path / "real.toml"
    p.write_text(NMEA_RTK_TRIAL)
    return p


def test_nmea_rtk_quality_thresholds(
    real_trial: Path, data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = data_dir / "gpsd" / "nmea-rtk.log"
    out = tmp_path / "o.json"
    for mq, used in (("dgps", 122), ("single", 122), ("rtk_fixed", 18)):
        rc, stdout, _err = _cli(
            [
                "evaluate",
                "--trial",
                str(real_trial),
                "--log",
                f"r1={log}",
                "--json",
                str(out),
                "--min-quality",
                mq,
            ],
            capsys,
        )
        assert rc == 0
        rep = json.loads(out.read_text())
        run = rep["runs"][0]
        assert rep["schema"] == "navtest.report/1" and rep["trial"] == "real"
        assert run["fixes"]["total"] == 122
        assert run["fixes"]["used"] == used
        assert run["fixes"]["by_quality"]["dgps"] == 104
        assert run["fixes"]["by_quality"]["rtk_fixed"] == 18
        assert run["speed_source"] == "receiver"  # every RMC has a speed over ground
        assert len(run["distribution"]["edges_m"]) == 10
        assert len(run["distribution"]["probability"]) == 11
        assert sum(run["distribution"]["probability"]) == pytest.approx(1.0)
        assert rep["input"][0]["messages"]["GGA"] == 122
        assert "r1" in stdout and "line" in stdout


def test_every_real_capture_evaluates(real_trial: Path, data_dir: Path) -> None:
    trial = load_trial(real_trial)
    # receiver captures only: planned-path files (paths/) are not logs, and the ROS bags
    # (ros/) have tests of their own (test_rosbag.py)
    files = sorted(
        p
        for p in data_dir.rglob("*")
        if p.is_file()
        and p.name != "README.md"
        and p.relative_to(data_dir).parts[0] not in ("paths", "ros")
    )
    assert len(files) >= 20
    logs = [("r1", p) for p in files] + [("s1", p) for p in files[:3]]
    rep = evaluate_inputs(trial, logs, min_quality="single", series=False)
    text = json.dumps(rep, allow_nan=False)  # valid JSON: no NaN / Infinity anywhere
    assert "NaN" not in text
    assert len(rep["runs"]) == len(files) and len(rep["static"]) == 3
    by_name = {Path(i["source"]).name: i for i in rep["input"]}
    assert by_name["pygpsdata-nmeabadck.log"]["errors"].get("bad_checksum", 0) >= 1
    assert by_name["pygpsdata-MIXED-RTCM3BADCRC.log"]["errors"].get("bad_crc", 0) >= 1
    for run in rep["runs"]:
        if run["fixes"]["used"] < 2:
            assert run["error_m"]["en"] is None


def test_malformed_counts_on_stderr(
    real_trial: Path, data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = data_dir / "pynmeagps" / "pygpsdata-nmeabadck.log"
    rc, _out, err = _cli(
        [
            "evaluate",
            "--trial",
            str(real_trial),
            "--log",
            f"r1={bad}",
            "--json",
            str(tmp_path / "b.json"),
            "--min-quality",
            "single",
        ],
        capsys,
    )
    assert rc == 0
    assert "bad_checksum" in err and "pygpsdata-nmeabadck.log" in err
    rep = json.loads((tmp_path / "b.json").read_text())
    assert rep["input"][0]["errors"]["bad_checksum"] >= 1


def test_user_errors_are_one_line_exit_2(
    real_trial: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, _o, err = _cli(["evaluate", "--trial", str(real_trial), "--log", "nofile"], capsys)
    assert rc == 2 and "ROVER=FILE" in err
    rc, _o, err = _cli(
        ["evaluate", "--trial", str(real_trial), "--log", f"r1={tmp_path / 'missing.log'}"], capsys
    )
    assert rc == 2 and "missing.log" in err
    txt = tmp_path / "x.mcap"
    txt.write_text("not a recording")
    rc, _o, err = _cli(["evaluate", "--trial", str(real_trial), str(txt)], capsys)
    assert rc == 2 and "MCAP" in err
    with pytest.raises(ConfigError):
        parse_split("yesterday")


def _synthetic_log(tmp_path: Path, runs_line: str = "") -> tuple[Path, Path, Any]:
    trial_p = tmp_path / "syn.toml"
    trial_p.write_text(LINE_TRIAL.format(runs=runs_line))
    trial = load_trial(trial_p)
    rover = trial.rovers[0]
    parts = []
    truth = []
    for k in range(2):
        run = simulate_path_run(
            trial,
            rover,
            speed_mps=1.5,
            rate_hz=5.0,
            bias_m=0.25,
            t0_ns=T0_NS + k * 100 * 10**9,
            seed=k,
        )
        rest = run.fixes.take(np.zeros(20, dtype=np.int64))
        rest = FixArray(
            **{
                **rest.columns(),
                "t_ns": run.fixes.t_ns[0] - np.arange(20, 0, -1) * 200_000_000,
                "speed_mps": np.zeros(20),
            }
        )
        parts += [rest, run.fixes]
        truth.append(run)
    log = tmp_path / "r2.nmea"
    log.write_bytes(b"# synthetic\n" + nmea_log(FixArray.concat(parts)))
    return trial_p, log, truth


def test_synthetic_nmea_known_truth_and_splits(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trial_p, log, truth = _synthetic_log(tmp_path)
    out = tmp_path / "o.json"
    rc, _o, _e = _cli(
        ["evaluate", "--trial", str(trial_p), "--log", f"r2={log}", "--json", str(out)], capsys
    )
    assert rc == 0
    rep = json.loads(out.read_text())
    assert rep["split"] == "whole" and len(rep["runs"]) == 1
    run = rep["runs"][0]
    assert run["fixes"]["total"] == 2 * (20 + len(truth[0].fixes))
    assert run["distribution"]["bin_width_m"] == 0.1
    # held 0.25 m left (north) of the line: the paper's formula gives +0.25
    assert run["error_m"]["ex"] == pytest.approx(0.25, abs=1e-3)
    assert run["error_m"]["max"] == pytest.approx(0.25, abs=1e-3)
    # automatic split: two runs, each from the rest at the start to the line's end
    rc, _o, _e = _cli(
        [
            "evaluate",
            "--trial",
            str(trial_p),
            "--log",
            f"r2={log}",
            "--json",
            str(out),
            "--split",
            "auto",
        ],
        capsys,
    )
    rep = json.loads(out.read_text())
    assert [r["run"] for r in rep["runs"]] == [1, 2]
    for r, t in zip(rep["runs"], truth, strict=True):
        assert r["length_m"] == pytest.approx(60.0, abs=0.5)
        assert r["t_end_ns"] == int(t.fixes.t_ns[-1])
        assert r["speed_kmh"]["avg"] == pytest.approx(r["length_m"] / r["duration_s"] * 3.6)
    # time windows: the first trip only
    t0 = truth[0].fixes.t_ns[0] / 1e9
    rc, _o, _e = _cli(
        [
            "evaluate",
            "--trial",
            str(trial_p),
            "--log",
            f"r2={log}",
            "--json",
            str(out),
            "--split",
            f"{t0}/{t0 + 10}",
        ],
        capsys,
    )
    rep = json.loads(out.read_text())
    assert len(rep["runs"]) == 1 and rep["runs"][0]["fixes"]["total"] == 50


def test_trial_file_auto_mode_splits_and_out_dir(tmp_path: Path) -> None:
    trial_p, log, _truth = _synthetic_log(tmp_path, '[runs]\nmode = "auto"')
    out_dir = tmp_path / "report"
    p = subprocess.run(
        [
            str(Path(sys.executable).with_name("navtest")),
            "evaluate",
            "--trial",
            str(trial_p),
            "--log",
            f"r2={log}",
            "--out",
            str(out_dir),
            "--json",
            str(tmp_path / "o.json"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert p.returncode == 0, p.stderr
    rep = json.loads((out_dir / "report.json").read_text())
    assert len(rep["runs"]) == 2
    md = (out_dir / "report.md").read_text()
    assert "Curvature energy B_E" in md and "Probability" in md
    assert (out_dir / "r2-run1.png").stat().st_size > 10_000
    assert (out_dir / "r2-run2.png").is_file()


def test_offline_example(tmp_path: Path) -> None:
    rep = offline_example(tmp_path)
    kinds = sorted((r["path"] or {}).get("kind", "") for r in rep["runs"])
    assert kinds == ["circle", "line", "polygon", "sine"]
    assert len(rep["static"]) == 1 and rep["static"][0]["arrivals"] == 5
    poly = next(r for r in rep["runs"] if r["path"]["kind"] == "polygon")
    assert poly["error_m"]["ex"] > 0.3  # the simulated robot runs outside, as the paper's
    assert all(r["fixes"]["used"] < r["fixes"]["total"] for r in rep["runs"])  # float left out
    assert (tmp_path / "report.md").is_file()
    json.dumps(rep, allow_nan=False)


def test_recording_evaluates_like_its_logs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recording = pytest.importorskip("navtest.recording")
    from navtest import keys, schema

    trial_p, _log, truth = _synthetic_log(tmp_path)
    trial = load_trial(trial_p)
    fx = truth[0].fixes
    rec = tmp_path / "rec.mcap"
    w = recording.RecordingWriter(rec)
    for i in range(len(fx)):
        r = fx.record(i)
        msg = schema.Fix(
            rover="r2",
            seq=i,
            t_gnss_ns=r["t_ns"],
            t_pub_ns=r["t_ns"] + 1000,
            lat_deg=r["lat_deg"],
            lon_deg=r["lon_deg"],
            h_m=r["h_m"],
            quality=r["quality"],
            speed_mps=r["speed_mps"],
            course_deg=r["course_deg"],
        )
        w.write(
            keys.rover_fix(trial.name, "r2"),
            msg.encode(),
            msg_type="fix",
            log_time_ns=r["t_ns"] + 2000,
        )
    w.close()
    out = tmp_path / "rec.json"
    rc, _o, _e = _cli(["evaluate", "--trial", str(trial_p), str(rec), "--json", str(out)], capsys)
    assert rc == 0
    rep = json.loads(out.read_text())
    assert len(rep["runs"]) == 1
    run = rep["runs"][0]
    assert run["fixes"]["total"] == len(fx)
    assert run["error_m"]["ex"] == pytest.approx(0.25, abs=1e-3)


def test_time_plots_break_across_a_spell_below_quality(tmp_path: Path) -> None:
    """A run whose fixes drop below the quality threshold for 10 s: the series drawn over time
    break there (one NaN point in the gap) instead of a straight line across it."""
    from evaluator.report import _series, break_gaps

    trial_p = tmp_path / "syn.toml"
    trial_p.write_text(LINE_TRIAL.format(runs=""))
    trial = load_trial(trial_p)
    rover = trial.rovers[0]
    run = simulate_path_run(trial, rover, speed_mps=1.5, rate_hz=5.0, noise_m=0.01, seed=3)
    q = run.fixes.quality.copy()
    spell = slice(50, 100)  # fixes 50..99: 10 s at 5 Hz
    q[spell] = 5  # rtk_float, below the trial's rtk_fixed
    fixes = FixArray(**{**run.fixes.columns(), "quality": q})
    s = _series(fixes, rover, trial, trial.min_quality)
    t, e = break_gaps(s["t_s"], s["error_m"])
    assert int(np.isnan(e).sum()) == 1
    i = int(np.flatnonzero(np.isnan(e))[0])
    # the break lies between the last fix before the spell and the first after it
    assert t[i - 1] == pytest.approx(49 * 0.2) and t[i + 1] == pytest.approx(100 * 0.2)
    assert t[i - 1] < t[i] < t[i + 1]
    # the other points are the series as it was, in order
    assert np.array_equal(np.delete(e, i), np.asarray(s["error_m"]))
    # without the spell: no break
    s_all = _series(run.fixes, rover, trial, trial.min_quality)
    assert not np.isnan(break_gaps(s_all["t_s"], s_all["error_m"])[1]).any()


@given(
    st.lists(st.floats(0.01, 100.0), min_size=0, max_size=60),
    st.floats(-1e3, 1e3),
)
@settings(max_examples=200, deadline=None)
def test_break_gaps_keeps_every_point_and_breaks_only_long_gaps(
    steps: list[float], t0: float
) -> None:
    from evaluator.report_figures import _GAP_FACTOR, _GAP_MIN_S, break_gaps

    t = t0 + np.concatenate([[0.0], np.cumsum(steps)]) if steps else np.zeros(0)
    y = np.arange(t.size, dtype=np.float64)
    tb, yb = break_gaps(t, y)
    keep = ~np.isnan(yb)
    assert np.array_equal(tb[keep], t) and np.array_equal(yb[keep], y)
    assert np.all(np.diff(tb) >= 0)
    n_breaks = int((~keep).sum())
    if t.size >= 3:
        lim = max(_GAP_FACTOR * float(np.median(np.diff(t))), _GAP_MIN_S)
        assert n_breaks == int((np.diff(t) > lim).sum())
    else:
        assert n_breaks == 0
