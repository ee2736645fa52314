"""Outlier fixes (evaluator.outliers): a position no vehicle can reach or a GNSS time far off
is counted, shown and left out of every metric, offline and streaming alike; the resampling
behind the resampled B_E costs at most a bounded number of points per fix."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evaluator.kinematics import MAX_POINTS_PER_STEP, Resampler
from evaluator.metrics import RunAccumulator, evaluate_run
from evaluator.offline import read_input
from evaluator.outliers import OutlierFilter
from evaluator.report import build_report, public_report
from evaluator.synthetic import nmea_log, simulate_path_run
from navtest.fixes import FixArray
from navtest.frame import Origin
from navtest.trial import CirclePath, RoverSpec, Trial

TRIAL = Trial(
    "t",
    Origin(41.76, 123.42, 40.0),
    rovers=(RoverSpec("r1", path=CirclePath((-30.0, 30.0), 8.0, "ccw")),),
)
ROVER = TRIAL.rover("r1")
assert ROVER is not None
YEAR_NS = 365 * 86_400 * 10**9


def _run() -> FixArray:
    return simulate_path_run(
        TRIAL, ROVER, speed_mps=1.2, rate_hz=5.0, noise_m=0.01, n_fixes=200
    ).fixes


def _edit(fx: FixArray, i: int, **cols: Any) -> FixArray:
    c = {k: v.copy() for k, v in fx.columns().items()}
    for k, v in cols.items():
        c[k][i] = v
    return FixArray(**c)


def _read(tmp_path: Path, name: str, fx: FixArray) -> FixArray:
    """The fixes as `navtest evaluate` reads them from an NMEA log."""
    p = tmp_path / name
    p.write_bytes(nmea_log(fx))
    out, _inp = read_input(p, TRIAL)
    return out


def _metrics(item: dict[str, Any]) -> dict[str, Any]:
    """The figures of a run item that the outlier must not change (its fixes block aside)."""
    return {k: v for k, v in public_report({"x": item})["x"].items() if k not in ("fixes", "notes")}


def _close(a: Any, b: Any, rel: float, path: str = "") -> None:
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _close(a[k], b[k], rel, f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, rel, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert b == pytest.approx(a, rel=rel, abs=1e-12), path
    else:
        assert a == b, (path, a, b)


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        ({"lat_deg": 0.0, "lon_deg": 0.0}, "zero_position"),
        ({"lat_deg": 51.5, "lon_deg": -0.12}, "position_jump"),
        ({"t_ns_add": 20 * YEAR_NS}, "time_jump"),
    ],
)
def test_one_bad_epoch_in_a_200_epoch_nmea_log_is_an_outlier_not_a_path(
    tmp_path: Path, edit: dict[str, float], reason: str
) -> None:
    """The issue's log: 200 epochs at 5 Hz, one of them at latitude 0, longitude 0 with RTK
    fixed quality (or in London, or dated 20 years ahead). The run's report counts it under
    its reason and is, figure for figure, the report of the log without that epoch."""
    fx = _run()
    i = 100
    if "t_ns_add" in edit:
        bad = _edit(fx, i, t_ns=int(fx.t_ns[i]) + int(edit["t_ns_add"]))
    else:
        bad = _edit(fx, i, **edit)
    got = _read(tmp_path, "bad.nmea", bad)
    assert len(got) == 200 and int(got.quality[i]) == 4
    without = _read(tmp_path, "good.nmea", fx.take(np.flatnonzero(np.arange(200) != i)))
    if reason == "time_jump":
        got = got.sorted_by_time()  # as build_report and the live evaluator order them
    rep = build_report(TRIAL, [("r1", got, None)], series=True)
    ref = build_report(TRIAL, [("r1", without, None)], series=True)
    item, want = rep["runs"][0], ref["runs"][0]
    assert item["fixes"]["outliers"][reason] == 1
    assert sum(item["fixes"]["outliers"].values()) == 1
    assert item["fixes"]["total"] == 200 and item["fixes"]["used"] == 199
    assert item["fixes"]["left_out"] == 1
    assert any("outlier" in n for n in item["notes"])
    assert want["fixes"]["outliers"] == dict.fromkeys(item["fixes"]["outliers"], 0)
    _close(_metrics(want), _metrics(item), rel=1e-9)


def test_zero_position_costs_no_more_than_a_good_fix() -> None:
    """Before the rule, one such fix made ~20 million resampled points (2.4 GB): now the
    accumulator's resampler never sees it."""
    fx = _edit(_run(), 100, lat_deg=0.0, lon_deg=0.0)
    acc = RunAccumulator(ROVER, TRIAL)
    acc.update(fx)
    item = acc.snapshot()
    assert item["fixes"]["outliers"]["zero_position"] == 1
    assert item["length_m"] < 60.0  # 200 fixes at 1.2 m/s, 5 Hz: 47.8 m


@pytest.mark.parametrize("n", [6, 40])
def test_resampler_points_bounded_per_vertex_whatever_the_geometry(n: int) -> None:
    """A jump of 10,000 km between two vertices (a gap, or one a rule let through) adds no
    points: the resampled track breaks there (NaN) and starts again at the next vertex,
    for a few vertices at a time as for many."""
    x = np.concatenate([np.arange(n // 2) * 0.3, 1e7 + np.arange(n - n // 2) * 0.3])
    rx, _ry = Resampler(0.5).update(x, np.zeros(n))
    assert rx.size <= MAX_POINTS_PER_STEP * n
    k = int(np.flatnonzero(np.isnan(rx))[0])
    assert np.isnan(rx).sum() == 1
    np.testing.assert_allclose(rx[:k], np.arange(k) * 0.5)
    np.testing.assert_allclose(rx[k + 1 :], 1e7 + np.arange(rx.size - k - 1) * 0.5)


def test_resampler_any_split_equals_at_once_with_breaks() -> None:
    rng = np.random.default_rng(3)
    steps = rng.uniform(0.0, 2.0, 400)
    steps[[50, 51, 200]] = [500.0, 1e6, 300.0]
    x = np.cumsum(steps)
    y = np.sin(x / 7.0)
    a = Resampler(0.5)
    ax, ay = a.update(x, y)
    for cut in (1, 3, 17, 40):
        b = Resampler(0.5)
        parts = [b.update(x[i : i + cut], y[i : i + cut]) for i in range(0, x.size, cut)]
        bx = np.concatenate([p[0] for p in parts])
        by = np.concatenate([p[1] for p in parts])
        np.testing.assert_allclose(bx, ax, rtol=1e-12)
        np.testing.assert_allclose(by, ay, rtol=1e-12)
    assert int(np.isnan(ax).sum()) == 3


def test_a_bad_first_fix_does_not_turn_the_run_into_outliers() -> None:
    """The anchor itself was off: after REANCHOR_AFTER consistent fixes the rule follows them."""
    fx = _edit(_run(), 0, lat_deg=41.0, lon_deg=123.0)
    item = evaluate_run(fx, ROVER, TRIAL)
    assert item["fixes"]["outliers"]["position_jump"] == 4
    assert item["fixes"]["used"] == 196


def test_filter_any_split_equals_at_once() -> None:
    fx = _run()
    fx = _edit(fx, 10, lat_deg=0.0, lon_deg=0.0)
    fx = _edit(fx, 50, lat_deg=12.0)
    fx = _edit(fx, 51, lat_deg=12.0)
    fx = _edit(fx, 120, t_ns=int(fx.t_ns[120]) + YEAR_NS)
    has = np.ones(len(fx), dtype=bool)
    whole = OutlierFilter().update(fx.t_ns, fx.lat_deg, fx.lon_deg, has)
    assert whole.tolist().count(0) == 200 - 4
    for cut in (1, 2, 7, 33):
        f = OutlierFilter()
        parts = [
            f.update(
                fx.t_ns[i : i + cut],
                fx.lat_deg[i : i + cut],
                fx.lon_deg[i : i + cut],
                has[: min(cut, 200 - i)],
            )
            for i in range(0, 200, cut)
        ]
        assert np.concatenate(parts).tolist() == whole.tolist()


@settings(max_examples=25, deadline=None)
@given(cuts=st.lists(st.integers(0, 200), max_size=12), ones=st.booleans())
def test_streaming_with_outliers_equals_batch(cuts: list[int], ones: bool) -> None:
    fx = _edit(_run(), 30, lat_deg=0.0, lon_deg=0.0)
    fx = _edit(fx, 90, lat_deg=-33.0)
    batch = evaluate_run(fx, ROVER, TRIAL)
    assert sum(batch["fixes"]["outliers"].values()) == 2
    acc = RunAccumulator(ROVER, TRIAL)
    for a, b in itertools.pairwise(sorted({0, 200, *cuts})):
        if ones:
            for i in range(a, b):
                acc.update(fx.take(slice(i, i + 1)))
        else:
            acc.update(fx.take(slice(a, b)))
    _close(public_report({"x": batch})["x"], public_report({"x": acc.snapshot()})["x"], 1e-9)


@settings(max_examples=40, deadline=None)
@given(
    sizes=st.lists(st.integers(0, 150), min_size=1, max_size=6),
    rounds=st.integers(1, 4),
    seed=st.integers(0, 2**31 - 1),
)
def test_tracks_resampled_together_equal_each_alone(
    sizes: list[int], rounds: int, seed: int
) -> None:
    """`resample_many`: several tracks in one call (short ones padded into one batch, those
    of more than PAD_ROW_MAX vertices alone, gaps beyond 256 spacings breaking a track) give
    exactly each track's own points, round after round."""
    from evaluator.kinematics import resample_many

    rng = np.random.default_rng(seed)
    together = [Resampler(0.5) for _ in sizes]
    alone = [Resampler(0.5) for _ in sizes]
    pos = [0.0] * len(sizes)
    for _ in range(rounds):
        xs, ys, counts = [], [], []
        for i, k in enumerate(sizes):
            steps = rng.uniform(0.0, 2.0, k)
            if k > 3 and rng.random() < 0.3:
                steps[k // 2] = 400.0
            x = pos[i] + np.cumsum(steps)
            pos[i] = float(x[-1]) if k else pos[i]
            xs.append(x)
            ys.append(np.sin(x / 7.0))
            counts.append(k)
        rx, ry, got = resample_many(together, np.concatenate(xs), np.concatenate(ys), counts)
        at = 0
        for i in range(len(sizes)):
            wx, wy = alone[i].update(xs[i], ys[i])
            assert got[i] == wx.size
            np.testing.assert_array_equal(rx[at : at + got[i]], wx)
            np.testing.assert_array_equal(ry[at : at + got[i]], wy)
            at += got[i]
