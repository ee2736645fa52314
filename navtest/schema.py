"""Every wire message, defined once (the one schema module).

Each message is a msgpack map with two envelope keys, ``"type"`` (the message type name) and
``"v"`` (its schema version), plus the message's own fields by name. Times are integer
nanoseconds since the Unix epoch, angles in degrees, distances in metres. Optional fields may
be absent or nil. Unknown extra keys are ignored (forward compatible); a missing, mistyped or
out-of-range field raises `SchemaError` whose message names the field and what was expected,
and whose `reason` is a short counter key.

Outsiders need nothing of ours: ``msgpack.unpackb(payload)`` gives a plain dict.

This module holds the messages and their validation (`decode`, `from_dict`) and the JSON
Schema of each (`json_schema`). Many fix payloads at once: `navtest.fixdecode.decode_fixes`;
the selector parameters of a journal backfill query: `navtest.backfill_query`.
"""

from __future__ import annotations

import dataclasses
import math
import re
import reprlib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar, Union, get_args, get_origin

import msgpack

from navtest.errors import SchemaError

ENCODING = "application/msgpack"

M = TypeVar("M", bound="Message")

_REGISTRY: dict[str, type[Message]] = {}


@dataclass(frozen=True, slots=True)
class Range:
    """A field check: the value lies in the closed interval [lo, hi] (ints compared exactly;
    `navtest.fixdecode` reads the bounds to check many values at once)."""

    lo: float
    hi: float

    def __call__(self, v: Any) -> str | None:
        if self.lo <= v <= self.hi:
            return None
        if self.hi == math.inf:
            return f"a value >= {self.lo}"
        return f"a value in [{self.lo}, {self.hi}]"


_nonneg = Range(0, math.inf)

#: what the engine's integer columns hold (navtest.fixes.COLUMNS: times and seq int64, sats
#: int16): a Fix outside them is refused here, so every decoder of fixes refuses it alike
I64_MAX = (1 << 63) - 1
I16_MAX = (1 << 15) - 1


def _one_of(*choices: str) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if v in choices else "one of " + " | ".join(choices)

    return check


def check(fn: Callable[[Any], str | None], default: Any = dataclasses.MISSING) -> Any:
    """A dataclass field with an extra value check (returns the expectation when violated)."""
    if default is dataclasses.MISSING:
        return field(metadata={"check": fn})
    return field(default=default, metadata={"check": fn})


@dataclass(frozen=True, slots=True)
class Message:
    """Base of every wire message. Subclasses set TYPE and VERSION."""

    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    _SPEC: ClassVar[
        tuple[tuple[str, Any, bool, Callable[[Any], str | None] | None, bool], ...]
    ] = ()
    #: whether a field takes values of any type (free-form maps: `decode` checks their
    #: numbers are finite; `from_dict` checks those of every typed field)
    _FREE_FORM: ClassVar[bool] = False

    def encode(self) -> bytes:
        """msgpack bytes of this message with its envelope."""
        d: dict[str, Any] = {"type": self.TYPE, "v": self.VERSION}
        for f in dataclasses.fields(self):
            d[f.name] = getattr(self, f.name)
        return msgpack.packb(d, use_bin_type=True)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict with the envelope (what a msgpack reader would see)."""
        d: dict[str, Any] = {"type": self.TYPE, "v": self.VERSION}
        for f in dataclasses.fields(self):
            d[f.name] = getattr(self, f.name)
        return d


def register(cls: type[M]) -> type[M]:
    """Class decorator: compute the validation spec and register the message type."""
    hints = typing.get_type_hints(cls)
    spec = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        optional = False
        origin = get_origin(tp)
        if origin in (Union, types.UnionType):
            args = [a for a in get_args(tp) if a is not type(None)]
            optional = len(args) < len(get_args(tp))
            tp = args[0] if len(args) == 1 else tp
        has_default = (
            f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        )
        spec.append((f.name, tp, optional, f.metadata.get("check"), has_default))
    cls._SPEC = tuple(spec)
    cls._FREE_FORM = any(_holds_any(s[1]) for s in spec)
    if cls.TYPE in _REGISTRY:
        raise RuntimeError(f"duplicate message type {cls.TYPE}")
    _REGISTRY[cls.TYPE] = cls
    return cls


def _holds_any(tp: Any) -> bool:
    """Whether a field type lets values of any type in (`Any` at some depth, or a bare
    `dict` / `list` / `tuple`): numbers there are not checked by `from_dict`, so `decode`
    searches them for NaN and infinity."""
    if tp is Any or tp in (dict, list, tuple):
        return True
    return any(_holds_any(a) for a in get_args(tp))


def _type_ok(tp: Any, v: Any) -> tuple[bool, Any]:
    """(ok, converted value) for a value against a field type."""
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            return False, v
        f = float(v)  # (an int too large for a float: inf, refused below)
        return math.isfinite(f), f
    if tp is int:
        return (isinstance(v, int) and not isinstance(v, bool)), v
    if tp is bool:
        return isinstance(v, bool), v
    if tp is str:
        return isinstance(v, str), v
    if tp is bytes:
        return isinstance(v, bytes), v
    origin = get_origin(tp)
    if origin is list or origin is tuple:
        if not isinstance(v, list | tuple):
            return False, v
        (inner, *_rest) = get_args(tp)
        out = []
        for x in v:
            ok, cx = _type_ok(inner, x)
            if not ok:
                return False, v
            out.append(cx)
        return True, tuple(out) if origin is tuple else out
    if origin is dict or tp is dict:
        if not isinstance(v, dict):
            return False, v
        args = get_args(tp)
        if args:
            kt, vt = args
            out_d = {}
            for k, x in v.items():
                ok_k, ck = _type_ok(kt, k)
                ok_v, cx = (True, x) if vt is Any else _type_ok(vt, x)
                if not (ok_k and ok_v):
                    return False, v
                out_d[ck] = cx
            return True, out_d
        return True, v
    if tp is Any:
        return True, v
    return isinstance(v, tp), v


_REPR = reprlib.Repr()
_REPR.maxlevel = 3
_REPR.maxstring = 60
_REPR.maxother = 60


def _short(v: Any) -> str:
    """A short repr of a received value for an error message (bounded in length and depth:
    values come from the network, nested as deep as msgpack allows)."""
    return _REPR.repr(v)[:80]


def _nonfinite_field(d: dict[Any, Any]) -> str | None:
    """The first field of a decoded map holding a NaN or infinity at any depth, else None
    (iterative: nesting is as deep as the sender likes)."""
    for name, v in d.items():
        stack = [v]
        while stack:
            x = stack.pop()
            if isinstance(x, float):
                if not math.isfinite(x):
                    return str(name)
            elif isinstance(x, dict):
                stack.extend(x.keys())
                stack.extend(x.values())
            elif isinstance(x, list):
                stack.extend(x)
    return None


#: how a msgpack float64 / float32 whose exponent is all ones (NaN, inf) or nearly so begins:
#: payloads holding none of these need no search for non-finite numbers (the usual case)
_NONFINITE_MARKS = re.compile(rb"[\xca\xcb][\x7f\xff]")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def from_dict(d: Any, expect: type[M] | None = None) -> M:
    """Validate a decoded map into a message (of type `expect` when given)."""
    if not isinstance(d, dict):
        raise SchemaError("not_a_map", f"expected a msgpack map, got {type(d).__name__}")
    tname = d.get("type")
    cls = _REGISTRY.get(tname) if isinstance(tname, str) else None
    if cls is None:
        raise SchemaError(
            "unknown_type", f"field 'type': got {tname!r}, expected one of {sorted(_REGISTRY)}"
        )
    if expect is not None and cls is not expect:
        raise SchemaError("wrong_type", f"field 'type': got {tname!r}, expected {expect.TYPE!r}")
    ver = d.get("v")
    if ver != cls.VERSION:
        raise SchemaError("bad_version", f"{tname}: field 'v': got {ver!r}, expected {cls.VERSION}")
    kwargs: dict[str, Any] = {}
    for name, tp, optional, chk, has_default in cls._SPEC:
        v = d.get(name)
        if v is None:
            if optional or has_default:
                if name in d and not optional:
                    raise SchemaError(
                        "bad_field", f"{tname}: field {name!r}: got nil, expected {_type_name(tp)}"
                    )
                continue
            raise SchemaError(
                "missing_field", f"{tname}: field {name!r} is missing (expected {_type_name(tp)})"
            )
        tv = type(v)
        if tv is tp and tp is not float:  # (the usual case, without a call: int, str, bool)
            ok, cv = True, v
        elif tv is float and tp is float:
            ok, cv = math.isfinite(v), v
        else:
            try:
                ok, cv = _type_ok(tp, v)
            except OverflowError:  # (an int too large for a float)
                ok, cv = False, v
        if not ok:
            expected = _type_name(tp)
            if not isinstance(v, bool) and isinstance(v, int | float) and tp is float:
                expected = "a finite number"
            elif get_origin(tp) in (list, tuple, dict):
                expected += " (numbers finite)"
            raise SchemaError(
                "bad_field",
                f"{tname}: field {name!r}: got {type(v).__name__} {_short(v)}, expected {expected}",
            )
        if chk is not None and (type(chk) is not Range or not chk.lo <= cv <= chk.hi):
            why = chk(cv)  # (a Range compared inline first: a call costs more than the test)
            if why:
                raise SchemaError(
                    "bad_field", f"{tname}: field {name!r}: got {_short(cv)}, expected {why}"
                )
        kwargs[name] = cv
    return cls(**kwargs)  # type: ignore[return-value]


def decode(payload: bytes | bytearray | memoryview, expect: type[M] | None = None) -> M:
    """Decode and validate msgpack bytes; raises SchemaError with a reason and a clear message
    (and nothing else, whatever the bytes). Numbers are finite everywhere in a message, inside
    free-form maps too (`FixBatch.fixes`, `LiveMetrics.metrics`): a NaN would not survive a
    round trip (it equals nothing), and senders write nil for a missing value."""
    b = bytes(payload)
    try:
        d = msgpack.unpackb(b, raw=False, strict_map_key=False)
    except Exception as e:  # msgpack raises several unrelated types for bad input
        raise SchemaError(
            "not_msgpack", f"payload of {len(payload)} bytes is not msgpack: {e}"
        ) from e
    # typed fields' numbers are checked by from_dict; free-form maps are searched here (keys
    # a message does not have are ignored, whatever they hold)
    tname = d.get("type") if isinstance(d, dict) else None
    cls = _REGISTRY.get(tname) if isinstance(tname, str) else None
    if cls is not None and cls._FREE_FORM and _NONFINITE_MARKS.search(b):
        name = _nonfinite_field(d)
        if name is not None:
            raise SchemaError(
                "bad_field",
                f"{_short(d.get('type'))}: field {name[:40]!r}: holds a NaN or infinity, "
                "expected finite numbers (nil for a missing value)",
            )
    return from_dict(d, expect)


def message_types() -> dict[str, type[Message]]:
    """Every registered message type by name (for tests, the recorder's schemas, the README)."""
    return dict(_REGISTRY)


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """A JSON Schema of a message type (the recorder stores it beside msgpack channels)."""

    def js(tp: Any) -> dict[str, Any]:
        if tp is float:
            return {"type": "number"}
        if tp is int:
            return {"type": "integer"}
        if tp is bool:
            return {"type": "boolean"}
        if tp is str:
            return {"type": "string"}
        if tp is bytes:
            return {"type": "string", "contentEncoding": "binary"}
        o = get_origin(tp)
        if o in (list, tuple):
            return {"type": "array", "items": js(get_args(tp)[0])}
        return {"type": "object"}

    props: dict[str, Any] = {"type": {"const": cls.TYPE}, "v": {"const": cls.VERSION}}
    required = ["type", "v"]
    for name, tp, optional, _chk, has_default in cls._SPEC:
        s = js(tp)
        if optional:
            s = {"anyOf": [s, {"type": "null"}]}
        props[name] = s
        if not (optional or has_default):
            required.append(name)
    return {
        "title": f"navtest.{cls.TYPE}",
        "type": "object",
        "properties": props,
        "required": required,
    }


# ------------------------------------------------------------------------- the messages


@register
@dataclass(frozen=True, slots=True)
class RtcmCorrection(Message):
    """RTCM3 frames of one epoch from a base, each byte-exact as received (CRC included)."""

    TYPE: ClassVar[str] = "rtcm"
    base: str
    seq: int = check(_nonneg)
    t_pub_ns: int = check(_nonneg)
    frames: list[bytes] = field(default_factory=list)
    #: RTCM message number of each frame, same order
    msg_types: list[int] = field(default_factory=list)


@register
@dataclass(frozen=True, slots=True)
class Fix(Message):
    """One position fix of a rover (one receiver epoch)."""

    TYPE: ClassVar[str] = "fix"
    rover: str
    seq: int = check(Range(0, I64_MAX))
    t_gnss_ns: int = check(Range(0, I64_MAX))
    t_pub_ns: int = check(Range(0, I64_MAX))
    lat_deg: float = check(Range(-90.0, 90.0))
    lon_deg: float = check(Range(-180.0, 360.0))
    h_m: float = 0.0
    #: NMEA GGA quality: 0 invalid, 1 single, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 DR
    quality: int = check(Range(0, 9), 0)
    sats: int | None = check(Range(0, I16_MAX), None)
    hdop: float | None = None
    h_acc_m: float | None = None
    speed_mps: float | None = None
    course_deg: float | None = None
    corr_age_s: float | None = None
    base: str | None = None


@register
@dataclass(frozen=True, slots=True)
class FixBatch(Message):
    """Several fixes of one rover at once (journal backfill); each item is a Fix map."""

    TYPE: ClassVar[str] = "fix_batch"
    rover: str
    t_pub_ns: int = check(_nonneg)
    fixes: list[dict[str, Any]] = field(default_factory=list)


@register
@dataclass(frozen=True, slots=True)
class BaseStatus(Message):
    """Base station status, about once a second."""

    TYPE: ClassVar[str] = "base_status"
    base: str
    t_pub_ns: int = check(_nonneg)
    source: str = ""
    #: connected | reconnecting | stopped | sim
    state: str = check(
        _one_of("connected", "reconnecting", "stopped", "sim", "starting"), "starting"
    )
    antenna_lat_deg: float | None = None
    antenna_lon_deg: float | None = None
    antenna_h_m: float | None = None
    #: RTCM message number (as a string) -> frames per second over the last window
    msg_rates_hz: dict[str, float] = field(default_factory=dict)
    bytes_per_s: float = 0.0
    frames_ok: int = 0
    frames_dropped: int = 0
    #: error reason -> count since start
    errors: dict[str, int] = field(default_factory=dict)
    detail: str = ""
    #: true while the demo's scripted outage holds corrections back
    outage: bool = False
    #: times the source's link came back after a failure; its last failure ("" if none)
    source_reconnects: int = 0
    source_error: str = ""
    #: Zenoh links of the process: connected | disconnected ("" when not told); returns
    #: after losing every link; the last link lost
    zenoh_state: str = ""
    zenoh_reconnects: int = 0
    zenoh_error: str = ""


@register
@dataclass(frozen=True, slots=True)
class RoverStatus(Message):
    """Rover agent status, about once a second."""

    TYPE: ClassVar[str] = "rover_status"
    rover: str
    t_pub_ns: int = check(_nonneg)
    source: str = ""
    #: receiver link: connected | reconnecting | sim | stopped
    link_state: str = "connected"
    #: correction stream: fresh | stale | none
    corrections: str = check(_one_of("fresh", "stale", "none"), "none")
    corr_age_s: float | None = None
    base: str | None = None
    #: solution type name -> fixes since start
    counts: dict[str, int] = field(default_factory=dict)
    #: reject reason -> count since start
    rejects: dict[str, int] = field(default_factory=dict)
    fixes_published: int = 0
    last_seq: int = -1
    journal: str | None = None
    #: journal backfill served (requests, fixes_from_ring, fixes_from_journal, error_*)
    backfill: dict[str, int] = field(default_factory=dict)
    #: times the receiver link came back after a failure; its last failure ("" if none)
    source_reconnects: int = 0
    source_error: str = ""
    #: Zenoh links of the process: connected | disconnected ("" when not told); returns
    #: after losing every link; the last link lost
    zenoh_state: str = ""
    zenoh_reconnects: int = 0
    zenoh_error: str = ""


@register
@dataclass(frozen=True, slots=True)
class Control(Message):
    """Run control request for one rover (from `navtest run` or the viewer)."""

    TYPE: ClassVar[str] = "control"
    rover: str
    action: str = check(_one_of("start", "stop"))
    t_pub_ns: int = check(_nonneg)
    sender: str = ""


@register
@dataclass(frozen=True, slots=True)
class LiveMetrics(Message):
    """Live metrics of a rover's current (or last) run, at least twice a second."""

    TYPE: ClassVar[str] = "live"
    rover: str
    run: int
    #: idle | running | finished
    state: str = check(_one_of("idle", "running", "finished"))
    t_pub_ns: int = check(_nonneg)
    #: the run report as far as it goes (same keys as a final run report)
    metrics: dict[str, Any] = field(default_factory=dict)
    last_fix_t_ns: int | None = None
    last_seq: int | None = None
    #: latest position in the trial ENU frame and its signed error (m), for viewers
    east_m: float | None = None
    north_m: float | None = None
    error_m: float | None = None
    #: optional: signed error (m) of every fix evaluated since the previous LiveMetrics of this
    #: rover, as parallel lists of fix seq and error, so a viewer colours each fix exactly
    recent_seq: list[int] | None = None
    recent_error_m: list[float] | None = None


@register
@dataclass(frozen=True, slots=True)
class FinalReport(Message):
    """The final report of one finished run (`report` is the JSON run object)."""

    TYPE: ClassVar[str] = "final"
    rover: str
    run: int
    t_pub_ns: int = check(_nonneg)
    report: dict[str, Any] = field(default_factory=dict)
    #: 0 for the first report of a run; 1, 2, ... each time late fixes (a journal backfill)
    #: revised it (the latest revision supersedes the earlier ones)
    revision: int = check(_nonneg, 0)


@register
@dataclass(frozen=True, slots=True)
class EvaluatorStatus(Message):
    """Evaluator process status: rovers seen, unknown rovers, rejects."""

    TYPE: ClassVar[str] = "evaluator_status"
    evaluator: str
    t_pub_ns: int = check(_nonneg)
    rovers: list[str] = field(default_factory=list)
    unknown_rovers: list[str] = field(default_factory=list)
    rejects: dict[str, int] = field(default_factory=dict)
    fixes_total: int = 0
    fixes_per_s: float = 0.0
    #: journal backfill and final-report revision counters (evaluator.backfill), all rovers
    backfill: dict[str, int] = field(default_factory=dict)
    #: failures of one rover's or run's computation since start, by where (`final`, `live`,
    #: `shutdown`): each cost that rover's report or live metrics only, the others went on
    errors: dict[str, int] = field(default_factory=dict)
    #: the main loop since the last status: `passes`; `pass_max_ms`, its longest pass (work,
    #: not the pauses between passes); `input_lag_max_ms`, the oldest the newest fix read in a
    #: pass was (the evaluator's clock minus the fix's t_pub_ns: it includes any offset
    #: between the rover's clock and this one); `due_max`, the most rovers' live metrics due
    #: at once. A long pass is time lost here; a large lag with short passes is time lost
    #: before the fixes reached this process (network, router, the sender)
    loop: dict[str, float] = field(default_factory=dict)
