"""Fuzz target: the wire decoder (`navtest.schema.decode`).

Two properties, over every registered message type:
- every valid message survives an encode/decode round trip (equal, field for field);
- nothing but `SchemaError` escapes `decode`, whatever the bytes (garbage, valid msgpack of
  any shape, valid messages with one field replaced, truncated or bit-flipped encodings),
  and whatever `decode` accepts survives the round trip too.

The three tiers (default run, CI, `make fuzz`) come from `tests.fuzz.fuzzing.fuzz_tests`."""

from __future__ import annotations

import math
import types
import typing
from typing import Any, Union, get_args, get_origin

import msgpack
import pytest
from hypothesis import strategies as st

from navtest import schema
from navtest.errors import SchemaError
from tests.fuzz.fuzzing import fuzz_tests

TYPES = schema.message_types()
_I64 = (1 << 63) - 1

_text = st.text(max_size=12)
_finite = st.floats(allow_nan=False, allow_infinity=False)
#: what a free-form map (`dict[str, Any]`) holds on the wire: msgpack's own types, numbers
#: finite, maps keyed by strings
_json = st.recursive(
    st.none() | st.booleans() | st.integers(-(1 << 63), (1 << 64) - 1) | _finite | _text
    | st.binary(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(_text, inner, max_size=4),
    max_leaves=12,
)  # fmt: skip


def _value(tp: Any, chk: Any) -> st.SearchStrategy[Any]:
    """Valid values of one field type that pass its check (filtered by the check itself)."""
    origin = get_origin(tp)
    if tp is int:
        base: st.SearchStrategy[Any] = st.integers(0, _I64) | st.integers(-1000, 1000)
    elif tp is float:
        base = _finite | st.floats(-400.0, 400.0)
    elif tp is bool:
        base = st.booleans()
    elif tp is str:
        base = _text
        if chk is not None and chk("\0") is not None:  # a choice among names
            choices = [c.strip() for c in chk("\0").removeprefix("one of ").split("|")]
            base = st.sampled_from(choices)
    elif tp is bytes:
        base = st.binary(max_size=40)
    elif origin in (list, tuple):
        base = st.lists(_value(get_args(tp)[0], None), max_size=5)
    elif origin is dict or tp is dict:
        args = get_args(tp)
        vt = args[1] if args else Any
        base = st.dictionaries(_text, _json if vt is Any else _value(vt, None), max_size=5)
    elif tp is Any:
        base = _json
    else:
        raise AssertionError(f"no strategy for {tp}")
    if chk is not None:
        base = base.filter(lambda v: chk(v) is None)
    return base


def _field(tp: Any, chk: Any) -> st.SearchStrategy[Any]:
    if get_origin(tp) in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return st.none() | _value(args[0], chk)
    return _value(tp, chk)


def message(cls: type[schema.Message]) -> st.SearchStrategy[schema.Message]:
    """Valid messages of one type (every field within its type and check)."""
    hints = typing.get_type_hints(cls)
    fields = {name: _field(hints[name], chk) for name, _tp, _opt, chk, _d in cls._SPEC}
    return st.builds(cls, **fields)


any_message = st.sampled_from(sorted(TYPES)).flatmap(lambda t: message(TYPES[t]))


def _same(a: Any, b: Any) -> bool:
    return a == b and type(a) is type(b)


def check_round_trip(m: schema.Message) -> None:
    b = m.encode()
    got = schema.decode(b)
    assert _same(got, m), (m, got)
    assert got.encode() == b
    assert schema.decode(b, type(m)) == m


def check_decode(payload: bytes) -> None:
    """`decode` returns a message (which then round-trips) or raises SchemaError, only."""
    try:
        m = schema.decode(payload)
    except SchemaError as e:
        assert e.reason and str(e)
        return
    check_round_trip(m)


# ------------------------------------------------------------------------ inputs


_nonfinite = st.recursive(
    st.sampled_from([math.nan, math.inf, -math.inf]),
    lambda inner: (
        st.lists(inner, min_size=1, max_size=2)
        | st.dictionaries(_text, inner, min_size=1, max_size=2)
    ),
    max_leaves=3,
)


def _flip(draw: st.DrawFn, b: bytes) -> bytes:
    if not b:
        return b
    out = bytearray(b)
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(out) - 1))
        out[i] ^= 1 << draw(st.integers(0, 7))
    return bytes(out)


def _replace_field(draw: st.DrawFn, m: schema.Message) -> bytes:
    d = m.to_dict()
    name = draw(st.sampled_from(sorted(d)))
    d[name] = draw(
        _json | st.floats() | st.just(math.nan) | st.integers(-(1 << 64), 1 << 70)
        | st.lists(st.floats(), max_size=3)
        | st.dictionaries(st.integers() | _text, st.floats() | _json, max_size=3)
    )  # fmt: skip
    try:
        return msgpack.packb(d, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return m.encode()


@st.composite
def hostile(draw: st.DrawFn) -> bytes:
    """Bytes as a peer without access control might send them."""
    kinds = ["garbage", "shape", "field", "nonfinite", "flip", "truncate", "nested"]
    kind = draw(st.sampled_from(kinds))
    if kind == "garbage":
        return draw(st.binary(max_size=200))
    if kind == "shape":
        v = draw(_json | st.lists(_json) | st.floats())
        return msgpack.packb(v, use_bin_type=True)
    if kind == "nested":  # as deep as msgpack lets a sender nest
        depth = draw(st.integers(1, 3000))
        inner = draw(st.sampled_from([b"\x91", b"\x81\xa1k"]))
        return b"\x83\xa4type\xa3fix\xa1v\x01\xa5rover" + inner * depth + b"\xc0"
    m = draw(any_message)
    if kind == "field":
        return _replace_field(draw, m)
    if kind == "nonfinite":  # a NaN or infinity somewhere inside one field
        d = m.to_dict()
        d[draw(st.sampled_from(sorted(d)))] = draw(_nonfinite)
        try:
            return msgpack.packb(d, use_bin_type=True, use_single_float=draw(st.booleans()))
        except OverflowError:  # (a double too large for float32)
            return msgpack.packb(d, use_bin_type=True)
    b = m.encode()
    if kind == "flip":
        return _flip(draw, b)
    return b[: draw(st.integers(0, max(0, len(b) - 1)))]


# ------------------------------------------------------------------------ targets

test_every_valid_message_round_trips, test_round_trip_ci, test_round_trip_long = fuzz_tests(
    any_message, check_round_trip
)
test_decode_raises_only_schema_error, test_decode_ci, test_decode_long = fuzz_tests(
    hostile(), check_decode
)


def test_fix_batch_with_a_nan_in_an_item_is_refused_with_a_reason() -> None:
    """The fuzz finding: a FixBatch whose free-form items held a NaN decoded, and then did
    not equal itself after a round trip. Non-finite numbers are refused anywhere."""
    fix = schema.Fix(rover="r1", seq=1, t_gnss_ns=5, t_pub_ns=6, lat_deg=1.0, lon_deg=2.0)
    item = {**fix.to_dict(), "hdop": math.nan}
    b = msgpack.packb({"type": "fix_batch", "v": 1, "rover": "r1", "t_pub_ns": 1,
                       "fixes": [fix.to_dict(), item]})  # fmt: skip
    with pytest.raises(SchemaError, match=r"'fixes'.*NaN or infinity") as ei:
        schema.decode(b)
    assert ei.value.reason == "bad_field"
    good = schema.FixBatch(rover="r1", t_pub_ns=1, fixes=[fix.to_dict()])
    check_round_trip(good)
    # the same rule in typed maps (a status's rates) and for float32 on the wire
    st_ = {"type": "base_status", "v": 1, "base": "b", "t_pub_ns": 1,
           "msg_rates_hz": {"1005": math.inf}}  # fmt: skip
    with pytest.raises(SchemaError, match="msg_rates_hz"):
        schema.decode(msgpack.packb(st_))
    f32 = msgpack.packb({"type": "fix_batch", "v": 1, "rover": "r1", "t_pub_ns": 1,
                         "fixes": [{"x": 0.0}]}, use_single_float=True)  # fmt: skip
    assert schema.decode(f32) is not None
    with pytest.raises(SchemaError, match="NaN"):
        schema.decode(f32.replace(b"\xca\x00\x00\x00\x00", b"\xca\x7f\xc0\x00\x00"))
