"""ROS bags as logs (read with `rosbags`, no ROS install): ROS 2 bags (a folder with
`metadata.yaml` and .db3 or .mcap files, or one .mcap / .db3 file) and ROS 1 `.bag` files,
messages `sensor_msgs/msg/NavSatFix` (ROS 1: `sensor_msgs/NavSatFix`); also
`foxglove.LocationFix` in MCAP files written by Foxglove tools (JSON encoding).

Time: the message header's stamp; a zero stamp falls back to the bag's receive time (counted
in a note). Quality (GGA codes, navtest.quality) from `status.status`:
STATUS_NO_FIX (-1) -> invalid, STATUS_FIX (0) -> single, STATUS_SBAS_FIX (1) -> dgps,
STATUS_GBAS_FIX (2) -> `RosOptions.gbas_quality` (the trial's `ros_gbas_quality`, default
rtk_float): NavSatFix cannot tell RTK fixed from RTK float, GBAS covers both. With
`ros_fixed_max_std_m` set, a GBAS fix whose covariance is known (covariance type not
UNKNOWN) and whose larger horizontal standard deviation (sqrt of the larger of the east and
north variances) is at most that counts as RTK fixed. A LocationFix has no status: it is
treated as a GBAS fix. Fixes without a finite position are left out (counted in a note).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from navtest.errors import ParseError
from navtest.fixes import FixArray
from navtest.logio.report import InputReport, read_input_bytes
from navtest.quality import QUALITY_NAMES
from navtest.recording.convention import MAGIC
from navtest.trial import RosOptions

NAVSATFIX_TYPES = ("sensor_msgs/msg/NavSatFix", "sensor_msgs/NavSatFix")
LOCATIONFIX = "foxglove.LocationFix"
ROS1_MAGIC = b"#ROSBAG V2.0"
SQLITE_MAGIC = b"SQLite format 3\x00"
#: NavSatFix position_covariance_type COVARIANCE_TYPE_UNKNOWN
COV_UNKNOWN = 0


def _head(path: Path, n: int = 16) -> bytes:
    return read_input_bytes(path, n)


def _mcap_is_bag(path: Path) -> bool:
    """A ROS 2 (profile ros2, CDR channels) or Foxglove (LocationFix) MCAP, not a navtest
    recording."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            r = make_reader(f)
            if r.get_header().profile in ("ros2", "ros1"):
                return True
            summary = r.get_summary()
    except Exception:  # any malformed MCAP: not ours to judge here
        return False
    if summary is None:
        return False
    for ch in summary.channels.values():
        sc = summary.schemas.get(ch.schema_id)
        if ch.message_encoding in ("cdr", "ros1") or (sc is not None and sc.name == LOCATIONFIX):
            return True
    return False


def is_bag(path: Path) -> bool:
    """True for a ROS 2 bag folder, a ROS 1 .bag, a ROS 2 .db3, or a ROS 2 / Foxglove MCAP."""
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    if not path.is_file():
        return False
    head = _head(path)
    if head.startswith(ROS1_MAGIC) or head.startswith(SQLITE_MAGIC):
        return True
    return head.startswith(MAGIC) and _mcap_is_bag(path)


def _quality(status: int, std_m: float, cov_type: int, opt: RosOptions) -> int:
    if status == 2:
        if (
            opt.fixed_max_std_m is not None
            and cov_type != COV_UNKNOWN
            and np.isfinite(std_m)
            and std_m <= opt.fixed_max_std_m
        ):
            return 4
        return int(QUALITY_NAMES[opt.gbas_quality])
    return {-1: 0, 0: 1, 1: 2}.get(int(status), 0)


def _pick_topic(found: dict[str, str], topic: str | None, source: str) -> str:
    listing = ", ".join(f"{t} ({k})" for t, k in sorted(found.items())) or "none"
    if topic is not None:
        if topic not in found:
            raise ParseError(
                "no_topic",
                f"topic {topic!r} has no NavSatFix or LocationFix messages; such topics: {listing}",
                source=source,
            )
        return topic
    if not found:
        raise ParseError(
            "no_fix_topic",
            "no sensor_msgs/NavSatFix or foxglove.LocationFix topic in the bag",
            source=source,
        )
    if len(found) > 1:
        raise ParseError(
            "several_topics",
            f"several fix topics: {listing}; pick one with --topic NAME",
            source=source,
        )
    return next(iter(found))


class _Rows:
    def __init__(self) -> None:
        self.t_ns: list[int] = []
        self.lat: list[float] = []
        self.lon: list[float] = []
        self.h: list[float] = []
        self.q: list[int] = []
        self.std: list[float] = []
        self.zero_stamp = 0
        self.no_position = 0

    def add(
        self, stamp_ns: int, recv_ns: int, lat: float, lon: float, h: float, q: int, std: float
    ) -> None:
        if not (np.isfinite(lat) and np.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 360:
            self.no_position += 1
            return
        if stamp_ns == 0:
            self.zero_stamp += 1
            stamp_ns = recv_ns
        self.t_ns.append(stamp_ns)
        self.lat.append(lat)
        self.lon.append(lon)
        self.h.append(h)
        self.q.append(q)
        self.std.append(std)

    def fixes(self) -> FixArray:
        order = np.argsort(np.asarray(self.t_ns, dtype=np.int64), kind="stable")
        return FixArray.from_columns(
            t_ns=np.asarray(self.t_ns, dtype=np.int64)[order],
            lat_deg=np.asarray(self.lat, dtype=np.float64)[order],
            lon_deg=np.asarray(self.lon, dtype=np.float64)[order],
            h_m=np.asarray(self.h, dtype=np.float64)[order],
            quality=np.asarray(self.q, dtype=np.int8)[order],
            h_acc_m=np.asarray(self.std, dtype=np.float64)[order],
        )


def _std(cov: Any) -> float:
    c = np.asarray(cov, dtype=np.float64).reshape(-1)
    if c.size < 5:
        return float("nan")
    v = max(float(c[0]), float(c[4]))
    return float(np.sqrt(v)) if v >= 0 else float("nan")


def _read_ros(path: Path, topic: str | None, opt: RosOptions, rows: _Rows) -> tuple[str, str]:
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path])
        reader.open()
    except Exception as e:  # rosbags raises its own error types per storage
        raise ParseError("bad_bag", f"cannot open ROS bag: {e}", source=str(path)) from None
    try:
        found = {c.topic: c.msgtype for c in reader.connections if c.msgtype in NAVSATFIX_TYPES}
        t = _pick_topic(found, topic, str(path))
        conns = [c for c in reader.connections if c.topic == t]
        for conn, recv_ns, raw in reader.messages(connections=conns):
            try:
                m: Any = reader.deserialize(raw, conn.msgtype)
            except Exception:
                rows.no_position += 1
                continue
            st = m.header.stamp
            std = _std(m.position_covariance)
            q = _quality(int(m.status.status), std, int(m.position_covariance_type), opt)
            rows.add(
                int(st.sec) * 1_000_000_000 + int(st.nanosec),
                int(recv_ns),
                float(m.latitude),
                float(m.longitude),
                float(m.altitude),
                q,
                std,
            )
        return t, found[t]
    finally:
        reader.close()


def _read_foxglove(
    path: Path, topic: str | None, opt: RosOptions, rows: _Rows
) -> tuple[str, str] | None:
    """LocationFix messages (JSON) of an MCAP file, or None when it has none."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        if summary is None:
            return None
        found = {
            ch.topic: LOCATIONFIX
            for ch in summary.channels.values()
            if (sc := summary.schemas.get(ch.schema_id)) is not None
            and sc.name == LOCATIONFIX
            and ch.message_encoding == "json"
        }
        if not found:
            return None
        t = _pick_topic(found, topic, str(path))
        for _sc, _ch, msg in r.iter_messages(topics=[t]):
            try:
                d = json.loads(msg.data)
                ts = d.get("timestamp") or {}
                stamp = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))
                std = _std(d.get("position_covariance") or [])
                cov_type = int(d.get("position_covariance_type", COV_UNKNOWN))
                rows.add(
                    stamp,
                    int(msg.log_time),
                    float(d["latitude"]),
                    float(d["longitude"]),
                    float(d.get("altitude", float("nan"))),
                    _quality(2, std, cov_type, opt),
                    std,
                )
            except (ValueError, TypeError, KeyError, AttributeError):
                rows.no_position += 1
        return t, LOCATIONFIX


def read_bag(
    path: str | Path, *, topic: str | None = None, options: RosOptions | None = None
) -> tuple[FixArray, InputReport]:
    """Fixes of one NavSatFix / LocationFix topic of a bag (see the module doc) and the
    input report. Raises ParseError naming the bag when it cannot be opened, has no fix
    topic, several without `topic`, or not the one asked for."""
    p = Path(path)
    opt = options or RosOptions()
    rows = _Rows()
    got = None
    if p.is_file() and _head(p).startswith(MAGIC):
        got = _read_foxglove(p, topic, opt, rows)
    if got is None:
        got = _read_ros(p, topic, opt, rows)
    t, kind = got
    fixes = rows.fixes()
    size = (
        sum(f.stat().st_size for f in p.iterdir() if f.is_file())
        if p.is_dir()
        else p.stat().st_size
    )
    fmt = (
        "rosbag1"
        if p.is_file() and _head(p).startswith(ROS1_MAGIC)
        else ("foxglove-mcap" if kind == LOCATIONFIX else "rosbag2")
    )
    notes = [
        f"topic {t} ({kind}); quality from status: GBAS fix counted as {opt.gbas_quality}"
        + (
            f", or rtk_fixed at a horizontal std <= {opt.fixed_max_std_m} m"
            if opt.fixed_max_std_m is not None
            else ""
        )
        + " (NavSatFix cannot tell RTK fixed from float)"
    ]
    if rows.zero_stamp:
        notes.append(
            f"{rows.zero_stamp} messages with a zero header stamp: timed by the bag's receive time"
        )
    if rows.no_position:
        notes.append(f"{rows.no_position} messages without a usable position were left out")
    rep = InputReport(
        source=str(p),
        format=fmt,
        bytes_total=size,
        epochs=len(fixes),
        messages={kind.rsplit("/", 1)[-1]: len(fixes) + rows.no_position},
        notes=notes,
    )
    return fixes, rep
