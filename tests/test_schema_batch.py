"""`navtest.fixdecode.decode_fixes` (many fix payloads at once) equals `schema.decode` on each:
the same fixes, the same rejects with the same reasons, for any mix of value encodings."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navtest import fixdecode, schema

T0 = 1_780_272_000_000_000_000

ints = st.one_of(st.integers(-5, 300), st.integers(0, 2**64 - 1), st.integers(-(2**63), -1))
floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-200, 400))
fix_maps = st.fixed_dictionaries(
    {
        "type": st.sampled_from(["fix", "fix", "fix", "rtcm"]),
        "v": st.sampled_from([1, 1, 1, 2]),
        "rover": st.one_of(st.sampled_from(["r1", "r2", "r\x00", "r\n", ""]), st.integers(0, 3)),
        "seq": ints,
        "t_gnss_ns": st.one_of(st.just(T0), ints),
        "t_pub_ns": st.one_of(st.just(T0), ints),
        "lat_deg": st.one_of(st.floats(-90, 90), floats),
        "lon_deg": st.one_of(st.floats(-180, 360), floats),
        "h_m": floats,
        "quality": st.one_of(st.integers(0, 9), ints),
        "sats": st.one_of(st.none(), st.integers(0, 40), ints),
        "hdop": st.one_of(st.none(), floats),
        "h_acc_m": st.one_of(st.none(), floats),
        "speed_mps": st.one_of(st.none(), floats),
        "course_deg": st.one_of(st.none(), floats),
        "corr_age_s": st.one_of(st.none(), floats),
        "base": st.one_of(st.none(), st.sampled_from(["b1", "base"]), st.integers(0, 1)),
    }
)


def payload(d: dict[str, Any], drop: int) -> bytes:
    """The map packed in field order (the canonical layout), or with one key dropped."""
    if drop >= 0:
        d = {k: v for i, (k, v) in enumerate(d.items()) if i != drop % len(d)}
    return bytes(msgpack.packb(d))


@settings(max_examples=150, deadline=None, derandomize=True)
@given(st.lists(st.tuples(fix_maps, st.integers(-40, 20), st.booleans()), min_size=1, max_size=40))
def test_decode_fixes_equals_decode(items: list[tuple[dict[str, Any], int, bool]]) -> None:
    valid = schema.Fix(rover="r1", seq=1, t_gnss_ns=T0, t_pub_ns=T0, lat_deg=1.0, lon_deg=2.0)
    ps: list[bytes] = []
    for d, drop, good in items:
        ps.append(valid.encode() if good else payload(d, drop))  # many rows of one layout
    ps.append(b"\xc1 not msgpack")
    ends = np.cumsum([len(p) for p in ps]).astype(np.int64)
    starts = ends - np.array([len(p) for p in ps], dtype=np.int64)
    got = fixdecode.decode_fixes(b"".join(ps), starts, ends)
    rejects = dict(got.rejects)
    rows: dict[int, tuple[str, int]] = {}
    for rover, idx in got.index.items():
        for j, i in enumerate(idx.tolist()):
            rows[i] = (rover, j)
    for i, p in enumerate(ps):
        try:
            f = schema.decode(p, schema.Fix)
        except schema.SchemaError as e:
            assert i in rejects and rejects[i].reason == e.reason, (i, p)
            continue
        assert i not in rejects, (i, rejects[i])  # the schema bounds every column
        rover, j = rows[i]
        fx = got.fixes[rover]
        assert rover == f.rover
        assert fx.seq[j] == f.seq and fx.t_ns[j] == f.t_gnss_ns
        assert got.t_pub_ns[rover][j] == f.t_pub_ns
        assert fx.lat_deg[j] == f.lat_deg and fx.lon_deg[j] == f.lon_deg and fx.h_m[j] == f.h_m
        assert fx.quality[j] == f.quality
        assert fx.sats[j] == (-1 if f.sats is None else f.sats)
        for col in ("hdop", "h_acc_m", "speed_mps", "course_deg", "corr_age_s"):
            v = getattr(f, col)
            assert (np.isnan(getattr(fx, col)[j]) and v is None) or getattr(fx, col)[j] == v
    assert len(rows) + len(rejects) == len(ps)


def test_vectorised_rows_with_bad_values_get_the_schema_error() -> None:
    """Rows of one canonical layout (decoded together) whose values fail a validator are
    rejected with the error `schema.decode` gives; the others are kept."""
    good = [
        schema.Fix(
            rover="r1",
            seq=1000 + i,
            t_gnss_ns=T0 + i,
            t_pub_ns=T0,
            lat_deg=41.0,
            lon_deg=123.0,
            quality=4,
            sats=20,
            hdop=0.5,
        )
        for i in range(50)
    ]
    bad = [
        {**good[0].to_dict(), "lat_deg": 95.0},
        {**good[0].to_dict(), "lon_deg": float("nan")},
        {**good[0].to_dict(), "quality": 12},
        {**good[0].to_dict(), "sats": 40_000},
    ]
    ps = [f.encode() for f in good] + [bytes(msgpack.packb(d)) for d in bad]
    assert len({len(p) for p in ps[:-1]}) == 1  # one layout: decoded in bulk
    ends = np.cumsum([len(p) for p in ps]).astype(np.int64)
    got = fixdecode.decode_fixes(b"".join(ps), ends - [len(p) for p in ps], ends)
    assert len(got.fixes["r1"]) == 50
    assert [i for i, _e in got.rejects] == [50, 51, 52, 53]
    assert all(e.reason == "bad_field" for _i, e in got.rejects)
    assert "lat_deg" in str(got.rejects[0][1]) and "sats" in str(got.rejects[3][1])


def test_the_fix_schema_bounds_every_integer_field_to_its_column() -> None:
    """Whatever `schema.decode` accepts fits the engine's columns (navtest.fixes.COLUMNS), so
    no decoder needs a check of its own."""
    from navtest.fixes import COLUMNS

    column = {"t_gnss_ns": "t_ns", "t_pub_ns": "t_ns"}
    for name, tp, _optional, chk, _d in schema.Fix._SPEC:
        if tp is not int:
            continue
        info = np.iinfo(np.dtype(COLUMNS[column.get(name, name)][0]))
        assert isinstance(chk, schema.Range), name
        assert info.min <= chk.lo and chk.hi <= info.max, name


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("single", [False, True])
def test_non_finite_numbers_are_refused_as_float64_and_float32(value: float, single: bool) -> None:
    """A NaN or infinity, packed as msgpack float64 or float32 (0xcb / 0xca, then an exponent
    of all ones), in a field or inside a nested map, is a bad_field naming the field."""
    from navtest.errors import SchemaError

    fix = {"type": "fix", "v": 1, "rover": "r1", "seq": 1, "t_gnss_ns": 1, "t_pub_ns": 1,
           "lat_deg": 41.7, "lon_deg": 123.4, "hdop": value}  # fmt: skip
    batch = {"type": "fix_batch", "v": 1, "rover": "r1", "t_pub_ns": 1, "fixes": [fix]}
    for msg, field in ((fix, "hdop"), (batch, "fixes")):
        payload = msgpack.packb(msg, use_single_float=single)
        with pytest.raises(SchemaError) as e:
            schema.decode(payload)
        assert e.value.reason == "bad_field" and repr(field) in str(e.value)


def test_keys_a_message_does_not_have_are_ignored_whatever_they_hold() -> None:
    """Typed fields' numbers are checked by the field (a NaN in `hdop` is a bad_field, above);
    a key the message does not have is ignored, a NaN in it too (forward compatible), so
    `decode` searches for non-finite numbers only in messages with free-form maps."""
    fix = {"type": "fix", "v": 1, "rover": "r1", "seq": 1, "t_gnss_ns": 1, "t_pub_ns": 1,
           "lat_deg": 41.7, "lon_deg": 123.4, "future_key": [math.nan, {"x": math.inf}]}  # fmt: skip
    f = schema.decode(msgpack.packb(fix))
    assert isinstance(f, schema.Fix) and f.lat_deg == 41.7
    assert not schema.Fix._FREE_FORM and schema.FixBatch._FREE_FORM
    assert schema.LiveMetrics._FREE_FORM  # (its metrics map)
    assert schema._holds_any(dict) and schema._holds_any(list[dict[str, Any]])
    assert not schema._holds_any(dict[str, float]) and not schema._holds_any(float | None)
