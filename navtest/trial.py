"""The trial file (TOML): frozen dataclasses, validated on load with errors that name the file,
the key and the expected form. See README "Trial file" for every key."""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from navtest.errors import TrialError
from navtest.frame import LocalFrame, Origin
from navtest.quality import RANK_BY_NAME

#: ids (trial name, rover, base) as they appear in key expressions and the ACL. \A...\Z,
#: not ^...$: `$` also matches before a trailing newline, so "r1\n" passed `ID_RE.match`
#: (found by fuzzing). Every caller's `.match` is a full match with this pattern.
ID_RE = re.compile(r"\A[A-Za-z0-9][A-Za-z0-9_.-]{0,63}\Z")
Point = tuple[float, float]


@dataclass(frozen=True)
class CirclePath:
    """Circle in ENU metres; driven counter-clockwise (ccw) or clockwise (cw)."""

    center_m: Point
    radius_m: float
    direction: str = "ccw"
    #: compass bearing (deg, 0 north) from the centre to the start point
    start_bearing_deg: float = 180.0
    kind: str = "circle"


@dataclass(frozen=True)
class LinePath:
    """Straight segment driven from `from_m` to `to_m`."""

    from_m: Point
    to_m: Point
    kind: str = "line"


@dataclass(frozen=True)
class PolygonPath:
    """Closed polygon (vertex order = driving direction); error positive outside."""

    vertices_m: tuple[Point, ...]
    kind: str = "polygon"


@dataclass(frozen=True)
class PolylinePath:
    """Open (or closed) polyline of waypoints; error positive left of the driving direction
    (outside when closed)."""

    vertices_m: tuple[Point, ...]
    closed: bool = False
    kind: str = "polyline"


@dataclass(frozen=True)
class SinePath:
    """y = a*sin(pi*s/b) along a baseline from `start_m` at compass bearing `heading_deg`,
    for `length_m` of baseline. `error` is "perpendicular" (default) or "vertical" (the paper's)."""

    start_m: Point
    amplitude_m: float
    half_period_m: float
    length_m: float
    heading_deg: float = 90.0
    error: str = "perpendicular"
    kind: str = "sine"


PathSpec = CirclePath | LinePath | PolygonPath | PolylinePath | SinePath


@dataclass(frozen=True)
class StaticSpec:
    """Static single-point test: arrivals at a target within a capture radius."""

    target_m: Point
    capture_radius_m: float = 1.0
    #: a fix is stationary when its speed is below this
    speed_threshold_mps: float = 0.05
    #: an arrival needs this long stationary
    min_dwell_s: float = 3.0


@dataclass(frozen=True)
class SimSpec:
    """Simulated robot and receiver settings for this rover (used by `navtest rover --sim`)."""

    speed_mps: float = 1.5
    rate_hz: float = 5.0
    #: standard deviation of the controller's cross-track wander (m)
    tracking_error_m: float = 0.05
    #: static tests: visits to the target, and dwell time at each (s)
    visits: int = 5
    dwell_s: float = 6.0
    loops: int = 1


@dataclass(frozen=True)
class RoverSpec:
    """One rover of the trial: its planned path or static target."""

    id: str
    path: PathSpec | None = None
    static: StaticSpec | None = None
    sim: SimSpec = field(default_factory=SimSpec)


@dataclass(frozen=True)
class RunOptions:
    """How runs are segmented: "control" (start/stop messages), "auto" (leave start moving,
    end at path end / one loop), or "whole" (everything is one run)."""

    mode: str = "auto"
    #: auto mode: distance to the path start that counts as "at the start" (m); None: derived
    #: from the path's size (evaluator.runs.start_radius_for)
    start_radius_m: float | None = None
    #: auto mode: speed above which the rover counts as moving (m/s); None: derived from the
    #: path's size (evaluator.runs.moving_speed_for)
    moving_speed_mps: float | None = None


@dataclass(frozen=True)
class BaseSpec:
    """The (simulated) base station: id and antenna position (defaults to the origin)."""

    id: str = "base1"
    antenna: Origin | None = None


@dataclass(frozen=True)
class RosOptions:
    """How ROS NavSatFix status maps to quality (navtest.logio.rosbag): STATUS_GBAS_FIX (RTK
    fixed or float: NavSatFix cannot tell) counts as `gbas_quality`; with `fixed_max_std_m`,
    a GBAS fix with a known covariance and a horizontal std (m) at most that is RTK fixed."""

    gbas_quality: str = "rtk_float"
    fixed_max_std_m: float | None = None


@dataclass(frozen=True)
class Trial:
    """A whole trial: name, ENU origin, quality threshold, rovers."""

    name: str
    origin: Origin
    min_quality: str = "rtk_fixed"
    bin_width_m: float | None = None
    rovers: tuple[RoverSpec, ...] = ()
    runs: RunOptions = field(default_factory=RunOptions)
    base: BaseSpec = field(default_factory=BaseSpec)
    source: str = "<memory>"
    #: trial keys `ros_gbas_quality`, `ros_fixed_max_std_m` (ROS bag logs)
    ros: RosOptions = field(default_factory=RosOptions)

    @property
    def min_rank(self) -> int:
        """Accuracy rank of `min_quality` (see navtest.quality)."""
        return RANK_BY_NAME[self.min_quality]

    def frame(self) -> LocalFrame:
        """The trial's ENU frame."""
        return LocalFrame(self.origin)

    def rover(self, rover_id: str) -> RoverSpec | None:
        """The rover with this id, or None when the trial does not list it."""
        for r in self.rovers:
            if r.id == rover_id:
                return r
        return None

    @property
    def antenna(self) -> Origin:
        """The base antenna position (the origin unless the trial names another)."""
        return self.base.antenna or self.origin


# --------------------------------------------------------------------------- loading


def valid_id(text: object) -> bool:
    """True when `text` is a whole id: 1-64 of letters, digits, '_', '-', '.', starting with
    a letter or digit (nothing before or after, no newline)."""
    return isinstance(text, str) and ID_RE.fullmatch(text) is not None


class _Ctx:
    def __init__(self, source: str, base_dir: Path | None = None) -> None:
        self.source = source
        self.frame: LocalFrame | None = None
        #: where `file = ...` references are relative to (the trial file's folder)
        self.base_dir = base_dir if base_dir is not None else Path(".")

    def err(self, key: str, msg: str) -> TrialError:
        return TrialError(f"{self.source}: key '{key}': {msg}")


def _check_keys(
    ctx: _Ctx, where: str, table: Mapping[str, Any], required: set[str], optional: set[str]
) -> None:
    for k in table:
        if k not in required | optional:
            allowed = ", ".join(sorted(required | optional))
            raise ctx.err(
                f"{where}.{k}" if where else k, f"unknown key; expected one of: {allowed}"
            )
    for k in sorted(required):
        if k not in table:
            raise ctx.err(f"{where}.{k}" if where else k, "missing required key")


def _num(ctx: _Ctx, key: str, v: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    # (an int beyond float range would make math.isfinite raise OverflowError)
    if (
        isinstance(v, bool)
        or not isinstance(v, int | float)
        or (isinstance(v, int) and abs(v) > 2**1023)
        or not math.isfinite(v)
    ):
        raise ctx.err(key, f"expected a finite number, got {v!r:.40}")
    if positive and v <= 0:
        raise ctx.err(key, f"expected a number > 0, got {v!r}")
    if nonneg and v < 0:
        raise ctx.err(key, f"expected a number >= 0, got {v!r}")
    return float(v)


def _str(ctx: _Ctx, key: str, v: Any, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(v, str):
        raise ctx.err(key, f"expected a string, got {v!r}")
    if choices is not None and v not in choices:
        raise ctx.err(key, f"expected one of {' | '.join(choices)}, got {v!r}")
    return v


def _point(ctx: _Ctx, key: str, v: Any) -> Point:
    """[E, N] metres, or {lat_deg, lon_deg} converted with the trial origin."""
    if isinstance(v, Mapping):
        _check_keys(ctx, key, v, {"lat_deg", "lon_deg"}, {"h_m"})
        lat = _num(ctx, f"{key}.lat_deg", v["lat_deg"])
        lon = _num(ctx, f"{key}.lon_deg", v["lon_deg"])
        if not (-90 <= lat <= 90 and -180 <= lon <= 360):
            raise ctx.err(key, f"latitude/longitude out of range: {lat}, {lon}")
        assert ctx.frame is not None
        e, n, _u = ctx.frame.to_enu([lat], [lon], None)
        return (float(e[0]), float(n[0]))
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ctx.err(key, f"expected [east_m, north_m] or {{lat_deg, lon_deg}}, got {v!r}")
    return (_num(ctx, f"{key}[0]", v[0]), _num(ctx, f"{key}[1]", v[1]))


def _points(ctx: _Ctx, key: str, v: Any, minimum: int) -> tuple[Point, ...]:
    if not isinstance(v, list) or len(v) < minimum:
        raise ctx.err(key, f"expected a list of at least {minimum} points, got {v!r}")
    pts = tuple(_point(ctx, f"{key}[{i}]", p) for i, p in enumerate(v))
    for i in range(len(pts) - 1):
        if pts[i] == pts[i + 1]:
            raise ctx.err(f"{key}[{i + 1}]", "repeats the previous vertex")
    return pts


def _file_ref(ctx: _Ctx, key: str, v: Mapping[str, Any]) -> tuple[Path, str | int | None]:
    """The `file` (relative to the trial file) and `feature` keys of a path or static table."""
    f = v["file"]
    if not isinstance(f, str) or not f:
        raise ctx.err(
            f"{key}.file", f"expected a file name (relative to the trial file), got {f!r}"
        )
    feature = v.get("feature")
    if feature is not None and (
        isinstance(feature, bool) or not isinstance(feature, str | int) or feature == ""
    ):
        raise ctx.err(
            f"{key}.feature", f"expected a feature name or a 0-based index, got {feature!r}"
        )
    if isinstance(feature, int) and feature < 0:
        raise ctx.err(f"{key}.feature", f"expected an index >= 0, got {feature}")
    return ctx.base_dir / f, feature


def _path_from_file(ctx: _Ctx, key: str, v: Mapping[str, Any]) -> PathSpec:
    """`path = { file = "mission.plan", feature = ..., kind = ..., closed = ... }`."""
    from navtest.pathio import PATH_KINDS, PathFileError, path_spec

    _check_keys(ctx, key, v, {"file"}, {"feature", "kind", "closed"})
    file, feature = _file_ref(ctx, key, v)
    kind = None
    if "kind" in v:
        kind = _str(ctx, f"{key}.kind", v["kind"], PATH_KINDS)
    closed = v.get("closed")
    if closed is not None and not isinstance(closed, bool):
        raise ctx.err(f"{key}.closed", f"expected true or false, got {closed!r}")
    assert ctx.frame is not None
    try:
        return path_spec(file, ctx.frame, feature=feature, kind=kind, closed=closed)
    except PathFileError as e:
        raise ctx.err(f"{key}.file", str(e)) from None


def _path(ctx: _Ctx, key: str, v: Any) -> PathSpec:
    if not isinstance(v, Mapping):
        raise ctx.err(key, f"expected a table with a 'kind' or a 'file', got {v!r}")
    if "file" in v:
        return _path_from_file(ctx, key, v)
    kind = _str(
        ctx, f"{key}.kind", v.get("kind"), ("circle", "line", "polygon", "polyline", "sine")
    )
    if kind == "circle":
        _check_keys(
            ctx, key, v, {"kind", "center_m", "radius_m"}, {"direction", "start_bearing_deg"}
        )
        return CirclePath(
            center_m=_point(ctx, f"{key}.center_m", v["center_m"]),
            radius_m=_num(ctx, f"{key}.radius_m", v["radius_m"], positive=True),
            direction=_str(ctx, f"{key}.direction", v.get("direction", "ccw"), ("ccw", "cw")),
            start_bearing_deg=_num(
                ctx, f"{key}.start_bearing_deg", v.get("start_bearing_deg", 180.0)
            ),
        )
    if kind == "line":
        _check_keys(ctx, key, v, {"kind", "from_m", "to_m"}, set())
        a = _point(ctx, f"{key}.from_m", v["from_m"])
        b = _point(ctx, f"{key}.to_m", v["to_m"])
        if a == b:
            raise ctx.err(f"{key}.to_m", "equals from_m; a line needs two distinct points")
        return LinePath(a, b)
    if kind == "polygon":
        _check_keys(ctx, key, v, {"kind", "vertices_m"}, set())
        pts = _points(ctx, f"{key}.vertices_m", v["vertices_m"], 3)
        if len(pts) > 3 and pts[0] == pts[-1]:
            pts = pts[:-1]
        return PolygonPath(pts)
    if kind == "polyline":
        _check_keys(ctx, key, v, {"kind", "vertices_m"}, {"closed"})
        closed = v.get("closed", False)
        if not isinstance(closed, bool):
            raise ctx.err(f"{key}.closed", f"expected true or false, got {closed!r}")
        return PolylinePath(_points(ctx, f"{key}.vertices_m", v["vertices_m"], 2), closed)
    _check_keys(
        ctx,
        key,
        v,
        {"kind", "start_m", "amplitude_m", "half_period_m", "length_m"},
        {"heading_deg", "error"},
    )
    return SinePath(
        start_m=_point(ctx, f"{key}.start_m", v["start_m"]),
        amplitude_m=_num(ctx, f"{key}.amplitude_m", v["amplitude_m"]),
        half_period_m=_num(ctx, f"{key}.half_period_m", v["half_period_m"], positive=True),
        length_m=_num(ctx, f"{key}.length_m", v["length_m"], positive=True),
        heading_deg=_num(ctx, f"{key}.heading_deg", v.get("heading_deg", 90.0)),
        error=_str(
            ctx, f"{key}.error", v.get("error", "perpendicular"), ("perpendicular", "vertical")
        ),
    )


def _origin(ctx: _Ctx, key: str, v: Any) -> Origin:
    if not isinstance(v, Mapping):
        raise ctx.err(key, f"expected {{ lat_deg, lon_deg, h_m }}, got {v!r}")
    _check_keys(ctx, key, v, {"lat_deg", "lon_deg"}, {"h_m"})
    lat = _num(ctx, f"{key}.lat_deg", v["lat_deg"])
    lon = _num(ctx, f"{key}.lon_deg", v["lon_deg"])
    if not -90 <= lat <= 90:
        raise ctx.err(f"{key}.lat_deg", f"expected -90..90, got {lat}")
    if not -180 <= lon <= 360:
        raise ctx.err(f"{key}.lon_deg", f"expected -180..360, got {lon}")
    return Origin(lat, lon, _num(ctx, f"{key}.h_m", v.get("h_m", 0.0)))


def _rover(ctx: _Ctx, i: int, v: Any) -> RoverSpec:
    key = f"rover[{i}]"
    if not isinstance(v, Mapping):
        raise ctx.err(key, f"expected a table, got {v!r}")
    _check_keys(ctx, key, v, {"id"}, {"path", "static", "sim"})
    rid = _str(ctx, f"{key}.id", v["id"])
    if not valid_id(rid):
        raise ctx.err(f"{key}.id", f"expected letters, digits, '_', '-', '.', got {rid!r}")
    if ("path" in v) == ("static" in v):
        raise ctx.err(key, "expected exactly one of 'path' or 'static'")
    path = _path(ctx, f"{key}.path", v["path"]) if "path" in v else None
    static = None
    if "static" in v:
        s = v["static"]
        if not isinstance(s, Mapping):
            raise ctx.err(f"{key}.static", f"expected a table, got {s!r}")
        if "file" in s:
            from navtest.pathio import PathFileError, static_target

            _check_keys(
                ctx,
                f"{key}.static",
                s,
                {"file"},
                {"feature", "capture_radius_m", "speed_threshold_mps", "min_dwell_s"},
            )
            file, feature = _file_ref(ctx, f"{key}.static", s)
            assert ctx.frame is not None
            try:
                target = static_target(file, ctx.frame, feature=feature)
            except PathFileError as e:
                raise ctx.err(f"{key}.static.file", str(e)) from None
        else:
            _check_keys(
                ctx,
                f"{key}.static",
                s,
                {"target_m"},
                {"capture_radius_m", "speed_threshold_mps", "min_dwell_s"},
            )
            target = _point(ctx, f"{key}.static.target_m", s["target_m"])
        static = StaticSpec(
            target_m=target,
            capture_radius_m=_num(
                ctx, f"{key}.static.capture_radius_m", s.get("capture_radius_m", 1.0), positive=True
            ),
            speed_threshold_mps=_num(
                ctx,
                f"{key}.static.speed_threshold_mps",
                s.get("speed_threshold_mps", 0.05),
                positive=True,
            ),
            min_dwell_s=_num(
                ctx, f"{key}.static.min_dwell_s", s.get("min_dwell_s", 3.0), nonneg=True
            ),
        )
    sim = SimSpec()
    if "sim" in v:
        s = v["sim"]
        if not isinstance(s, Mapping):
            raise ctx.err(f"{key}.sim", f"expected a table, got {s!r}")
        _check_keys(
            ctx,
            f"{key}.sim",
            s,
            set(),
            {"speed_mps", "rate_hz", "tracking_error_m", "visits", "dwell_s", "loops"},
        )
        rate = _num(ctx, f"{key}.sim.rate_hz", s.get("rate_hz", sim.rate_hz), positive=True)
        if not 0.1 <= rate <= 20:
            raise ctx.err(f"{key}.sim.rate_hz", f"expected 0.1..20 Hz, got {rate}")
        visits = s.get("visits", sim.visits)
        loops = s.get("loops", sim.loops)
        for k2, iv in (("visits", visits), ("loops", loops)):
            if not isinstance(iv, int) or isinstance(iv, bool) or iv < 1:
                raise ctx.err(f"{key}.sim.{k2}", f"expected an integer >= 1, got {iv!r}")
        sim = SimSpec(
            speed_mps=_num(
                ctx, f"{key}.sim.speed_mps", s.get("speed_mps", sim.speed_mps), positive=True
            ),
            rate_hz=rate,
            tracking_error_m=_num(
                ctx,
                f"{key}.sim.tracking_error_m",
                s.get("tracking_error_m", sim.tracking_error_m),
                nonneg=True,
            ),
            visits=visits,
            dwell_s=_num(ctx, f"{key}.sim.dwell_s", s.get("dwell_s", sim.dwell_s), nonneg=True),
            loops=loops,
        )
    return RoverSpec(rid, path, static, sim)


def parse_trial(
    data: Mapping[str, Any], source: str = "<memory>", base_dir: Path | None = None
) -> Trial:
    """Validate a decoded TOML mapping into a Trial; raises TrialError naming source and key.
    `base_dir`: where path files (`file = ...`) are looked up (default: the current folder)."""
    ctx = _Ctx(source, base_dir)
    _check_keys(
        ctx,
        "",
        data,
        {"name", "origin"},
        {
            "min_quality",
            "bin_width_m",
            "rover",
            "runs",
            "base",
            "ros_gbas_quality",
            "ros_fixed_max_std_m",
        },
    )
    name = _str(ctx, "name", data["name"])
    if not valid_id(name):
        raise ctx.err(
            "name",
            f"expected letters, digits, '_', '-', '.' (used in key expressions), got {name!r}",
        )
    origin = _origin(ctx, "origin", data["origin"])
    ctx.frame = LocalFrame(origin)
    mq = _str(
        ctx,
        "min_quality",
        data.get("min_quality", "rtk_fixed"),
        ("rtk_fixed", "rtk_float", "dgps", "single"),
    )
    bw = data.get("bin_width_m")
    bin_width = None if bw is None else _num(ctx, "bin_width_m", bw, positive=True)
    rovers_raw = data.get("rover", [])
    if not isinstance(rovers_raw, list):
        raise ctx.err("rover", "expected [[rover]] tables")
    rovers = tuple(_rover(ctx, i, r) for i, r in enumerate(rovers_raw))
    seen: set[str] = set()
    for i, r in enumerate(rovers):
        if r.id in seen:
            raise ctx.err(f"rover[{i}].id", f"duplicate rover id {r.id!r}")
        seen.add(r.id)
    runs = RunOptions()
    if "runs" in data:
        rv = data["runs"]
        if not isinstance(rv, Mapping):
            raise ctx.err("runs", f"expected a table, got {rv!r}")
        _check_keys(ctx, "runs", rv, set(), {"mode", "start_radius_m", "moving_speed_mps"})
        runs = RunOptions(
            mode=_str(ctx, "runs.mode", rv.get("mode", "auto"), ("auto", "control", "whole")),
            start_radius_m=None
            if rv.get("start_radius_m") is None
            else _num(ctx, "runs.start_radius_m", rv["start_radius_m"], positive=True),
            moving_speed_mps=None
            if rv.get("moving_speed_mps") is None
            else _num(ctx, "runs.moving_speed_mps", rv["moving_speed_mps"], positive=True),
        )
    base = BaseSpec()
    if "base" in data:
        bv = data["base"]
        if not isinstance(bv, Mapping):
            raise ctx.err("base", f"expected a table, got {bv!r}")
        _check_keys(ctx, "base", bv, set(), {"id", "antenna"})
        bid = _str(ctx, "base.id", bv.get("id", "base1"))
        if not valid_id(bid):
            raise ctx.err("base.id", f"expected letters, digits, '_', '-', '.', got {bid!r}")
        base = BaseSpec(
            bid, _origin(ctx, "base.antenna", bv["antenna"]) if "antenna" in bv else None
        )
    ros = RosOptions(
        gbas_quality=_str(
            ctx,
            "ros_gbas_quality",
            data.get("ros_gbas_quality", "rtk_float"),
            ("rtk_fixed", "rtk_float", "dgps"),
        ),
        fixed_max_std_m=(
            None
            if data.get("ros_fixed_max_std_m") is None
            else _num(ctx, "ros_fixed_max_std_m", data["ros_fixed_max_std_m"], positive=True)
        ),
    )
    return Trial(name, origin, mq, bin_width, rovers, runs, base, source, ros)


def load_trial(path: str | Path) -> Trial:
    """Load and validate a trial file; raises TrialError naming the file and the key."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise TrialError(f"{p}: cannot read trial file: {e.strerror or e}") from e
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise TrialError(f"{p}: not UTF-8 text at byte {e.start}") from e
    except tomllib.TOMLDecodeError as e:
        raise TrialError(f"{p}: invalid TOML: {e}") from e
    except RecursionError:
        raise TrialError(f"{p}: invalid TOML: nested too deeply") from None
    return parse_trial(data, str(p), p.parent)


def trial_or_name(arg: str) -> Trial | str:
    """`--trial` accepts a trial file or a bare name: a Trial when `arg` is a file, else the name."""
    p = Path(arg)
    if p.suffix == ".toml" or p.is_file():
        return load_trial(p)
    if not valid_id(arg):
        raise TrialError(
            f"--trial {arg!r}: expected a trial file or a name of letters, digits, '_', '-', '.'"
        )
    return arg


#: the embedded default trial (`--trial demo`)
DEMO_TRIAL_PATH = Path(__file__).resolve().parent / "data" / "demo.toml"


def resolve_trial(arg: str) -> tuple[Trial | None, str]:
    """`--trial` for processes that can run on a bare name: (Trial or None, trial name).
    "demo" is the embedded default trial, a file is loaded, any other word is just a name."""
    t = trial_or_name(arg)
    if isinstance(t, str):
        if t == "demo":
            demo = load_trial(DEMO_TRIAL_PATH)
            return demo, demo.name
        return None, t
    return t, t.name


def require_trial(arg: str, who: str) -> Trial:
    """`--trial` for processes that need the planned paths: a file, or "demo" for the embedded
    trial; a bare name raises TrialError saying `who` needs the file."""
    trial, _name = resolve_trial(arg)
    if trial is None:
        raise TrialError(
            f"--trial {arg!r}: {who} needs the trial file (its planned paths), not only a name"
        )
    return trial
