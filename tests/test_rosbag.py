"""ROS bags as logs (navtest.logio.rosbag): bags written here with `rosbags` (ROS 2 sqlite3
and MCAP, ROS 1), a Foxglove LocationFix MCAP, and the real Husky bag in ../shared/data/ros/.
A NavSatFix bag evaluates to the same report as the same fixes in NMEA."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from evaluator.offline import evaluate_inputs
from evaluator.synthetic import nmea_log, simulate_path_run
from navtest.errors import ParseError
from navtest.fixes import FixArray
from navtest.logio import read_log
from navtest.logio.rosbag import is_bag, read_bag
from navtest.trial import RosOptions, load_trial
from navtest_cli.main import main

TRIAL = """name = "bag"
origin = { lat_deg = 47.3977, lon_deg = 8.5456, h_m = 400.0 }
min_quality = "rtk_fixed"
ros_gbas_quality = "rtk_fixed"
[[rover]]
id = "r1"
path = { kind = "polyline", vertices_m = [[0.0, 0.0], [40.0, 0.0], [40.0, 30.0], [0.0, 30.0]] }
"""

NAVSAT = "sensor_msgs/msg/NavSatFix"


def _msgs(
    ts: Any, fixes: FixArray, status: int = 2, cov: float = 0.0004, ros1: bool = False
) -> list[tuple[int, Any]]:
    T = ts.types
    seq = {"seq": 0} if ros1 else {}
    out = []
    for i in range(len(fixes)):
        t = int(fixes.t_ns[i])
        out.append(
            (
                t + 5_000_000,  # received 5 ms after the stamp: the stamp must win
                T[NAVSAT](
                    header=T["std_msgs/msg/Header"](
                        stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
                        frame_id="gps",
                        **seq,
                    ),
                    status=T["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
                    latitude=float(fixes.lat_deg[i]),
                    longitude=float(fixes.lon_deg[i]),
                    altitude=float(fixes.h_m[i]),
                    position_covariance=np.array([cov, 0, 0, 0, cov, 0, 0, 0, 4 * cov]),
                    position_covariance_type=2,
                ),
            )
        )
    return out


def write_ros2(
    path: Path,
    fixes: FixArray,
    *,
    mcap: bool = False,
    topics: tuple[str, ...] = ("/fix",),
    **kw: Any,
) -> Path:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        for topic in topics:
            conn = w.add_connection(topic, NAVSAT, typestore=ts)
            for recv, msg in _msgs(ts, fixes, **kw):
                w.write(conn, recv, ts.serialize_cdr(msg, NAVSAT))
    return path


def write_ros1(path: Path, fixes: FixArray) -> Path:
    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer1(path) as w:
        conn = w.add_connection("/gps/fix", NAVSAT, typestore=ts)
        for recv, msg in _msgs(ts, fixes, ros1=True):
            w.write(conn, recv, ts.serialize_ros1(msg, NAVSAT))
    return path


@pytest.fixture()
def drive(tmp_path: Path) -> tuple[Path, Path, FixArray]:
    """(trial file, NMEA log, the fixes as read back from that NMEA)."""
    trial_p = tmp_path / "t.toml"
    trial_p.write_text(TRIAL)
    trial = load_trial(trial_p)
    run = simulate_path_run(
        trial,
        trial.rovers[0],
        rate_hz=5.0,
        noise_m=0.02,
        tracking_error_m=0.05,
        receiver_speed=False,
        receiver_course=False,
        seed=3,
    )
    nmea = tmp_path / "r1.nmea"
    nmea.write_bytes(nmea_log(run.fixes))
    fixes, _rep = read_log(nmea)
    return trial_p, nmea, fixes


def _runs(rep: dict[str, Any]) -> str:
    """The runs as JSON text (NaN compares equal as text), without the input's file name."""
    runs = [{k: v for k, v in r.items() if k != "source"} for r in rep["runs"]]
    return json.dumps(runs, default=lambda o: o.tolist(), sort_keys=True)


def test_navsatfix_bags_report_as_the_same_fixes_in_nmea(
    drive: tuple[Path, Path, FixArray], tmp_path: Path
) -> None:
    trial_p, nmea, fixes = drive
    trial = load_trial(trial_p)
    ref = evaluate_inputs(trial, [("r1", nmea)])
    assert ref["runs"][0]["fixes"]["used"] == len(fixes) > 50
    bags = [
        write_ros2(tmp_path / "ros2_sqlite", fixes),
        write_ros2(tmp_path / "ros2_mcap", fixes, mcap=True),
        write_ros1(tmp_path / "drive.bag", fixes),
    ]
    # one .mcap file of a ROS 2 bag, without its folder's metadata.yaml
    single = next((tmp_path / "ros2_mcap").glob("*.mcap"))
    bags.append(single)
    for bag in bags:
        assert is_bag(bag), bag
        got, _rep = read_bag(bag, options=trial.ros)
        np.testing.assert_array_equal(got.t_ns, fixes.t_ns)
        np.testing.assert_array_equal(got.lat_deg, fixes.lat_deg)
        np.testing.assert_array_equal(got.lon_deg, fixes.lon_deg)
        assert (got.quality == 4).all(), bag
        out = evaluate_inputs(trial, [("r1", bag)])
        assert _runs(out) == _runs(ref), bag
        assert out["input"][0]["format"] in ("rosbag1", "rosbag2")


def test_gbas_quality_rules(drive: tuple[Path, Path, FixArray], tmp_path: Path) -> None:
    _t, _n, fixes = drive
    bag = write_ros2(tmp_path / "b", fixes, cov=0.0004)  # std 0.02 m
    assert (read_bag(bag)[0].quality == 5).all()  # default: GBAS counts as RTK float
    assert (read_bag(bag, options=RosOptions("dgps"))[0].quality == 2).all()
    assert (read_bag(bag, options=RosOptions("rtk_float", 0.03))[0].quality == 4).all()
    assert (read_bag(bag, options=RosOptions("rtk_float", 0.01))[0].quality == 5).all()
    sbas = write_ros2(tmp_path / "s", fixes, status=1)
    assert (read_bag(sbas, options=RosOptions("rtk_fixed", 1.0))[0].quality == 2).all()
    nofix = write_ros2(tmp_path / "n", fixes, status=-1)
    assert (read_bag(nofix)[0].quality == 0).all()


def test_topic_choice_and_errors(
    drive: tuple[Path, Path, FixArray], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trial_p, _n, fixes = drive
    bag = write_ros2(tmp_path / "two", fixes, topics=("/gps/fix", "/rtk/fix"))
    with pytest.raises(
        ParseError, match=r"several fix topics: /gps/fix \(sensor_msgs/msg/NavSatFix\), /rtk/fix"
    ):
        read_bag(bag)
    assert len(read_bag(bag, topic="/rtk/fix")[0]) == len(fixes)
    with pytest.raises(ParseError, match="topic '/nope' has no NavSatFix"):
        read_bag(bag, topic="/nope")
    rc = main(["evaluate", "--trial", str(trial_p), "--log", f"r1={bag}"])
    err = capsys.readouterr().err
    assert rc == 2 and "--topic" in err and len(err.strip().splitlines()) == 1
    out = tmp_path / "o.json"
    rc = main(
        [
            "evaluate",
            "--trial",
            str(trial_p),
            "--log",
            f"r1={bag}",
            "--topic",
            "/gps/fix",
            "--json",
            str(out),
        ]
    )
    assert rc == 0 and json.loads(out.read_text())["runs"][0]["fixes"]["used"] == len(fixes)


def test_zero_stamp_falls_back_to_receive_time(
    drive: tuple[Path, Path, FixArray], tmp_path: Path
) -> None:
    _t, _n, fixes = drive
    z = FixArray.from_columns(
        t_ns=np.zeros(len(fixes), dtype=np.int64),
        lat_deg=fixes.lat_deg,
        lon_deg=fixes.lon_deg,
        h_m=fixes.h_m,
        quality=fixes.quality,
    )
    ts = get_typestore(Stores.ROS2_HUMBLE)
    path = tmp_path / "z"
    with Writer(path, version=9) as w:
        conn = w.add_connection("/fix", NAVSAT, typestore=ts)
        for (_recv, msg), t in zip(_msgs(ts, z), fixes.t_ns.tolist(), strict=True):
            w.write(conn, t, ts.serialize_cdr(msg, NAVSAT))
    got, rep = read_bag(path)
    np.testing.assert_array_equal(got.t_ns, fixes.t_ns)
    assert any("zero header stamp" in n for n in rep.notes)


def test_foxglove_locationfix_mcap(drive: tuple[Path, Path, FixArray], tmp_path: Path) -> None:
    from mcap.writer import Writer as McapWriter

    _t, _n, fixes = drive
    p = tmp_path / "fox.mcap"
    with p.open("wb") as f:
        w = McapWriter(f)
        w.start(profile="", library="foxglove-test")
        sid = w.register_schema("foxglove.LocationFix", "jsonschema", b'{"type":"object"}')
        cid = w.register_channel("/location", "json", sid)
        for i in range(len(fixes)):
            t = int(fixes.t_ns[i])
            d = {
                "timestamp": {"sec": t // 10**9, "nsec": t % 10**9},
                "frame_id": "gps",
                "latitude": float(fixes.lat_deg[i]),
                "longitude": float(fixes.lon_deg[i]),
                "altitude": float(fixes.h_m[i]),
                "position_covariance": [0.0001, 0, 0, 0, 0.0001, 0, 0, 0, 0.0004],
                "position_covariance_type": 2,
            }
            w.add_message(cid, log_time=t, publish_time=t, data=json.dumps(d).encode())
        w.finish()
    assert is_bag(p)
    got, rep = read_bag(p, options=RosOptions("rtk_float", 0.02))
    assert rep.format == "foxglove-mcap" and (got.quality == 4).all()
    np.testing.assert_array_equal(got.lat_deg, fixes.lat_deg)


def test_real_husky_bag_evaluates(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = data_dir / "ros" / "robot_localization_test1.bag"
    fixes, rep = read_bag(bag)
    assert len(fixes) == 989 and rep.format == "rosbag1"
    assert (fixes.quality == 2).all()  # STATUS_SBAS_FIX throughout
    assert np.all(np.diff(fixes.t_ns) > 0)
    path = tmp_path / "husky.geojson"
    assert (
        main(
            [
                "trial",
                "teach",
                str(bag),
                "-o",
                str(path),
                "--min-quality",
                "dgps",
                "--tolerance-m",
                "0.5",
            ]
        )
        == 0
    )
    out = tmp_path / "o.json"
    rc = main(
        [
            "evaluate",
            "--path",
            str(path),
            "--log",
            f"r1={bag}",
            "--min-quality",
            "dgps",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    run = json.loads(out.read_text())["runs"][0]
    assert run["fixes"]["used"] == 989
    # the taught path holds every used fix within its tolerance
    assert abs(run["error_m"]["max"]) <= 0.5 + 1e-6
    # the ROS 2 MCAP of the same data set has no NavSatFix: a clear error
    with pytest.raises(ParseError, match="no sensor_msgs/NavSatFix"):
        read_bag(data_dir / "ros" / "evo_nav2_turtlebot.mcap")
