"""Tests of the shared foundation: trial file validation, schema round trips, key expressions."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import msgpack
import pytest

from navtest import keys, schema
from navtest.errors import SchemaError, TrialError
from navtest.trial import CirclePath, SinePath, load_trial

ISSUE_TRIAL = """
name = "lake-trial"
origin = { lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }   # ENU origin
min_quality = "rtk_fixed"          # rtk_fixed | rtk_float | dgps | single
bin_width_m = 1.0                  # optional; automatic when absent

[[rover]]
id = "r1"
path = { kind = "circle", center_m = [0.0, 0.0], radius_m = 0.98, direction = "ccw" }
[[rover]]
id = "r2"
path = { kind = "line", from_m = [0.0, 0.0], to_m = [100.0, 0.0] }
[[rover]]
id = "r3"
path = { kind = "polygon", vertices_m = [[0, 0], [200, 0], [200, 200], [0, 200]] }
[[rover]]
id = "r4"
path = { kind = "sine", start_m = [0, 0], amplitude_m = 2.0, half_period_m = 10.0, length_m = 60.0, heading_deg = 90.0 }
[[rover]]
id = "r5"
static = { target_m = [5.0, 5.0] }
"""


def test_issue_trial_loads(tmp_path: Path) -> None:
    p = tmp_path / "t.toml"
    p.write_text(ISSUE_TRIAL)
    t = load_trial(p)
    assert t.name == "lake-trial" and t.bin_width_m == 1.0 and t.min_quality == "rtk_fixed"
    assert [r.id for r in t.rovers] == ["r1", "r2", "r3", "r4", "r5"]
    assert isinstance(t.rovers[0].path, CirclePath) and t.rovers[0].path.radius_m == 0.98
    assert isinstance(t.rovers[3].path, SinePath) and t.rovers[3].path.heading_deg == 90.0
    assert t.rovers[4].static is not None and t.rovers[4].static.target_m == (5.0, 5.0)


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (("radius_m = 0.98", "radius = 0.98"), "rover[0].path.radius"),
        (('min_quality = "rtk_fixed"', 'min_quality = "rtk"'), "min_quality"),
        (('name = "lake-trial"', 'name = "lake-trial"\ncolour = 1'), "colour"),
        (('direction = "ccw"', 'direction = "left"'), "direction"),
        (("to_m = [100.0, 0.0]", "to_m = [100.0]"), "rover[1].path.to_m"),
    ],
)
def test_bad_trial_names_file_and_key(tmp_path: Path, edit: tuple[str, str], needle: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(ISSUE_TRIAL.replace(*edit))
    with pytest.raises(TrialError) as ei:
        load_trial(p)
    msg = str(ei.value)
    assert str(p) in msg and needle in msg


def test_missing_key_is_named(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(
        ISSUE_TRIAL.replace("origin = { lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }", "")
    )
    with pytest.raises(TrialError, match="'origin': missing"):
        load_trial(p)


def test_latlon_point_form(tmp_path: Path) -> None:
    p = tmp_path / "ll.toml"
    p.write_text(
        'name = "ll"\norigin = { lat_deg = 41.76, lon_deg = 123.42 }\n'
        '[[rover]]\nid = "a"\nstatic = { target_m = { lat_deg = 41.7601, lon_deg = 123.42 } }\n'
    )
    t = load_trial(p)
    assert t.rovers[0].static is not None
    e, n = t.rovers[0].static.target_m
    assert abs(e) < 1e-6 and abs(n - 11.1) < 0.05


def test_embedded_demo_trial_loads() -> None:
    t = load_trial(Path(__file__).parent.parent / "navtest" / "data" / "demo.toml")
    assert len(t.rovers) >= 5


def _example(cls: type[schema.Message]) -> schema.Message:
    values = {
        "rover": "r1",
        "base": "b1",
        "evaluator": "e1",
        "seq": 3,
        "t_pub_ns": 10,
        "t_gnss_ns": 9,
        "lat_deg": 41.0,
        "lon_deg": 123.0,
        "action": "start",
        "run": 1,
        "state": "running" if cls is schema.LiveMetrics else "connected",
    }
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in values and not (
            f.default is not dataclasses.MISSING
            and f.name == "state"
            and cls is not schema.LiveMetrics
            and cls is not schema.BaseStatus
        ):
            kwargs[f.name] = values[f.name]
    return cls(**kwargs)


@pytest.mark.parametrize("cls", list(schema.message_types().values()))
def test_every_message_round_trips(cls: type[schema.Message]) -> None:
    m = _example(cls)
    assert schema.decode(m.encode(), cls) == m
    plain = msgpack.unpackb(m.encode())
    assert plain["type"] == cls.TYPE and plain["v"] == cls.VERSION


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1\xff\x00", "not_msgpack"),
        (msgpack.packb([1, 2]), "not_a_map"),
        (msgpack.packb({"type": "nope", "v": 1}), "unknown_type"),
        (msgpack.packb({"type": "fix", "v": 99}), "bad_version"),
        (msgpack.packb({"type": "fix", "v": 1, "rover": "r"}), "missing_field"),
        (
            msgpack.packb(
                {
                    "type": "fix",
                    "v": 1,
                    "rover": "r",
                    "seq": 1,
                    "t_gnss_ns": 1,
                    "t_pub_ns": 1,
                    "lat_deg": 91.0,
                    "lon_deg": 0.0,
                }
            ),
            "bad_field",
        ),
        (
            msgpack.packb(
                {
                    "type": "fix",
                    "v": 1,
                    "rover": "r",
                    "seq": "x",
                    "t_gnss_ns": 1,
                    "t_pub_ns": 1,
                    "lat_deg": 1.0,
                    "lon_deg": 0.0,
                }
            ),
            "bad_field",
        ),
    ],
)
def test_bad_messages_raise_schema_error(payload: bytes, reason: str) -> None:
    with pytest.raises(SchemaError) as ei:
        schema.decode(payload, schema.Fix)
    assert ei.value.reason == reason


def test_keys_wildcards() -> None:
    assert keys.rover_fix("demo") == "navtest/demo/rover/*/fix"
    assert keys.rover_fix("demo", "r1") == "navtest/demo/rover/r1/fix"
    assert keys.parse("navtest/demo/rover/r1/fix") == ("demo", "rover", "r1", "fix")


def test_fix_array_columns_take_and_concat() -> None:
    """FixArray's fields are COLUMNS in order (take and concat build it positionally);
    a slice gives views, a mask or index array copies; concat keeps order and dtypes."""
    import dataclasses

    import numpy as np

    from navtest.fixes import COLUMNS, FixArray

    assert tuple(f.name for f in dataclasses.fields(FixArray)) == tuple(COLUMNS)
    fx = FixArray.from_columns(
        t_ns=np.arange(6, dtype=np.int64) * 100, lat_deg=np.linspace(41.0, 41.5, 6),
        quality=np.array([4, 4, 5, 1, 4, 0]), seq=np.arange(6),
    )  # fmt: skip
    part = fx.take(slice(2, 5))
    assert part.t_ns.tolist() == [200, 300, 400] and part.quality.tolist() == [5, 1, 4]
    assert np.shares_memory(part.lat_deg, fx.lat_deg)
    masked = fx.take(fx.quality == 4)
    assert masked.seq.tolist() == [0, 1, 4] and not np.shares_memory(masked.seq, fx.seq)
    both = FixArray.concat([part, masked])
    assert both.seq.tolist() == [2, 3, 4, 0, 1, 4]
    for k, (dt, _fill) in COLUMNS.items():
        assert getattr(both, k).dtype == dt, k
    assert np.isnan(both.hdop).all() and (both.sats == -1).all()
