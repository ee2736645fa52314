"""Every wire message, defined once (the one schema module).

Each message is a msgpack map with two envelope keys, ``"type"`` (the message type name) and
``"v"`` (its schema version), plus the message's own fields by name. Times are integer
nanoseconds since the Unix epoch, angles in degrees, distances in metres. Optional fields may
be absent or nil. Unknown extra keys are ignored (forward compatible); a missing, mistyped or
out-of-range field raises `SchemaError` whose message names the field and what was expected,
and whose `reason` is a short counter key.

Outsiders need nothing of ours: ``msgpack.unpackb(payload)`` gives a plain dict.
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
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar, Union, get_args, get_origin

import msgpack

from navtest.errors import SchemaError

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    from navtest.fixes import FixArray

ENCODING = "application/msgpack"

M = TypeVar("M", bound="Message")

_REGISTRY: dict[str, type[Message]] = {}


def _range(lo: float, hi: float) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if lo <= v <= hi else f"a value in [{lo}, {hi}]"

    return check


def _nonneg(v: Any) -> str | None:
    return None if v >= 0 else "a value >= 0"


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
    if cls.TYPE in _REGISTRY:
        raise RuntimeError(f"duplicate message type {cls.TYPE}")
    _REGISTRY[cls.TYPE] = cls
    return cls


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
_NONFINITE_MARKS = (b"\xcb\x7f", b"\xcb\xff", b"\xca\x7f", b"\xca\xff")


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
        if name not in d or d[name] is None:
            if optional or has_default:
                if name in d and not optional:
                    raise SchemaError(
                        "bad_field", f"{tname}: field {name!r}: got nil, expected {_type_name(tp)}"
                    )
                continue
            raise SchemaError(
                "missing_field", f"{tname}: field {name!r} is missing (expected {_type_name(tp)})"
            )
        v = d[name]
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
        if chk is not None:
            why = chk(cv)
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
    if isinstance(d, dict) and any(m in b for m in _NONFINITE_MARKS):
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
    seq: int = check(_nonneg)
    t_gnss_ns: int = check(_nonneg)
    t_pub_ns: int = check(_nonneg)
    lat_deg: float = check(_range(-90.0, 90.0))
    lon_deg: float = check(_range(-180.0, 360.0))
    h_m: float = 0.0
    #: NMEA GGA quality: 0 invalid, 1 single, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 DR
    quality: int = check(_range(0, 9), 0)
    sats: int | None = None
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


# ----------------------------------------------------------------------------- query selectors
# The selector parameters of a journal backfill request (`get` on keys.rover_journal):
# built by the evaluator, parsed by the rover, defined here once like the messages.

#: the widest seq range one request may ask for (about 3 h at 10 Hz)
MAX_REQUEST_SPAN = 100_000
_I64_MAX = (1 << 63) - 1
_INT_RE = re.compile(r"[0-9]{1,19}")


@dataclass(frozen=True)
class BackfillRequest:
    """One backfill request: seqs `from_seq..to_seq` (inclusive), optionally only fixes with
    `after_t_ns < t_gnss_ns < before_t_ns` (GNSS ns), and whether to republish them."""

    from_seq: int
    to_seq: int
    after_t_ns: int | None = None
    before_t_ns: int | None = None
    publish: bool = False

    @property
    def span(self) -> int:
        """Number of seqs asked for."""
        return self.to_seq - self.from_seq + 1

    def admits(self, seq: int, t_gnss_ns: int) -> bool:
        """Whether a fix with this seq and GNSS time (ns) answers the request."""
        return (
            self.from_seq <= seq <= self.to_seq
            and (self.after_t_ns is None or t_gnss_ns > self.after_t_ns)
            and (self.before_t_ns is None or t_gnss_ns < self.before_t_ns)
        )

    def parameters(self) -> str:
        """The selector parameters of this request (what `parse_request` reads back)."""
        out = [f"from={self.from_seq}", f"to={self.to_seq}"]
        if self.after_t_ns is not None:
            out.append(f"after={self.after_t_ns}")
        if self.before_t_ns is not None:
            out.append(f"before={self.before_t_ns}")
        if self.publish:
            out.append("publish=1")
        return ";".join(out)


def _int_param(name: str, value: str) -> int:
    if not _INT_RE.fullmatch(value):
        raise SchemaError(
            "bad_param", f"parameter {name}={value!r:.40}: expected a non-negative integer"
        )
    v = int(value)
    if v > _I64_MAX:
        raise SchemaError("bad_param", f"parameter {name}={value}: expected a value < 2^63")
    return v


def parse_request(params: str, *, max_span: int = MAX_REQUEST_SPAN) -> BackfillRequest:
    """Parse selector parameters (`from=..;to=..[;after=..][;before=..][;publish=0|1]`).

    Returns the request; raises SchemaError with reason `missing_param`, `bad_param` (not an
    integer, a repeated key, a bad publish flag) or `bad_range` (from > to, a range wider than
    `max_span`, after >= before). Unknown keys are ignored (forward compatible)."""
    got: dict[str, str] = {}
    for part in params.split(";"):
        if not part:
            continue
        k, sep, v = part.partition("=")
        if not sep:
            v = ""
        if k in got:
            raise SchemaError("bad_param", f"parameter {k!r} given twice in {params!r:.80}")
        got[k] = v
    for k in ("from", "to"):
        if k not in got:
            raise SchemaError(
                "missing_param", f"parameter {k!r} is missing (expected from=<seq>;to=<seq>)"
            )
    lo, hi = _int_param("from", got["from"]), _int_param("to", got["to"])
    if lo > hi:
        raise SchemaError("bad_range", f"from={lo} > to={hi}: expected from <= to")
    if hi - lo + 1 > max_span:
        raise SchemaError(
            "bad_range", f"from={lo};to={hi}: {hi - lo + 1} seqs, expected at most {max_span}"
        )
    after = _int_param("after", got["after"]) if "after" in got else None
    before = _int_param("before", got["before"]) if "before" in got else None
    if after is not None and before is not None and after >= before:
        raise SchemaError("bad_range", f"after={after} >= before={before}: expected after < before")
    pub = got.get("publish", "0")
    if pub not in ("0", "1", "true", "false"):
        raise SchemaError("bad_param", f"parameter publish={pub!r:.20}: expected 0 or 1")
    return BackfillRequest(lo, hi, after, before, pub in ("1", "true"))


# ------------------------------------------------------------------ batch decoding of fixes
# Many fix payloads at once into columns: the recording reader's path (and the live
# evaluator's and the journal's to adopt). The result is exactly that of `decode(p, Fix)` on
# each payload: payloads in the canonical layout that `Fix.encode()` writes (every key in
# field order, plain scalar values) are decoded together with numpy, checked against the same
# validators; anything else, and any row a vectorised check refuses, goes through `decode`,
# which gives the one error (a SchemaError with its reason) for the rows it rejects.


@dataclass(frozen=True)
class DecodedFixes:
    """Fixes decoded from a batch of payloads, per rover, in payload order.

    `fixes[rover]` the fixes (units as in `navtest.fixes`), `t_pub_ns[rover]` their publish
    times (ns since the Unix epoch), `index[rover]` the position of each in the batch;
    `rejects` (position in the batch, the SchemaError) of every payload that failed."""

    fixes: dict[str, FixArray]
    t_pub_ns: dict[str, npt.NDArray[np.int64]]
    index: dict[str, npt.NDArray[np.int64]]
    rejects: list[tuple[int, SchemaError]]


def _fix_layout(p: bytes) -> tuple[int, dict[str, tuple[int, int, int]], list[int]] | None:
    """The canonical layout of one fix payload: (length, field -> (value offset, msgpack type
    byte, value width), offsets of the structure bytes that must match), or None when the
    payload is not a map of Fix fields with plain scalar values in field order."""
    names = ["type", "v"] + [s[0] for s in Fix._SPEC]
    types_ = {s[0]: (s[1], s[2]) for s in Fix._SPEC}
    try:
        head = (
            bytes([0x80 | len(names)])
            if len(names) < 16
            else b"\xde" + len(names).to_bytes(2, "big")
        )
        if p[: len(head)] != head:
            return None
        pos, fixed, fields_ = len(head), list(range(len(head))), {}
        for name in names:
            key = bytes([0xA0 | len(name)]) + name.encode()
            if p[pos : pos + len(key)] != key:
                return None
            fixed.extend(range(pos, pos + len(key)))
            pos += len(key)
            t = p[pos]
            if name == "type":
                if p[pos : pos + 4] != b"\xa3fix":
                    return None
                fixed.extend(range(pos, pos + 4))
                pos += 4
                continue
            if name == "v":
                if t != Fix.VERSION:
                    return None
                fixed.append(pos)
                pos += 1
                continue
            tp, optional = types_[name]
            if t <= 0x7F and tp in (int, float):
                width = -1  # a positive fixint: the type byte is the value
            elif t == 0xC0 and optional:
                width = 0
            elif 0xA0 <= t <= 0xBF and tp is str:
                width = t & 0x1F
            elif t in (0xCC, 0xCD, 0xCE, 0xCF, 0xD0, 0xD1, 0xD2, 0xD3) and tp in (int, float):
                width = 1 << (t & 0x03)
            elif t in (0xCA, 0xCB) and tp is float:
                width = 4 if t == 0xCA else 8
            else:
                return None
            if width != -1:
                fixed.append(pos)
            fields_[name] = (pos, t, width)
            pos += 1 + max(width, 0)
        if pos != len(p):
            return None
    except IndexError:
        return None
    return pos, fields_, fixed


def _fix_value_column(mat: Any, pos: int, t: int, width: int) -> Any:
    """One field's values of every row of a payload matrix (rows of one layout), as int64
    or float64 (nil: None)."""
    import numpy as np

    if width == -1:
        return mat[:, pos].astype(np.int64)
    if width == 0:
        return None
    raw = np.ascontiguousarray(mat[:, pos + 1 : pos + 1 + width])
    if t in (0xCA, 0xCB):
        return raw.view(f">f{width}").ravel().astype(np.float64)
    kind = "i" if t >= 0xD0 else "u"
    v = raw.view(f">{kind}{width}").ravel()
    if kind == "u" and width == 8:
        v = np.minimum(v, np.uint64(2**63 - 1))  # too large for int64: the check refuses
    return v.astype(np.int64)


def _vector_check(name: str, chk: Callable[[Any], str | None], v: Any) -> Any:
    """Rows whose value passes the field's validator `chk`, tested on the values in bulk:
    range and sign validators are probed once for their bounds; any other validator runs on
    each distinct value."""
    import numpy as np

    bounds = _probe_bounds(chk)
    if bounds is not None:
        lo, hi = bounds
        return (v >= lo) & (v <= hi)
    uniq, inv = np.unique(v, return_inverse=True)
    ok_u = np.array([chk(x.item()) is None for x in uniq], dtype=bool)
    return ok_u[inv]


_BOUNDS: dict[int, tuple[float, float] | None] = {}


def _probe_bounds(chk: Callable[[Any], str | None]) -> tuple[float, float] | None:
    """(lo, hi) when `chk` accepts exactly the closed interval [lo, hi] of the fix value
    ranges we know (`_range`, `_nonneg`), else None."""
    key = id(chk)
    if key in _BOUNDS:
        return _BOUNDS[key]
    found: tuple[float, float] | None = None
    for lo, hi in ((0.0, math.inf), (-90.0, 90.0), (-180.0, 360.0), (0.0, 9.0)):
        probes_in = [lo, hi] if math.isfinite(hi) else [lo, 1e18]
        probes_out = [math.nextafter(lo, -math.inf)]
        if math.isfinite(hi):
            probes_out.append(math.nextafter(hi, math.inf))
        try:
            if all(chk(x) is None for x in probes_in) and all(
                chk(x) is not None for x in probes_out
            ):
                found = (lo, hi)
                break
        except Exception:  # a validator for another kind of value
            break
    _BOUNDS[key] = found
    return found


def _str_column(
    mat: Any, fld: tuple[int, int, int], chk: Callable[[Any], str | None] | None
) -> tuple[list[str], Any, Any]:
    """A string field of every row of a payload matrix: (its distinct values, each row's
    index into them, rows whose value is valid UTF-8 and passes the validator `chk`)."""
    import numpy as np

    pos, _t, width = fld
    raw = np.ascontiguousarray(mat[:, pos + 1 : pos + 1 + width])
    uniq, inv = np.unique(raw.view(f"V{width}").ravel(), return_inverse=True)
    names: list[str] = []
    good_u = np.zeros(len(uniq), dtype=bool)
    for k, u in enumerate(uniq.tolist()):
        try:
            name = bytes(u).decode("utf-8")
        except UnicodeDecodeError:
            name = ""
        else:
            good_u[k] = chk is None or chk(name) is None
        names.append(name)
    return names, inv.astype(np.int64), good_u[inv]


def _too_large(f: Fix) -> str:
    """Which field of a valid Fix does not fit its FixArray column."""
    import numpy as np

    from navtest.fixes import COLUMNS

    for name, col in (("t_gnss_ns", "t_ns"), ("seq", "seq"), ("sats", "sats")):
        v = getattr(f, name)
        info = np.iinfo(np.dtype(COLUMNS[col][0]))
        if v is not None and not info.min <= v <= info.max:
            return f"field {name!r}: got {v}, expected a value in [{info.min}, {info.max}]"
    return f"field 't_pub_ns': got {f.t_pub_ns}, expected a value below 2^63"


def decode_fixes(
    data: bytes, start: npt.NDArray[np.int64], end: npt.NDArray[np.int64]
) -> DecodedFixes:
    """Decode the fix payloads `data[start[i]:end[i]]` (numpy int64 offsets) at once.

    Returns a DecodedFixes (per rover, payload order) equal to calling `decode(p, Fix)` on
    each payload; rejected payloads come with their SchemaError."""
    import numpy as np

    from navtest.fixes import COLUMNS, FixArray

    n = len(start)
    buf = np.frombuffer(data, dtype=np.uint8)
    start = np.asarray(start, dtype=np.int64)
    end = np.asarray(end, dtype=np.int64)
    to_col = {"t_gnss_ns": "t_ns", **{c: c for c in COLUMNS if c != "t_ns"}}
    cols = {c: np.full(n, fill, dtype=dt) for c, (dt, fill) in COLUMNS.items()}
    t_pub = np.zeros(n, dtype=np.int64)
    by_rover: dict[str, list[Any]] = {}
    general: list[Any] = []
    remaining = np.arange(n)
    lengths = end - start
    for _template in range(64):  # more layouts than this at once: the rest one by one
        if not remaining.size:
            break
        i0 = int(remaining[0])
        tmpl = data[start[i0] : end[i0]]
        lay = _fix_layout(tmpl)
        if lay is None:
            general.append(remaining[:1])
            remaining = remaining[1:]
            continue
        length, flds, fixed = lay
        cand = remaining[lengths[remaining] == length]
        # rows of this length as a matrix: one strided view, one gather
        win = np.lib.stride_tricks.as_strided(
            buf, shape=(max(len(buf) - length + 1, 0), length), strides=(1, 1), writeable=False
        )
        mat = win[start[cand]]
        fx = np.asarray(fixed, dtype=np.int64)
        tb = np.frombuffer(tmpl, dtype=np.uint8)
        same = np.all(mat[:, fx] == tb[fx][None, :], axis=1)
        for pos, _t, width in flds.values():
            if width == -1:  # a fixint's type byte is its value: any byte below 0x80
                same &= mat[:, pos] <= 0x7F
        rows, mat = cand[same], mat[same]
        taken = np.zeros(n, dtype=bool)
        taken[rows] = True
        remaining = remaining[~taken[remaining]]
        ok = np.ones(len(rows), dtype=bool)
        vals: dict[str, Any] = {}
        for name, tp, _optional, chk, _d in Fix._SPEC:
            if name not in flds or tp is str:
                continue
            pos, t, width = flds[name]
            v = _fix_value_column(mat, pos, t, width)
            if v is None:
                continue
            if tp is float:
                v = v.astype(np.float64)  # an integer in a float field is that number
            if t == 0xCF:
                ok &= v < 2**63 - 1  # clamped above: the general path says why
            if v.dtype == np.float64:
                ok &= np.isfinite(v)
            else:
                info = np.iinfo(np.dtype(COLUMNS[to_col[name]][0] if name in to_col else np.int64))
                ok &= (v >= info.min) & (v <= info.max)
            if chk is not None:
                ok &= _vector_check(name, chk, v)
            vals[name] = v
        rover_names: list[str] = []
        inv = np.zeros(len(rows), dtype=np.int64)
        for name, tp, _optional, chk, _d in Fix._SPEC:
            if tp is not str or flds[name][2] == 0:
                continue
            names_, codes, good = _str_column(mat, flds[name], chk)
            ok &= good
            if name == "rover":
                rover_names, inv = names_, codes
        general.append(rows[~ok])
        rows, inv = rows[ok], inv[ok]
        for name, v in vals.items():
            if name == "t_pub_ns":
                t_pub[rows] = v[ok]
            elif name in to_col:
                cols[to_col[name]][rows] = v[ok]
        for k in np.unique(inv).tolist():
            by_rover.setdefault(rover_names[k], []).append(rows[inv == k])
    general.append(remaining)
    rejects: list[tuple[int, SchemaError]] = []
    for i in np.concatenate(general).tolist():
        try:
            f = decode(data[start[i] : end[i]], Fix)
        except SchemaError as e:
            rejects.append((i, e))
            continue
        try:
            for name, col in to_col.items():
                v = getattr(f, name)
                if v is not None:
                    cols[col][i] = v
            t_pub[i] = f.t_pub_ns
        except OverflowError:  # valid for the schema, too large for its column
            rejects.append((i, SchemaError("bad_field", f"fix: {_too_large(f)}")))
            continue
        by_rover.setdefault(f.rover, []).append(np.array([i], dtype=np.int64))
    fixes: dict[str, FixArray] = {}
    pubs: dict[str, npt.NDArray[np.int64]] = {}
    index: dict[str, npt.NDArray[np.int64]] = {}
    for rover, parts in by_rover.items():
        idx = np.sort(np.concatenate(parts))
        fixes[rover] = FixArray(**{c: a[idx] for c, a in cols.items()})
        pubs[rover] = t_pub[idx]
        index[rover] = idx
    rejects.sort(key=lambda r: r[0])
    return DecodedFixes(fixes, pubs, index, rejects)
