"""The pinned definitions of docs/metrics.md on synthetic logs with known truth: each figure is
the one a user computes by hand, within the stated tolerance."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from evaluator.cloud import CloudAccumulator
from evaluator.example import PAPER_SCENARIO, load_scenario, paper_example
from evaluator.metrics import RunAccumulator, evaluate_run
from evaluator.runs import RunSegmenter, segment_runs
from evaluator.static import StaticCore
from evaluator.synthetic import simulate_path_run, simulate_static
from navtest.fixes import FixArray
from navtest.frame import Origin
from navtest.trial import CirclePath, LinePath, RoverSpec, StaticSpec, Trial

ORIGIN = Origin(41.76, 123.42, 40.0)
CIRCLE = RoverSpec("c", path=CirclePath((0.0, 0.0), 8.0, "ccw"))
SMALL = RoverSpec("s", path=CirclePath((0.0, 0.0), 0.98, "ccw"))
LINE = RoverSpec("l", path=LinePath((0.0, 0.0), (60.0, 0.0)))
TRIAL = Trial("t", ORIGIN, rovers=(CIRCLE, SMALL, LINE))


def _with(fx: FixArray, **cols: np.ndarray) -> FixArray:
    return FixArray(**{**fx.columns(), **cols})


def test_float_spell_in_a_circle_at_constant_speed_bridged_with_receiver_speed() -> None:
    """A circle driven at 1.2 m/s, logged at 5 Hz, with a 17 s spell of float in the middle:
    T spans the spell, P_L bridges it with the receiver speed (1.2 m/s x 17 s), and the
    average speed P_L / T is 1.2 m/s, inside [min, max]: not the 3.62 km/h of a chord."""
    run = simulate_path_run(TRIAL, CIRCLE, speed_mps=1.2, rate_hz=5.0, loops=1.0)
    fx = run.fixes
    n = len(fx)
    q = fx.quality.copy()
    a = n // 3
    q[a : a + 17 * 5] = 5  # 85 fixes: the gap from the last fixed to the next is 17.2 s
    item = evaluate_run(_with(fx, quality=q), CIRCLE, TRIAL)
    t_all = (int(fx.t_ns[-1]) - int(fx.t_ns[0])) * 1e-9
    assert item["duration_s"] == pytest.approx(t_all)
    # bridged: the 86 steps touching the float fixes, each 1.2 m/s x 0.2 s
    assert item["length_bridged_m"] == pytest.approx(86 * 0.2 * 1.2, rel=1e-3)
    # the true driven length: one loop, 2 pi 8 m (the last fix short of it by < a step)
    assert item["length_m"] == pytest.approx(1.2 * t_all, rel=1e-3)
    sp = item["speed_kmh"]
    assert sp["avg"] == pytest.approx(1.2 * 3.6, rel=1e-3)
    assert sp["min"] - 1e-9 <= sp["avg"] <= sp["max"] + 1e-9
    av = item["availability"]
    # not fixed: from the first float fix to the next fixed one, 85 x 0.2 s
    assert av["fixed_share"] == pytest.approx(1.0 - 17.0 / t_all, rel=1e-9)
    assert av["time_to_first_fixed_s"] == 0.0
    assert av["refix_s"] == [pytest.approx(17.0)]
    assert item["by_quality_error_m"]["rtk_float"]["n"] == 85


def test_slow_dense_circle_raw_be_thinned_from_the_kept_point() -> None:
    """The paper's 0.98 m circle at 0.02 m/s logged at 10 Hz (2 mm between fixes, no
    noise): consecutive fixes are all closer than 1 cm, so a thinning by consecutive steps
    kept nothing and B_E turned null. Thinned by distance from the previous kept point, every
    6th fix is kept (the chord of 5 steps of 2 mm is just under 1 cm) and B_E is 1/r^2; the
    report says how many points it used."""
    run = simulate_path_run(TRIAL, SMALL, speed_mps=0.02, rate_hz=10.0, loops=1.0)
    item = evaluate_run(run.fixes, SMALL, TRIAL)
    length = 2 * math.pi * 0.98
    assert item["curvature_points"] == pytest.approx(length / 0.012, abs=2)
    assert item["curvature_energy"] == pytest.approx(1 / 0.98**2, rel=0.01)
    assert item["curvature_energy_resampled"] == pytest.approx(1 / 0.98**2, rel=0.01)


def test_line_without_receiver_speed_windowed_speeds_and_headings() -> None:
    """A line driven at 1.8 km/h, logged at 10 Hz with 1 cm noise and no receiver speed or
    course: speeds and headings from positions over >= 1 s give max and min within 15 % of
    1.8 km/h and a mean |heading deviation| under 3 degrees (consecutive fixes: 3.37 / 0.20
    km/h and 13 degrees)."""
    run = simulate_path_run(
        TRIAL,
        LINE,
        speed_mps=0.5,
        rate_hz=10.0,
        noise_m=0.01,
        receiver_speed=False,
        receiver_course=False,
        seed=4,
    )
    item = evaluate_run(run.fixes, LINE, TRIAL)
    assert item["speed_source"] == "positions" and item["heading_source"] == "positions"
    sp = item["speed_kmh"]
    assert 1.8 * 0.85 <= sp["min"] <= sp["max"] <= 1.8 * 1.15
    assert sp["min"] <= sp["avg"] <= sp["max"] * 1.01
    assert item["heading_error_deg"]["mean_abs"] < 3.0


def test_loop_driven_against_its_declared_order_heading_is_an_angle() -> None:
    """A circle declared counter-clockwise, driven clockwise: every heading deviation is near
    +-180. About their circular mean, Ex is +-180 and En a few degrees (the linear figures
    would spread over 360 degrees); for a small spread the figures are the plain ones."""
    cw = RoverSpec("cw", path=CirclePath((0.0, 0.0), 8.0, "cw"))
    run = simulate_path_run(TRIAL, cw, speed_mps=1.2, rate_hz=5.0, noise_m=0.01, seed=2)
    item = evaluate_run(run.fixes, CIRCLE, TRIAL)
    hd = item["heading_error_deg"]
    assert abs(hd["ex"]) > 179.0
    assert hd["en"] < 3.0
    assert -180.0 < hd["ex"] <= 180.0
    # small spreads: exactly today's (linear) figures
    d = np.random.default_rng(1).normal(2.0, 1.0, 500)
    lin, circ = CloudAccumulator(), CloudAccumulator(circular=True)
    lin.add(d)
    circ.add(d)
    assert circ.stats() == lin.stats()


def test_he_abs_every_cloud() -> None:
    x = np.random.default_rng(7).normal(0.0, 1.0, 400)
    st = CloudAccumulator()
    st.add(x)
    s = st.stats()
    ex = x.mean()
    en = math.sqrt(math.pi / 2) * np.abs(x - ex).mean()
    s2 = x.var(ddof=1)
    assert s["he_abs"] == pytest.approx(math.sqrt(abs(s2 - en * en)), rel=1e-9)
    assert s["he"] == (0.0 if s2 < en * en else pytest.approx(math.sqrt(s2 - en * en)))


def test_error_statistics_and_by_quality_by_hand() -> None:
    """error_m's rms, p50_abs, p95_abs over the used fixes and by_quality_error_m over each
    quality's own fixes equal numpy's on the known offsets."""
    run = simulate_path_run(
        TRIAL, LINE, speed_mps=1.0, rate_hz=5.0, tracking_error_m=0.3, bias_m=0.1, seed=9
    )
    fx = run.fixes
    q = fx.quality.copy()
    q[40:90] = 5
    q[200:220] = 1
    item = evaluate_run(_with(fx, quality=q), LINE, TRIAL)
    e = run.truth_error_m
    fixed = q == 4
    er = item["error_m"]
    assert er["rms"] == pytest.approx(math.sqrt(np.mean(e[fixed] ** 2)), abs=1e-6)
    assert er["p50_abs"] == pytest.approx(np.percentile(np.abs(e[fixed]), 50), abs=1e-6)
    assert er["p95_abs"] == pytest.approx(np.percentile(np.abs(e[fixed]), 95), abs=1e-6)
    byq = item["by_quality_error_m"]
    assert set(byq) == {"rtk_fixed", "rtk_float", "single"}
    for name, code in (("rtk_fixed", 4), ("rtk_float", 5), ("single", 1)):
        a = np.abs(e[q == code])
        got = byq[name]
        assert got["n"] == a.size
        assert got["mean_abs"] == pytest.approx(a.mean(), abs=1e-6)
        assert got["rms"] == pytest.approx(math.sqrt(np.mean(a * a)), abs=1e-6)
        assert got["p95_abs"] == pytest.approx(np.percentile(a, 95), abs=1e-6)
        assert got["max"] == pytest.approx(a.max(), abs=1e-6)
    av = item["availability"]
    t = (fx.t_ns - fx.t_ns[0]) * 1e-9
    assert av["refix_s"] == [pytest.approx(t[90] - t[40]), pytest.approx(t[220] - t[200])]
    assert av["fixed_share"] == pytest.approx(1 - (70 * 0.2) / t[-1], rel=1e-9)


def test_availability_time_to_first_fixed() -> None:
    run = simulate_path_run(TRIAL, LINE, speed_mps=1.0, rate_hz=1.0)
    q = run.fixes.quality.copy()
    q[:12] = 1
    item = evaluate_run(_with(run.fixes, quality=q), LINE, TRIAL)
    assert item["availability"]["time_to_first_fixed_s"] == 12.0
    assert item["availability"]["refix_s"] == []


def test_static_radial_statistics_by_hand() -> None:
    trial = Trial("st", ORIGIN, rovers=(RoverSpec("p", static=StaticSpec((5.0, 5.0))),))
    rover = trial.rovers[0]
    run, _truth = simulate_static(trial, rover, visits=7, arrival_error_m=0.05, seed=3)
    item = evaluate_run(run.fixes, rover, trial)
    r = np.array([a["total_error_m"] for a in item["arrival_list"]])
    assert item["radial_m"]["n"] == 7 == r.size
    assert item["radial_m"]["cep50"] == pytest.approx(np.percentile(r, 50), rel=1e-12)
    assert item["radial_m"]["r95"] == pytest.approx(np.percentile(r, 95), rel=1e-12)
    drms = math.sqrt(np.mean(r * r))
    assert item["radial_m"]["drms"] == pytest.approx(drms, rel=1e-12)
    assert item["radial_m"]["drms2"] == pytest.approx(2 * drms, rel=1e-12)
    assert item["total_error_m"]["he_abs"] is not None
    assert StaticCore(rover.static).result()["radial_m"]["cep50"] is None  # type: ignore[arg-type]


def _papers_circle() -> FixArray:
    """The paper's self-accuracy test: a 0.98 m circle at 0.07 m/s, 1 Hz, 1 cm noise, the
    antenna standing still 15 s before and after (the whole log 121 s)."""
    return simulate_path_run(
        TRIAL,
        SMALL,
        speed_mps=0.07,
        rate_hz=1.0,
        noise_m=0.01,
        stand_before_s=15.0,
        stand_after_s=15.0,
        sog_noise_mps=0.003,
        seed=5,
    ).fixes


def test_automatic_runs_at_the_papers_scale_batch_and_streaming() -> None:
    """With default settings (no [runs] block) the paper's circle with standing before and
    after gives exactly one run of ~91 s (one loop: 6.16 m at 0.07 m/s = 88 s, from the last
    fix at rest before to the first fix past the start), offline and streaming alike."""
    fx = _papers_circle()
    total = (int(fx.t_ns[-1]) - int(fx.t_ns[0])) * 1e-9
    assert total > 115
    runs = segment_runs(fx, SMALL, TRIAL, mode="auto")
    assert len(runs) == 1
    part = fx.take(runs[0])
    item = evaluate_run(part, SMALL, TRIAL)
    assert 86.0 <= item["duration_s"] <= 93.0
    seg = RunSegmenter(SMALL, TRIAL)
    events = []
    for a, b in itertools.pairwise([0, 7, 40, 41, 90, len(fx)]):
        events += seg.update(fx.take(slice(a, b)))
    events += seg.finish()
    assert [(e.kind, e.index) for e in events] == [
        ("start", runs[0].start),
        ("end", runs[0].stop - 1),
    ]


def test_streaming_covers_the_new_keys() -> None:
    """Any split gives the batch figures for every new key (the property tests in
    test_engine compare whole items; this one names the keys)."""
    fx = _papers_circle()
    q = fx.quality.copy()
    q[50:60] = 5
    fx = _with(fx, quality=q)
    batch = evaluate_run(fx, SMALL, TRIAL)
    acc = RunAccumulator(SMALL, TRIAL)
    for a, b in itertools.pairwise([0, 3, 4, 51, 52, 70, len(fx)]):
        acc.update(fx.take(slice(a, b)))
    got = acc.snapshot()
    for k in ("length_bridged_m", "curvature_points", "availability", "by_quality_error_m"):
        assert json.dumps(got[k]) == json.dumps(batch[k]) or got[k] == pytest.approx(batch[k])
    for k in ("rms", "p50_abs", "p95_abs", "he_abs"):
        assert got["error_m"][k] == pytest.approx(batch["error_m"][k], rel=1e-9)
    assert got["heading_error_deg"]["he_abs"] == pytest.approx(
        batch["heading_error_deg"]["he_abs"], rel=1e-9
    )


def test_papers_experiments_simulated_land_near_tables_1_to_4(tmp_path: Path) -> None:
    """`navtest demo --offline --scenario paper`: both experiments through the simulator,
    NMEA, the log reader and the engine, one run each by the automatic rule; the figures that
    the simulation's parameters come from land near the paper's (the distribution tables and
    the noise-dominated B_E are compared in the closing note, not asserted)."""
    _trial, params = load_scenario(PAPER_SCENARIO)
    assert set(params) == {"selfcheck", "field"}
    rep = paper_example(tmp_path)
    assert sorted(p.name for p in tmp_path.glob("*.nmea")) == ["field.nmea", "selfcheck.nmea"]
    runs = {r["rover"]: r for r in rep["runs"]}
    assert [r["rover"] for r in rep["runs"]].count("selfcheck") == 1
    rows = {(r["table"], r["row"]): r for r in rep["paper_comparison"]}
    assert len(rep["paper_comparison"]) == 2 * (11 + 9)

    def near(table: str, row: str, rel: float) -> None:
        r = rows[(table, row)]
        assert r["navtest"] == pytest.approx(r["paper"], rel=rel), (table, row, r)

    for table in ("Table 1", "Table 3"):
        near(table, "Total time T", 0.05)
        near(table, "Average speed", 0.1)
        near(table, "Path length P_L", 0.05)
        near(table, "En", 0.25)
        near(table, "Mean error", 0.25)
    near("Table 3", "Ex", 0.15)
    assert runs["selfcheck"]["distribution"]["bin_width_m"] == 0.02
    assert runs["field"]["distribution"]["bin_width_m"] == 1.0
    assert json.dumps(rep, allow_nan=False)
