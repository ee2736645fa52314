"""The metric engine: cloud model, distribution, run metrics, static test, streaming == batch,
run segmentation, geodesy."""

from __future__ import annotations

import itertools
import json
import math
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evaluator import metrics
from evaluator.cloud import CloudAccumulator, SortedSamples, auto_bin_width, cloud_model
from evaluator.metrics import RunAccumulator, evaluate_run
from evaluator.paths import path_model, wrap_deg
from evaluator.report import public_report
from evaluator.runs import RunSegmenter, segment_runs
from evaluator.synthetic import T0_NS, simulate_path_run, simulate_static
from navtest.fixes import FixArray
from navtest.frame import LocalFrame, Origin
from navtest.trial import (
    CirclePath,
    LinePath,
    PathSpec,
    PolygonPath,
    PolylinePath,
    RoverSpec,
    RunOptions,
    SinePath,
    StaticSpec,
    Trial,
)

ORIGIN = Origin(41.76, 123.42, 40.0)


def fl(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Finite floats in [lo, hi]."""
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


PATHS: dict[str, PathSpec] = {
    "circle": CirclePath((-30.0, 30.0), 8.0, "ccw"),
    "circle_cw": CirclePath((5.0, 5.0), 0.98, "cw", 45.0),
    "line": LinePath((-60.0, -20.0), (0.0, -20.0)),
    "polygon": PolygonPath(((10, 0), (50, 0), (50, 40), (10, 40))),
    "polyline": PolylinePath(((0, 0), (20, 5), (30, 30), (10, 45))),
    "sine": SinePath((-60, -45), 2.0, 10.0, 60.0, 90.0),
    "sine_vertical": SinePath((-60, -45), 2.0, 10.0, 60.0, 30.0, "vertical"),
}


def _trial(**kw: Any) -> Trial:
    rovers = (
        *tuple(RoverSpec(k, path=p) for k, p in PATHS.items()),
        RoverSpec("static", static=StaticSpec((-10.0, 10.0), capture_radius_m=1.5)),
    )
    return Trial("t", ORIGIN, rovers=rovers, **kw)


TRIAL = _trial()


def _rover(rid: str) -> RoverSpec:
    r = TRIAL.rover(rid)
    assert r is not None
    return r


# ------------------------------------------------------------------ cloud model


def test_cloud_formulas_on_hand_computed_set() -> None:
    x = [1.0, 2.0, 3.0, 6.0]
    c = cloud_model(x)
    ex = 3.0
    en = math.sqrt(math.pi / 2) * (2 + 1 + 0 + 3) / 4
    s2 = (4 + 1 + 0 + 9) / 3
    assert c["ex"] == pytest.approx(ex)
    assert c["en"] == pytest.approx(en)
    assert c["s2"] == pytest.approx(s2)
    assert c["he"] == pytest.approx(math.sqrt(s2 - en * en))
    assert c["he_clamped"] is False
    assert c["max_abs"] == 6.0 and c["mean_abs"] == 3.0


def test_cloud_clamp_flag_and_small_n() -> None:
    # two equal-magnitude samples: S^2 = 2, En^2 = pi/2 * 1 = 1.57 -> fine; uniform-like
    # four points at +-1: S^2 = 4/3 < En^2 = pi/2 -> clamped
    c = cloud_model([-1.0, 1.0, -1.0, 1.0])
    assert c["he"] == 0.0 and c["he_clamped"] is True
    for x in ([], [0.3]):
        c = cloud_model(x)
        assert c["n"] == len(x)
        assert all(c[k] is None for k in ("ex", "en", "he", "max_abs", "mean_abs"))


def test_cloud_on_known_distributions() -> None:
    rng = np.random.default_rng(7)
    # normal: En -> sigma (mean |x - mu| = sigma sqrt(2/pi)), He -> 0
    c = cloud_model(rng.normal(0.3, 0.05, 400_000))
    assert c["ex"] == pytest.approx(0.3, abs=1e-3)
    assert c["en"] == pytest.approx(0.05, rel=0.01)
    assert c["he"] < 0.006
    # Laplace(b): En = sqrt(pi/2) b, S^2 = 2 b^2, He = b sqrt(2 - pi/2)
    b = 0.8
    c = cloud_model(rng.laplace(-1.0, b, 400_000))
    assert c["en"] == pytest.approx(math.sqrt(math.pi / 2) * b, rel=0.01)
    assert c["he"] == pytest.approx(b * math.sqrt(2 - math.pi / 2), rel=0.03)
    # uniform: S^2 = a^2/3 < En^2 = pi a^2 / 8 -> clamped
    assert cloud_model(rng.uniform(-1, 1, 10_000))["he_clamped"] is True


@settings(max_examples=50, deadline=None)
@given(
    x=st.lists(fl(-100, 100), min_size=0, max_size=300),
    cuts=st.lists(st.integers(0, 300), max_size=12),
)
def test_cloud_accumulator_any_split_equals_direct(x: list[float], cuts: list[int]) -> None:
    arr = np.array(x, dtype=np.float64)
    acc = CloudAccumulator()
    bounds = sorted({0, len(x), *[c for c in cuts if c <= len(x)]})
    for a, b in itertools.pairwise(bounds):
        acc.add(arr[a:b])
    s = acc.stats()
    assert s["n"] == len(x)
    if len(x) >= 2:
        ex = float(np.mean(arr))
        assert s["ex"] == pytest.approx(ex, rel=1e-9, abs=1e-9)
        en = math.sqrt(math.pi / 2) * float(np.mean(np.abs(arr - ex)))
        assert s["en"] == pytest.approx(en, rel=1e-9, abs=1e-9)
        assert s["s2"] == pytest.approx(float(np.var(arr, ddof=1)), rel=1e-9, abs=1e-9)
    w = 7.3
    d = acc.distribution(w)
    edges = (np.arange(10) - 4.5) * w
    expected = np.histogram(arr, np.concatenate([[-np.inf], edges, [np.inf]]))[0]
    # numpy's last bin is closed, ours half-open: only differs for values == 4.5 w exactly
    if not np.any(arr == edges[-1]):
        assert d["counts"] == expected.tolist()


@settings(max_examples=60, deadline=None)
@given(
    x=st.lists(
        st.one_of(fl(-50, 50), st.sampled_from([-4.5, -0.5, 0.0, 0.5, 3.5, 4.5])),
        max_size=200,
    ),
    cuts=st.lists(st.integers(0, 200), max_size=15),
    widths=st.lists(st.sampled_from([1.0, 2.0, 0.5, 10.0]), min_size=1, max_size=15),
)
def test_distribution_kept_up_to_date_equals_counting_afresh(
    x: list[float], cuts: list[int], widths: list[float]
) -> None:
    """The table's counts kept up as samples come (a few or many at a time) equal counting
    the samples afresh, whatever widths were asked between the additions; samples right on
    an edge (half-open bins) included."""
    arr = np.array(x, dtype=np.float64)
    acc = CloudAccumulator()
    bounds = sorted({0, len(x), *[c for c in cuts if c <= len(x)]})
    for i, (a, b) in enumerate(itertools.pairwise(bounds)):
        acc.add(arr[a:b])
        w = widths[i % len(widths)]
        got = acc.distribution(w)["counts"]
        fresh = CloudAccumulator()
        fresh.add(arr[:b])
        assert got == fresh.distribution(w)["counts"], (i, w)
        assert sum(got) == b


@settings(max_examples=60, deadline=None)
@given(
    x=st.lists(st.one_of(fl(-20, 20), st.sampled_from([-1.0, 0.0, 0.5, 2.0])), min_size=1,
               max_size=400),
    ms=st.lists(st.one_of(fl(-25, 25), st.sampled_from([-1.0, 0.0, 0.5, 2.0])), min_size=1,
                max_size=12),
    chunk=st.integers(1, 300),
)  # fmt: skip
def test_sum_abs_dev_any_sequence_of_queries_equals_brute_force(
    x: list[float], ms: list[float], chunk: int
) -> None:
    """sum |x - m| from the sorted runs (each run remembering where the last m fell) equals
    the direct sum, for any sequence of m between additions, m on a sample value included."""
    acc = SortedSamples()
    arr = np.array(x, dtype=np.float64)
    for a in range(0, len(x), chunk):
        acc.add(arr[a : a + chunk])
        seen = arr[: a + chunk]
        for m in ms:
            got = acc.sum_abs_dev(m)
            assert got == pytest.approx(float(np.abs(seen - m).sum()), rel=1e-9, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    x=st.lists(st.one_of(fl(-3, 3), st.sampled_from([-1.0, 0.0, 0.5, 2.0])), min_size=1,
               max_size=700),
    chunk=st.integers(1, 5),
    jumps=st.lists(st.one_of(fl(-4, 4), st.sampled_from([-1.0, 0.0, 0.5, 2.0])), min_size=1,
                   max_size=8),
)  # fmt: skip
def test_sum_abs_dev_of_a_tail_fed_a_few_at_a_time_equals_brute_force(
    x: list[float], chunk: int, jumps: list[float]
) -> None:
    """As the live service feeds it: a few samples at a time, a query after each, m the
    running mean or anywhere else (a sample value included). The tail keeps its split at
    the last m up to date as samples come; every answer must equal the direct sum, before
    and after the tail is folded into the runs."""
    acc = SortedSamples()
    for a in range(0, len(x), chunk):
        acc.add(np.array(x[a : a + chunk], dtype=np.float64))
        seen = np.array(x[: a + chunk], dtype=np.float64)
        for m in (float(seen.mean()), jumps[(a // chunk) % len(jumps)], float(seen.mean())):
            want = float(np.abs(seen - m).sum())
            assert acc.sum_abs_dev(m) == pytest.approx(want, rel=1e-9, abs=1e-9), (a, m)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 3000),
    chunks=st.lists(st.integers(1, 700), min_size=1, max_size=6),
    qs=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=4),
)  # fmt: skip
def test_order_statistics_between_additions_equal_numpy(
    seed: int, n: int, chunks: list[int], qs: list[float]
) -> None:
    """kth, kth_and_next and quantile asked between additions (the sorted array they read
    is merged with each new run, not rebuilt), ties included, equal numpy's on the samples
    so far, whatever the chunks: a few at a time into the tail, or many at once."""
    arr = np.round(np.random.default_rng(seed).normal(0.0, 1.0, n), 2)  # (ties)
    acc = SortedSamples()
    a, step = 0, 0
    while a < n:
        b = a + chunks[step % len(chunks)]
        acc.add(arr[a:b])
        a, step = b, step + 1
        seen = np.sort(arr[:a])
        m = seen.size
        for k in {0, m // 3, m - 1}:
            got, nxt = acc.kth_and_next(k)
            assert got == seen[k] and acc.kth(k) == seen[k]
            assert nxt == (seen[k + 1] if k + 1 < m else math.inf)
        for q in qs:
            assert acc.quantile(q) == pytest.approx(float(np.percentile(seen, 100 * q)), abs=1e-12)


def test_sum_abs_dev_between_two_samples_reuses_the_runs_linear_form() -> None:
    """Over the runs, sum |x - m| is a m + b between two consecutive samples: a query whose m
    stays there (the running mean, moving little) reuses it, and the answer is the direct
    sum; a query past the next sample recomputes it."""
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 0.01, 5000)
    acc = SortedSamples()
    acc.add(x)
    assert not acc._tail  # (all in runs: the linear form covers every sample)
    s = np.sort(x)
    i = int(np.searchsorted(s, 0.0))
    lo, hi = float(s[i - 1]), float(s[i])
    m1, m2 = lo + 0.25 * (hi - lo), lo + 0.75 * (hi - lo)
    assert acc.sum_abs_dev(m1) == pytest.approx(float(np.abs(x - m1).sum()), rel=1e-12)
    lin = acc._lin
    assert lin is not None and lin[0] == lo and lin[1] == hi
    assert acc.sum_abs_dev(m2) == pytest.approx(float(np.abs(x - m2).sum()), rel=1e-12)
    assert acc._lin is lin  # reused
    m3 = float(s[i + 3])
    assert acc.sum_abs_dev(m3) == pytest.approx(float(np.abs(x - m3).sum()), rel=1e-12)
    assert acc._lin is not lin and acc._lin is not None and acc._lin[1] == m3


def test_auto_bin_width_rule_and_papers_tables() -> None:
    assert auto_bin_width(0.031) == 0.01  # Table 1's max error -> 0.01 m bins
    assert auto_bin_width(3.939) == 1.0  # Table 3's max error -> the paper's 1 m bins
    assert auto_bin_width(4.5) == 1.0
    assert auto_bin_width(4.6) == 2.0
    assert auto_bin_width(0.0) == 0.001
    assert auto_bin_width(20.0) == 5.0


def test_distribution_of_papers_table_2_form() -> None:
    acc = CloudAccumulator()
    acc.add(np.array([-0.02, -0.02, 0.0, 0.0, 0.0, 0.02, 0.04, 0.2, -0.3]))
    d = acc.distribution(0.02)
    assert d["edges_m"] == [-0.09, -0.07, -0.05, -0.03, -0.01, 0.01, 0.03, 0.05, 0.07, 0.09]
    assert d["counts"] == [1, 0, 0, 0, 2, 3, 1, 1, 0, 0, 1]
    assert sum(d["probability"]) == pytest.approx(1.0)


# ------------------------------------------------------------------ run metrics


@pytest.mark.parametrize("radius", [0.98, 8.0, 50.0])
def test_noiseless_circle_curvature_energy(radius: float) -> None:
    trial = Trial("c", ORIGIN, rovers=(RoverSpec("c", path=CirclePath((3.0, 4.0), radius)),))
    rover = trial.rovers[0]
    speed = 0.07 if radius < 1 else 1.5  # the paper's 0.252 km/h on its 0.98 m circle
    run = simulate_path_run(trial, rover, speed_mps=speed, rate_hz=1.0 if radius < 1 else 5.0)
    rep = evaluate_run(run.fixes, rover, trial)
    assert rep["curvature_energy"] == pytest.approx(1 / radius**2, rel=0.01)
    assert rep["curvature_energy_resampled"] == pytest.approx(1 / radius**2, rel=0.01)
    assert rep["error_m"]["max"] < 1e-6


@pytest.mark.parametrize("kind", list(PATHS))
def test_noiseless_run_known_error_every_path_kind(kind: str) -> None:
    rover = _rover(kind)
    bias = 0.3 if not kind.startswith("circle_cw") else 0.1
    run = simulate_path_run(TRIAL, rover, bias_m=bias, speed_mps=1.0, rate_hz=5.0)
    rep = evaluate_run(run.fixes, rover, TRIAL)
    err = rep["error_m"]
    model = path_model(PATHS[kind])
    if kind == "sine_vertical":
        # the paper's vertical offset of a point held 0.3 m off the curve's normal
        assert 0.3 <= err["max"] < 0.3 * math.sqrt(1 + (2 * math.pi / 10) ** 2) + 1e-6
        return
    if kind in ("polygon", "polyline"):
        # inside corners cut the offset path short: every error is <= the bias there
        assert err["max"] == pytest.approx(bias, abs=1e-6)
        assert abs(err["ex"]) == pytest.approx(bias, rel=0.05)
    else:
        assert err["ex"] == pytest.approx(model.left_sign * bias, abs=1e-6)
        assert err["max"] == pytest.approx(bias, abs=1e-6)
        assert err["en"] == pytest.approx(0.0, abs=1e-6)
    assert rep["fixes"]["used"] == len(run.fixes)
    assert rep["speed_source"] == "receiver"


def test_avg_speed_is_length_over_time_papers_identity() -> None:
    # Table 3: 805.883 m in 348 s -> 8.337 km/h
    trial = Trial("p", ORIGIN, rovers=(RoverSpec("r", path=LinePath((0.0, 0.0), (805.883, 0.0))),))
    rover = trial.rovers[0]
    n = 349
    e = np.linspace(0.0, 805.883, n)
    lat, lon, h = trial.frame().to_geodetic(e, np.zeros(n))
    fx = FixArray.from_columns(
        t_ns=T0_NS + np.arange(n, dtype=np.int64) * 1_000_000_000,
        lat_deg=lat,
        lon_deg=lon,
        h_m=h,
        quality=np.full(n, 4),
    )
    rep = evaluate_run(fx, rover, trial)
    assert rep["duration_s"] == 348.0
    assert rep["length_m"] == pytest.approx(805.883, abs=1e-6)
    assert round(rep["speed_kmh"]["avg"], 3) == 8.337
    assert rep["speed_source"] == "positions"
    assert rep["heading_source"] == "positions"
    assert rep["heading_error_deg"]["max_abs"] < 1e-3


@pytest.mark.parametrize(
    ("speed_mps", "rate_hz", "corr_s", "lo", "hi"),
    [
        (1.5, 10.0, 0.0, 1.002, 1.008),  # 0.4 % long
        (0.3, 10.0, 0.0, 1.08, 1.16),  # 12 %
        (0.1, 10.0, 0.0, 1.8, 2.2),  # twice the distance driven
        (0.3, 1.0, 0.0, 1.0, 1.004),
        (0.3, 10.0, 5.0, 1.0, 1.006),  # noise correlated over 5 s
    ],
)
def test_position_noise_lengthens_p_l_as_documented(
    speed_mps: float, rate_hz: float, corr_s: float, lo: float, hi: float
) -> None:
    """docs/metrics.md: P_L is the sum of the steps between fixes, and white noise of 1 cm
    per axis lengthens each by about sigma^2 / step: little for fast or sparse logs, twice
    the distance for a slow, dense one. Known truth: the simulator's speed x T."""
    rover = _rover("line")
    run = simulate_path_run(
        TRIAL, rover, speed_mps=speed_mps, rate_hz=rate_hz, noise_m=0.01, noise_corr_s=corr_s,
        loops=0.5, seed=3,
    )  # fmt: skip
    rep = evaluate_run(run.fixes, rover, TRIAL)
    ratio = rep["length_m"] / (speed_mps * rep["duration_s"])
    assert lo <= ratio <= hi, ratio


def test_quality_filter_and_counts() -> None:
    rover = _rover("line")
    run = simulate_path_run(TRIAL, rover, speed_mps=1.0, rate_hz=1.0)
    q = np.array(run.fixes.quality)
    q[::3] = 5
    q[1::7] = 1
    q[2::11] = 0
    fx = FixArray(**{**run.fixes.columns(), "quality": q.astype(np.int8)})
    rep = evaluate_run(fx, rover, TRIAL)
    bq = rep["fixes"]["by_quality"]
    assert sum(bq.values()) == rep["fixes"]["total"] == len(fx)
    assert rep["fixes"]["used"] == bq["rtk_fixed"] == int(np.sum(q == 4))
    rep2 = evaluate_run(fx, rover, TRIAL, min_quality="single")
    assert rep2["fixes"]["used"] == int(np.sum(q != 0))


@pytest.mark.parametrize("chunk", [3, 40])
def test_positions_without_a_place_are_left_out_counted_and_the_rest_evaluated(chunk: int) -> None:
    """Fixes whose ENU (handed in by a live caller) is not finite are left out of the run,
    counted and noted, fed a few at a time as many at a time; the others are evaluated as
    if those fixes were not there."""
    rover = _rover("line")
    run = simulate_path_run(TRIAL, rover, speed_mps=1.0, rate_hz=5.0)
    fx = run.fixes
    e, n, _u = TRIAL.frame().to_enu(fx.lat_deg, fx.lon_deg, fx.h_m)
    e, n = np.array(e), np.array(n)
    bad = np.zeros(len(fx), dtype=bool)
    bad[[4, 41, 42]] = True
    e[bad] = np.nan
    model = path_model(rover.path)  # type: ignore[arg-type]
    acc = RunAccumulator(rover, TRIAL)
    for i in range(0, len(fx), chunk):
        sl = slice(i, i + chunk)
        acc.update(fx.take(sl), e[sl], n[sl], model.match(e[sl], n[sl]))
    rep = acc.snapshot()
    want = evaluate_run(fx.take(~bad), rover, TRIAL)
    assert acc.bad_positions == 3
    assert "3 fixes with positions outside the frame left out" in rep["notes"]
    assert rep["fixes"]["used"] == want["fixes"]["used"] == len(fx) - 3
    assert rep["error_m"]["n"] == want["error_m"]["n"]
    assert rep["length_m"] == pytest.approx(want["length_m"], rel=1e-12)
    assert rep["error_m"]["ex"] == pytest.approx(want["error_m"]["ex"], rel=1e-9, abs=1e-12)


def test_no_usable_fix_gives_nulls_and_valid_json() -> None:
    rover = _rover("circle")
    run = simulate_path_run(TRIAL, rover)
    fx = FixArray(**{**run.fixes.columns(), "quality": np.ones(len(run.fixes), dtype=np.int8)})
    rep = evaluate_run(fx, rover, TRIAL)
    assert rep["fixes"]["used"] == 0
    assert rep["error_m"]["ex"] is None and rep["error_m"]["p95_abs"] is None
    # T and P_L span the run's fixes whatever their quality: all of it bridged here
    assert rep["duration_s"] == pytest.approx((len(fx) - 1) / 5.0)
    assert rep["length_bridged_m"] == rep["length_m"] > 0
    # receiver speeds over the same fixes (a speed over ground needs no RTK solution)
    assert rep["speed_source"] == "receiver"
    assert rep["speed_kmh"]["max"] == pytest.approx(1.5 * 3.6, rel=1e-3)
    assert rep["by_quality_error_m"]["single"]["n"] == len(fx)
    assert rep["availability"]["fixed_share"] == 0.0
    assert all(p is None for p in rep["distribution"]["probability"])
    json.dumps(public_report({"runs": [rep]}), allow_nan=False)
    one = evaluate_run(run.fixes.take(slice(0, 1)), rover, TRIAL)
    assert one["error_m"]["n"] == 1 and one["error_m"]["en"] is None


def test_speed_source_positions_when_any_sog_missing() -> None:
    rover = _rover("line")
    run = simulate_path_run(TRIAL, rover, speed_mps=2.0, rate_hz=5.0)
    sog = np.array(run.fixes.speed_mps)
    sog[5] = np.nan
    fx = FixArray(**{**run.fixes.columns(), "speed_mps": sog})
    rep = evaluate_run(fx, rover, TRIAL)
    assert rep["speed_source"] == "positions"
    assert rep["speed_mps"]["max"] == pytest.approx(2.0, rel=1e-6)
    assert evaluate_run(run.fixes, rover, TRIAL)["speed_source"] == "receiver"


def test_heading_error_wrap_and_sign() -> None:
    rover = _rover("line")  # driven east (tangent 90)
    run = simulate_path_run(TRIAL, rover, speed_mps=1.0)
    cog = np.full(len(run.fixes), 80.0)  # 10 degrees left of the path
    fx = FixArray(**{**run.fixes.columns(), "course_deg": cog})
    h = evaluate_run(fx, rover, TRIAL)["heading_error_deg"]
    assert h["ex"] == pytest.approx(-10.0) and h["max_abs"] == pytest.approx(10.0)
    fx = FixArray(**{**run.fixes.columns(), "course_deg": np.full(len(cog), 269.0)})
    h = evaluate_run(fx, rover, TRIAL)["heading_error_deg"]
    assert h["ex"] == pytest.approx(179.0)
    fx = FixArray(**{**run.fixes.columns(), "course_deg": np.full(len(cog), 271.0)})
    assert evaluate_run(fx, rover, TRIAL)["heading_error_deg"]["ex"] == pytest.approx(-179.0)


# ------------------------------------------------------------------ static test


def test_static_known_arrivals() -> None:
    rover = _rover("static")
    run, truth = simulate_static(TRIAL, rover, visits=6, dwell_s=6.0, noise_m=0.01, seed=3)
    rep = evaluate_run(run.fixes, rover, TRIAL)
    assert rep["arrivals"] == 6
    got = np.array([[a["east_m"], a["north_m"]] for a in rep["arrival_list"]])
    # mean of ~31 fixes with 1 cm noise: within 1 cm of the true arrival point
    np.testing.assert_allclose(got, truth, atol=0.01)
    dx = truth[:, 0] - (-10.0)
    assert rep["x_error_m"]["max"] == pytest.approx(float(np.max(np.abs(dx))), abs=0.01)
    # position-derived speeds find the same arrivals
    fx = FixArray(**{**run.fixes.columns(), "speed_mps": np.full(len(run.fixes), np.nan)})
    rep2 = evaluate_run(fx, rover, TRIAL)
    assert rep2["arrivals"] == 6 and rep2["speed_source"] == "positions"
    # a dwell shorter than min_dwell_s is not an arrival
    short, _t = simulate_static(TRIAL, rover, visits=3, dwell_s=2.0, seed=4)
    assert evaluate_run(short.fixes, rover, TRIAL)["arrivals"] == 0


# ------------------------------------------------------------------ streaming == batch


def _assert_close(a: Any, b: Any, path: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), path
        for k in a:
            _assert_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and not isinstance(a, bool):
        assert isinstance(b, float), (path, a, b)
        assert b == pytest.approx(a, rel=1e-9, abs=1e-9), path
    else:
        assert a == b, (path, a, b)


_RUNS = {
    k: simulate_path_run(
        TRIAL,
        _rover(k),
        noise_m=0.02,
        tracking_error_m=0.2,
        rate_hz=5.0,
        seed=11,
        receiver_course=k != "polygon",
        receiver_speed=k != "sine",
    ).fixes
    for k in PATHS
}
_RUNS["static"] = simulate_static(TRIAL, _rover("static"), visits=4, seed=5)[0].fixes


@settings(max_examples=40, deadline=None)
@given(
    kind=st.sampled_from(sorted(_RUNS)),
    cuts=st.lists(st.integers(0, 2000), max_size=30),
    ones=st.booleans(),
)
def test_streaming_equals_batch_for_any_split(kind: str, cuts: list[int], ones: bool) -> None:
    fx = _RUNS[kind]
    n = len(fx)
    rover = _rover(kind)
    batch = evaluate_run(fx, rover, TRIAL)
    saved = metrics._PENDING_MAX
    # with `ones`, every update is processed at once (no batching of pending fixes)
    metrics._PENDING_MAX = 1 if ones else saved
    try:
        acc = RunAccumulator(rover, TRIAL)
        bounds = sorted({0, n, *[c % (n + 1) for c in cuts]})
        for a, b in itertools.pairwise(bounds):
            if ones and b - a < 40:
                for i in range(a, b):
                    acc.update(fx.take(slice(i, i + 1)))
            else:
                acc.update(fx.take(slice(a, b)))
            # snapshots in between must not disturb the result
            if b % 3 == 0:
                acc.snapshot()
        _assert_close(batch, acc.snapshot())
    finally:
        metrics._PENDING_MAX = saved


@settings(max_examples=30, deadline=None)
@given(kind=st.sampled_from(sorted(_RUNS)), cuts=st.lists(st.integers(0, 2000), max_size=30))
def test_streaming_with_caller_enu_and_match_equals_batch(kind: str, cuts: list[int]) -> None:
    """The live service hands the accumulator the ENU points and path match it computed
    already; the result must be the batch result, for any split, every path kind and static."""
    fx = _RUNS[kind]
    n = len(fx)
    rover = _rover(kind)
    batch = evaluate_run(fx, rover, TRIAL)
    frame = TRIAL.frame()
    model = path_model(rover.path) if rover.path is not None else None
    acc = RunAccumulator(rover, TRIAL)
    for a, b in itertools.pairwise(sorted({0, n, *[c % (n + 1) for c in cuts]})):
        part = fx.take(slice(a, b))
        e, nn, _u = frame.to_enu(part.lat_deg, part.lon_deg, part.h_m)
        acc.update(part, east_m=e, north_m=nn, match=None if model is None else model.match(e, nn))
    _assert_close(batch, acc.snapshot())


def _degraded(fx: FixArray, seed: int) -> FixArray:
    """A run with what the live path meets: float and single fixes (not used), sequence gaps,
    a fix back in time, missing speeds and courses, a rover standing still, an outlier."""
    rng = np.random.default_rng(seed)
    cols = {k: v.copy() for k, v in fx.columns().items()}
    m = len(fx)
    cols["quality"][rng.random(m) < 0.05] = 5
    cols["quality"][rng.random(m) < 0.03] = 1
    cols["speed_mps"][rng.random(m) < 0.05] = np.nan
    cols["course_deg"][rng.random(m) < 0.05] = np.nan
    cols["seq"] = np.cumsum(1 + (rng.random(m) < 0.04)).astype(np.int64)
    still = slice(m // 3, m // 3 + 12)  # a stop: steps under MIN_STEP_M, no curvature
    cols["lat_deg"][still] = cols["lat_deg"][m // 3]
    cols["lon_deg"][still] = cols["lon_deg"][m // 3]
    # an outlier (evaluator.outliers): latitude 0, longitude 0 with RTK fixed quality
    cols["lat_deg"][m // 4], cols["lon_deg"][m // 4] = 0.0, 0.0
    cols["quality"][m // 4] = 4
    if m > 10:
        j = m // 2
        cols["t_ns"][j], cols["t_ns"][j + 1] = cols["t_ns"][j + 1], cols["t_ns"][j]
    return FixArray(**cols)


@settings(max_examples=25, deadline=None)
@given(
    kind=st.sampled_from(sorted(_RUNS)),
    seed=st.integers(0, 2**31 - 1),
    degraded=st.booleans(),
)
def test_streaming_located_few_at_a_time_equals_batch(kind: str, seed: int, degraded: bool) -> None:
    """As the live evaluator feeds it: a few fixes at a time (now and then many), with their
    ENU and path match, a snapshot after most chunks, on clean and on degraded runs. The
    result is the batch result, every path kind and the static rover."""
    rng = np.random.default_rng(seed)
    fx = _degraded(_RUNS[kind], seed) if degraded else _RUNS[kind]
    rover = _rover(kind)
    frame = TRIAL.frame()
    model = path_model(rover.path) if rover.path is not None else None
    acc = RunAccumulator(rover, TRIAL)
    a = 0
    while a < len(fx):
        b = min(len(fx), a + (int(rng.integers(1, 7)) if rng.random() < 0.9 else 60))
        part = fx.take(slice(a, b))
        e, nn, _u = frame.to_enu(part.lat_deg, part.lon_deg, part.h_m)
        e, nn = np.asarray(e), np.asarray(nn)
        acc.update(part, e, nn, None if model is None else model.match(e, nn))
        if rng.random() < 0.8:
            acc.snapshot()
        a = b
    _assert_close(evaluate_run(fx, rover, TRIAL), acc.snapshot())


def test_streaming_single_fixes_whole_run() -> None:
    fx = _RUNS["sine"]
    rover = _rover("sine")
    acc = RunAccumulator(rover, TRIAL)
    for i in range(len(fx)):
        acc.update(fx.take(slice(i, i + 1)))
        if i % 50 == 0:
            part = evaluate_run(fx.take(slice(0, i + 1)), rover, TRIAL)
            _assert_close(part, acc.snapshot())
            assert acc.last_error_m is not None
    _assert_close(evaluate_run(fx, rover, TRIAL), acc.snapshot())


# ------------------------------------------------------------------ run segmentation


def _trips(kind: str, trips: int = 3) -> FixArray:
    rover = _rover(kind)
    parts = []
    for k in range(trips):
        run = simulate_path_run(
            TRIAL, rover, noise_m=0.01, tracking_error_m=0.05, t0_ns=T0_NS + k * 10**12, seed=k
        )
        f0 = run.fixes.take(np.zeros(25, dtype=np.int64))
        dwell = FixArray(
            **{
                **f0.columns(),
                "t_ns": run.fixes.t_ns[0] - np.arange(25, 0, -1) * 200_000_000,
                "speed_mps": np.zeros(25),
            }
        )
        parts += [dwell, run.fixes]
    return FixArray.concat(parts)


@pytest.mark.parametrize("kind", ["circle", "line", "polygon", "sine"])
def test_auto_runs_found(kind: str) -> None:
    trial = _trial(runs=RunOptions(mode="auto"))
    fx = _trips(kind)
    runs = segment_runs(fx, _rover(kind), trial)
    # each trip: 25 fixes resting at the start, then the drive. A closed loop ends when the
    # rover is back at rest at the start (the next trip's first dwell fix), an open run at its
    # last fix in the end zone; the last trip is closed by the end of data
    trip = len(fx) // 3
    closed = kind in ("circle", "polygon")
    assert len(runs) == 3
    for k, sl in enumerate(runs):
        assert sl.start == k * trip + 24  # the last resting fix before setting off
        expected_end = (k + 1) * trip + 1 if closed and k < 2 else (k + 1) * trip
        assert sl.stop == expected_end


@settings(max_examples=25, deadline=None)
@given(
    kind=st.sampled_from(["circle", "line", "polygon", "sine"]),
    cuts=st.lists(st.integers(0, 5000), max_size=25),
)
def test_segmenter_streaming_equals_batch(kind: str, cuts: list[int]) -> None:
    trial = _trial(runs=RunOptions(mode="auto"))
    fx = _TRIPS[kind]
    n = len(fx)
    seg = RunSegmenter(_rover(kind), trial)
    events = []
    bounds = sorted({0, n, *[c % (n + 1) for c in cuts]})
    for a, b in itertools.pairwise(bounds):
        events += seg.update(fx.take(slice(a, b)))
        assert seg.keep_from <= seg.n_seen
    events += seg.finish()
    starts = [e.index for e in events if e.kind == "start"]
    ends = [e.index for e in events if e.kind == "end"]
    batch = segment_runs(fx, _rover(kind), trial)
    assert [(s.start, s.stop - 1) for s in batch] == list(zip(starts, ends, strict=False))


_TRIPS = {k: _trips(k) for k in ("circle", "line", "polygon", "sine")}


# ------------------------------------------------------------------ geodesy


@settings(max_examples=50, deadline=None)
@given(
    lat0=fl(-80, 80),
    lon0=fl(-180, 180),
    h0=fl(-100, 3000),
    seed=st.integers(0, 2**31),
)
def test_geodesy_round_trip_under_a_millimetre(
    lat0: float, lon0: float, h0: float, seed: int
) -> None:
    frame = LocalFrame(Origin(lat0, lon0, h0))
    rng = np.random.default_rng(seed)
    e = rng.uniform(-5000, 5000, 500)
    n = rng.uniform(-5000, 5000, 500)
    u = rng.uniform(-50, 50, 500)
    lat, lon, h = frame.to_geodetic(e, n, u)
    e2, n2, u2 = frame.to_enu(lat, lon, h)
    assert float(np.max(np.hypot(e2 - e, n2 - n))) < 1e-3
    assert float(np.max(np.abs(u2 - u))) < 1e-3
    # and the other way round: lat/lon -> ENU -> lat/lon
    la, lo, _hh = frame.to_geodetic(*frame.to_enu(lat, lon, h))
    m_per_deg = 111_320.0
    assert float(np.max(np.abs(la - lat))) * m_per_deg < 1e-3
    assert float(np.max(np.abs(lo - lon) * np.cos(np.radians(lat)))) * m_per_deg < 1e-3


def test_bad_input_counted_not_crashing() -> None:
    rover = _rover("line")
    run = simulate_path_run(TRIAL, rover, speed_mps=1.0, rate_hz=5.0)
    lat = np.array(run.fixes.lat_deg)
    lat[3] = np.nan
    lat[7] = 1000.0  # impossible latitude: not used, not a crash
    t = np.array(run.fixes.t_ns)
    t[20], t[21] = t[21], t[20]  # one swapped pair
    fx = FixArray(**{**run.fixes.columns(), "lat_deg": lat, "t_ns": t})
    rep = evaluate_run(fx, rover, TRIAL)
    assert rep["fixes"]["used"] == len(fx) - 2
    assert rep["fixes"]["out_of_order"] == 1
    assert any("back in GNSS time" in n for n in rep["notes"])
    json.dumps(public_report({"runs": [rep]}), allow_nan=False)


def test_papers_slow_circle_raw_be_is_noise_resampled_is_true() -> None:
    # Table 1's set-up: r = 0.98 m at 0.252 km/h, 1 Hz, RTK noise of 1 cm. The paper got
    # B_E = 46.9 against a true 1/0.98^2 = 1.04: raw three-point curvature of noise
    trial = Trial("c", ORIGIN, rovers=(RoverSpec("c", path=CirclePath((0.0, 0.0), 0.98)),))
    rover = trial.rovers[0]
    run = simulate_path_run(
        trial, rover, speed_mps=0.07, rate_hz=1.0, noise_m=0.01, tracking_error_m=0.005, seed=1
    )
    rep = evaluate_run(run.fixes, rover, trial)
    assert rep["curvature_energy"] > 10 / 0.98**2
    assert rep["curvature_energy_resampled"] == pytest.approx(1 / 0.98**2, rel=0.05)
    assert rep["speed_kmh"]["avg"] == pytest.approx(0.252, abs=0.01)


def _worst_merge_step(accs: list[SortedSamples], data: npt.NDArray[np.float64]) -> int:
    """The most accumulators that merged into a big run (>= 4096 samples) in one step, each
    fed `data[step]` at every step."""
    worst = 0
    for step in range(data.shape[0]):
        big = 0
        for a in accs:
            before = max((r.size for r in a._runs), default=0)
            a.add(data[step])
            after = max((r.size for r in a._runs), default=0)
            if after > before and after >= 4096:
                big += 1
        worst = max(worst, big)
    return worst


def test_sorted_samples_fed_in_step_do_not_merge_together(monkeypatch: pytest.MonkeyPatch) -> None:
    """A live evaluator holds two SortedSamples per rover, fed a few samples at a time in
    step. Their big run merges (the cost that grows with the run) must fall in different
    steps, not all in one (a stall of every rover's live metrics): without the per-instance
    spread of sizes, every one merges in the same step. The answers must not depend on the
    run structure."""
    from evaluator import cloud

    rng = np.random.default_rng(3)
    data = rng.normal(0.0, 0.05, (2600, 4))
    with monkeypatch.context() as mp:
        mp.setattr(cloud, "spread_factor", lambda k: 1.0)
        same = [SortedSamples() for _ in range(40)]
        assert _worst_merge_step(same, data) == 40  # the effect the spread guards against
    accs = [SortedSamples() for _ in range(40)]
    worst = _worst_merge_step(accs, data)
    assert worst <= 4, f"{worst} of {len(accs)} accumulators merged big runs in one step"
    # every instance holds the same samples, whatever its run sizes
    allv = np.sort(data.ravel())
    edges = [-0.1, -0.02, 0.0, 0.03, 0.2]
    want = np.searchsorted(allv, edges, side="left").tolist()
    m = float(allv.mean())
    want_sad = float(np.abs(allv - m).sum())
    sizes = set()
    for a in accs:
        assert a.count_below_list(edges) == want
        assert a.sum_abs_dev(m) == pytest.approx(want_sad, rel=1e-12)
        sizes.add(tuple(r.size for r in a._runs))
    assert len(sizes) > 10  # the structures really differ


def test_run_fixes_are_copied_once_stay_few_arrays_keep_order() -> None:
    """An open run's fixes arrive a few at a time (and now and then a late one, or many at
    once): they are kept as given for a few additions, then written once into chunks of
    doubling size, so a run is O(log n + n / chunk) arrays in the order added, and views
    handed out are never overwritten (a new chunk costs an allocation per column,
    ~microseconds, whatever its size: rovers fed in step may start theirs together)."""
    from evaluator.live_runs import _CHUNK_MAX, _PENDING_PARTS, RunFixes

    store = RunFixes()
    early = []
    sizes = [4] * 7000 + [1, 9000, 3] + [4] * 500
    k = 0
    written: list[int] = []  # ids of the chunks written so far, in order
    for size in sizes:
        t = np.arange(k, k + size, dtype=np.int64)
        store.add(FixArray.from_columns(t_ns=t, seq=t), -t)
        k += size
        ps = store.parts()
        # the last additions are kept as given, fewer than _PENDING_PARTS of them
        assert len(store._pending) < store._parts_max <= _PENDING_PARTS
        assert all(
            a is b for a, b in zip(ps[len(ps) - len(store._pending) :], store._pending, strict=True)
        )
        # the chunks before them are never merged or copied again: the sealed ones stay
        # the same objects, in the same order
        sealed = [id(p[0].t_ns.base) for p in store._sealed]
        assert sealed[: len(written)] == written[: len(sealed)]
        written = sealed
        if k < 200:
            early.append(ps[-1][0].t_ns)
    assert store.n == k
    fx, tp = store.arrays()
    assert np.array_equal(fx.t_ns, np.arange(k)) and np.array_equal(fx.seq, np.arange(k))
    assert np.array_equal(tp, -np.arange(k))
    ps = store.parts()
    assert len(ps) <= 6 + k // (_CHUNK_MAX * 3 // 4) + 2 + store._parts_max
    assert max(len(p[0]) for p in ps) == 9000  # a big addition is one chunk of its own
    # views taken while the chunk was open still hold what they held
    for v in early:
        assert np.array_equal(v, np.arange(v[0], v[0] + len(v)))
    store.replace(fx.take(slice(0, 10)), tp[:10])
    assert store.n == 10 and len(store.parts()) == 1
    store.add(FixArray.from_columns(t_ns=np.array([10])), np.array([-10]))
    assert np.array_equal(store.arrays()[0].t_ns, np.arange(11))


def _most_writing(stores: list[Any], steps: int) -> int:
    """The most RunFixes that wrote their kept additions in one step, 4 fixes each per step."""
    part = FixArray.from_columns(t_ns=np.arange(4, dtype=np.int64))
    tp = np.arange(4, dtype=np.int64)
    most = 0
    for _ in range(steps):
        writing = 0
        for st_ in stores:
            before = len(st_._pending)
            st_.add(part, tp)
            writing += len(st_._pending) < before + 1  # it wrote what it kept
        most = max(most, writing)
    return most


def test_run_fixes_of_runs_fed_in_step_write_at_different_additions(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """1,000 rovers' runs start together and get 4 fixes at every live publication: their
    stores must not all write their kept additions in the same publication (measured: 130-170
    ms of extra work within ~0.6 s every 32 publications), as the error samples' merges must
    not (`test_sorted_samples_fed_in_step_do_not_merge_together`)."""
    from evaluator import live_runs
    from evaluator.live_runs import RunFixes

    with monkeypatch.context() as mp:
        mp.setattr(live_runs, "spread_fraction", lambda k: 0.0)
        assert _most_writing([RunFixes() for _ in range(1000)], 40) == 1000  # without spread
    stores = [RunFixes() for _ in range(1000)]
    most = _most_writing(stores, 200)
    # first writes spread evenly over 1-32 additions, then every 32: ~1000 / 32 write in
    # each publication
    assert most <= 40, most
    # and every store holds its fixes in order
    assert all(np.array_equal(s.arrays()[0].t_ns, np.tile(np.arange(4), 200)) for s in stores[:5])


# ------------------------------------------------------------------ kinematics, any split


@settings(max_examples=60, deadline=None)
@given(
    steps_ms=st.lists(st.sampled_from([0, 50, 100, 200, 400, 1000, 1500, -300]), min_size=1,
                      max_size=120),
    breaks=st.lists(st.booleans(), min_size=120, max_size=120),
    cuts=st.lists(st.integers(0, 120), max_size=15),
)  # fmt: skip
def test_speed_window_any_split_equals_its_definition(
    steps_ms: list[int], breaks: list[bool], cuts: list[int]
) -> None:
    """StretchWindow fed in any chunks finds, for each point, the latest earlier point of
    its stretch at least a window before it (none in a stretch's first second); a stretch
    ends at a given break and where time goes back (as PathCore marks them)."""
    from evaluator.kinematics import StretchWindow

    n = len(steps_ms)
    t = T0_NS + np.cumsum(np.array(steps_ms, dtype=np.int64) * 1_000_000)
    brk = np.array(breaks[:n], dtype=bool)
    brk[1:] |= t[1:] < t[:-1]
    e = np.arange(n) * 1.5
    nn = np.arange(n) * -0.5
    w = 1_000_000_000
    # the definition, point by point
    want: list[int | None] = []
    start = 0
    for i in range(n):
        if brk[i]:
            start = i
        js = [j for j in range(start, i) if t[j] <= t[i] - w]
        want.append(js[-1] if js else None)
    win = StretchWindow(1.0)
    got: list[int | None] = []
    for a, b in itertools.pairwise(sorted({0, n, *[c for c in cuts if c <= n]})):
        de, _dn, dt_s, ok = win.update(t[a:b], e[a:b], nn[a:b], brk[a:b])
        for i in range(a, b):
            if not ok[i - a]:
                got.append(None)
                continue
            j = round((e[i] - de[i - a]) / 1.5)
            assert dt_s[i - a] == pytest.approx((t[i] - t[j]) * 1e-9)
            got.append(j)
    assert got == want


@settings(max_examples=40, deadline=None)
@given(
    pts=st.lists(st.tuples(fl(-5, 5), fl(-5, 5)), min_size=0, max_size=60),
    cuts=st.lists(st.integers(0, 60), max_size=12),
)
def test_curvature_any_split_equals_at_once(
    pts: list[tuple[float, float]], cuts: list[int]
) -> None:
    """B_E over consecutive triples (both chords >= min_step) is the same fed in any chunks."""
    from evaluator.kinematics import Curvature

    x = np.array([p[0] for p in pts], dtype=np.float64)
    y = np.array([p[1] for p in pts], dtype=np.float64)
    whole = Curvature()
    whole.update(x, y)
    parts = Curvature()
    for a, b in itertools.pairwise(sorted({0, len(pts), *[c for c in cuts if c <= len(pts)]})):
        parts.update(x[a:b], y[a:b])
    assert parts.n == whole.n
    assert parts.sum_k2 == pytest.approx(whole.sum_k2, rel=1e-12, abs=1e-300)


def test_cloud_of_samples_close_together_far_from_zero_keeps_its_digits() -> None:
    """A heading error of ~5.37 deg that hardly varies (a straight line driven straight):
    En (~4e-8) must not drown in the rounding of sums of the samples themselves. Each
    accumulator keeps its samples in runs of its own sizes; the same samples must give the
    same 10 digits (the live final and the re-evaluation print them) in every one of them."""
    rng = np.random.default_rng(5)
    x = 5.371479329 + rng.normal(0.0, 4e-8, 290)
    m = float(np.mean(x))
    en = math.sqrt(math.pi / 2) * float(np.mean(np.abs(x - m)))
    for circular in (False, True):
        got = set()
        for _ in range(40):
            acc = CloudAccumulator(circular=circular)
            acc.add(x)
            got.add(f"{acc.stats()['en']:.10g}")
        assert got == {f"{en:.10g}"}


@settings(max_examples=40, deadline=None)
@given(
    centre=st.floats(-180.0, 180.0),
    spread=st.floats(0.5, 60.0),
    n=st.integers(2, 900),
    chunk=st.sampled_from([1, 3, 50, 10_000]),
    seed=st.integers(0, 2**16),
)
def test_circular_cloud_equals_numpy_about_the_circular_mean(
    centre: float, spread: float, n: int, chunk: int, seed: int
) -> None:
    """Angles about any centre (near +-180 too, on either side of it), in any chunks: Ex, En
    and S^2 of a circular accumulator equal numpy's over the samples unwrapped about their
    circular mean, whether or not some of them wrap (its shortcut when none does)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(centre, spread / 3.0, n)
    d = wrap_deg(d)
    acc = CloudAccumulator(circular=True)
    for i in range(0, n, chunk):
        acc.add(d[i : i + chunk])
        acc.stats()  # (queries between additions, as the live snapshots make them)
    c = math.degrees(math.atan2(np.sin(np.radians(d)).sum(), np.cos(np.radians(d)).sum()))
    u = c + wrap_deg(d - c)
    ex = float(u.mean())
    got = acc.stats()
    assert got["ex"] == pytest.approx(float(wrap_deg(np.array([ex]))[0]), abs=1e-9)
    assert got["en"] == pytest.approx(
        math.sqrt(math.pi / 2) * float(np.abs(u - ex).mean()), rel=1e-9, abs=1e-9
    )
    assert got["s2"] == pytest.approx(float(u.var(ddof=1)), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("chunk", [1, 7, 10_000])
def test_a_gap_in_the_data_leaves_resampled_curvature_a_number(chunk: int) -> None:
    """A circle of radius 1 km driven at 5 m/s, 10 Hz, with 120 s of it missing (a chord of
    ~591 m between two fixes, beyond the resampler's 256 spacings of 2 m): the resampled
    track breaks there (a NaN point) and B_E on it stays 1/r^2, in any chunks. It was NaN
    for the rest of the run: the triples spanning the break added NaN to the sum."""
    from evaluator.path_core import PathCore

    r_m, v, hz = 1000.0, 5.0, 10.0
    t_s = np.arange(0.0, 320.0, 1.0 / hz)
    t_s = t_s[(t_s < 100.0) | (t_s >= 220.0)]
    a = v * t_s / r_m
    e, n = r_m * np.cos(a), r_m * np.sin(a)
    t_ns = np.round(t_s * 1e9).astype(np.int64)
    nan = np.full(t_ns.size, np.nan)
    pc = PathCore(None, 2.0)
    for i in range(0, t_ns.size, chunk):
        s = slice(i, i + chunk)
        k = t_ns[s].size
        pc.update(t_ns[s], e[s], n[s], nan[s], nan[s], np.full(k, 4, np.int8), np.ones(k, bool))
    got = pc.result(None)
    assert 512.0 == pc.resampler.max_step_m < 2 * r_m * math.sin(0.3)
    assert got["curvature_energy_resampled"] == pytest.approx(1 / r_m**2, rel=0.01)
    assert got["curvature_energy"] == pytest.approx(1 / r_m**2, rel=0.01)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), located=st.booleans())
def test_runs_flushed_together_in_any_grouping_equal_each_alone(seed: int, located: bool) -> None:
    """`metrics.flush_many`: the live evaluator flushes every due rover together. Runs of
    every path kind, the static rover and a rover not in the trial, degraded, fed a few
    fixes at a time and flushed in random groups (a run is in a group only when it has
    pending fixes, and some wait several rounds), give each run's batch result."""
    from evaluator.metrics import flush_many

    rng = np.random.default_rng(seed)
    kinds = sorted(_RUNS)
    runs = {k: _degraded(_RUNS[k], seed + i) for i, k in enumerate(kinds)}
    runs["stranger"] = _RUNS["line"]
    specs = {k: _rover(k) for k in kinds} | {"stranger": RoverSpec("stranger")}
    frame = TRIAL.frame()
    accs = {k: RunAccumulator(specs[k], TRIAL) for k in runs}
    pos = dict.fromkeys(runs, 0)
    while any(pos[k] < len(runs[k]) for k in runs):
        for k, fx in runs.items():
            if pos[k] >= len(fx) or rng.random() < 0.3:
                continue
            b = min(len(fx), pos[k] + int(rng.integers(1, 8)))
            part = fx.take(slice(pos[k], b))
            pos[k] = b
            if located:
                e, nn, _u = frame.to_enu(part.lat_deg, part.lon_deg, part.h_m)
                e, nn = np.asarray(e), np.asarray(nn)
                p = specs[k].path
                accs[k].update(part, e, nn, None if p is None else path_model(p).match(e, nn))
            else:
                accs[k].update(part)
        group = [a for a in accs.values() if rng.random() < 0.7]
        flush_many(group)
    for k, fx in runs.items():
        _assert_close(evaluate_run(fx, specs[k], TRIAL), accs[k].snapshot())


def test_a_failure_in_a_flushed_group_is_each_runs_own(monkeypatch: pytest.MonkeyPatch) -> None:
    """A failure while flushing several runs together (a bug: the steps are pure numpy) is
    kept by each of them; the live run tracker rebuilds each from its fixes alone, so only
    the run that fails alone reports it and the others' metrics are whole."""
    from evaluator import metrics as m
    from evaluator.live_runs import RunTracker

    real = m._use_many

    def failing(accs: list[RunAccumulator], *args: Any) -> None:
        if any(a.rover.id == "circle" for a in accs):
            raise RuntimeError("a bug met by rover circle's fixes")
        real(accs, *args)

    monkeypatch.setattr(m, "_use_many", failing)
    trial = _trial(runs=RunOptions(mode="whole"))
    kinds = ("circle", "line", "static")
    trackers = {k: RunTracker(k, trial.rover(k), trial, live=True) for k in kinds}
    for k, tr in trackers.items():
        fx = _RUNS[k]
        tr.feed(fx, fx.t_ns)
    accs = [tr.live_accumulator for tr in trackers.values()]
    assert all(a is not None for a in accs)
    m.flush_many([a for a in accs if a is not None])
    assert all(a is not None and isinstance(a.broken, RuntimeError) for a in accs)
    with pytest.raises(RuntimeError, match="rover circle"):
        trackers["circle"].snapshot()
    for k in ("line", "static"):
        got = trackers[k].snapshot()
        assert got is not None
        _assert_close(evaluate_run(_RUNS[k], _rover(k), trial), got)
