"""The viewer's pure parts: planned-path geometry, colour scale, decimation, track batching,
the model fed with messages (no browser, no Zenoh)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navtest import schema
from navtest.trial import CirclePath, LinePath, PolygonPath, SinePath, Trial, load_trial
from viewer import geometry, panels
from viewer.cli import DEMO_TRIAL
from viewer.model import TrackLayers, ViewerModel, drawable_upto


def _fix(
    trial: Trial,
    rover: str,
    seq: int,
    e: float,
    n: float,
    q: int = 4,
    t0: int = 10**18,
    **kw: Any,
) -> schema.Fix:
    lat, lon, h = trial.frame().to_geodetic([e], [n], [0.0])
    return schema.Fix(
        rover=rover,
        seq=seq,
        t_gnss_ns=t0 + seq * 100_000_000,
        t_pub_ns=t0,
        lat_deg=float(lat[0]),
        lon_deg=float(lon[0]),
        h_m=float(h[0]),
        quality=q,
        **kw,
    )


# ------------------------------------------------------------------ geometry


def test_circle_drawn_within_chord_tolerance() -> None:
    p = CirclePath((3.0, -2.0), 8.0)
    pts = geometry.planned_points(p)
    r = np.hypot(pts[:, 0] - 3.0, pts[:, 1] + 2.0)
    assert np.allclose(r, 8.0, atol=1e-9)  # vertices on the circle
    mid = (pts[1:] + pts[:-1]) / 2  # chord midpoints: the worst deviation
    sag = 8.0 - np.hypot(mid[:, 0] - 3.0, mid[:, 1] + 2.0)
    assert sag.max() <= 0.002 + 1e-12
    assert np.allclose(pts[0], pts[-1])  # closed
    # ccw: positive signed area
    area = 0.5 * np.sum(pts[:-1, 0] * pts[1:, 1] - pts[1:, 0] * pts[:-1, 1])
    assert area > 0
    cw = geometry.planned_points(CirclePath((0.0, 0.0), 1.0, direction="cw"))
    area_cw = 0.5 * np.sum(cw[:-1, 0] * cw[1:, 1] - cw[1:, 0] * cw[:-1, 1])
    assert area_cw < 0


def test_line_and_polygon_exact() -> None:
    assert geometry.planned_points(LinePath((0, 0), (10, 5))).tolist() == [[0, 0], [10, 5]]
    poly = geometry.planned_points(PolygonPath(((10, 0), (50, 0), (50, 40), (10, 40))))
    assert poly.tolist() == [[10, 0], [50, 0], [50, 40], [10, 40], [10, 0]]


@settings(max_examples=40, deadline=None)
@given(
    heading=st.floats(0, 360),
    a=st.floats(0.1, 5),
    b=st.floats(1, 30),
    length=st.floats(5, 100),
)
def test_sine_follows_its_definition(heading: float, a: float, b: float, length: float) -> None:
    p = SinePath((5.0, -3.0), a, b, length, heading)
    pts = geometry.sine_points(p)
    h = math.radians(heading)
    d = np.array([math.sin(h), math.cos(h)])
    left = np.array([-d[1], d[0]])
    rel = pts - np.array([5.0, -3.0])
    s = rel @ d
    y = rel @ left
    assert np.allclose(y, a * np.sin(math.pi * s / b), atol=1e-9)
    assert s[0] == pytest.approx(0) and s[-1] == pytest.approx(length)


def test_demo_sine_starts_east_with_left_positive() -> None:
    # heading 90 (east): the first crest is north of the baseline (left of the direction)
    p = SinePath((0.0, 0.0), 2.0, 10.0, 60.0, 90.0)
    pts = geometry.sine_points(p)
    i = np.argmin(np.abs(pts[:, 0] - 5.0))
    assert pts[i, 1] == pytest.approx(2.0, abs=1e-3)


def test_dashes_lie_on_the_path() -> None:
    pts = geometry.planned_points(CirclePath((0.0, 0.0), 5.0))
    seg = geometry.dashed_segments(pts, 0.5, 0.01)
    r = np.hypot(seg[:, :, 0], seg[:, :, 1])
    assert np.allclose(r, 5.0, atol=0.01)
    total = np.hypot(*(seg[:, 1, :2] - seg[:, 0, :2]).T).sum()
    assert total == pytest.approx(math.pi * 5.0, rel=0.05)  # half drawn, half gaps


def test_area_covers_everything_and_grid_is_nice() -> None:
    trial = load_trial(DEMO_TRIAL)
    a = geometry.trial_area(trial)
    for r in trial.rovers:
        pts = (
            geometry.planned_points(r.path) if r.path is not None else np.array([r.static.target_m])  # type: ignore[union-attr]
        )
        assert (pts[:, 0] >= a.min_e).all() and (pts[:, 0] <= a.max_e).all()
        assert (pts[:, 1] >= a.min_n).all() and (pts[:, 1] <= a.max_n).all()
    m = a.cell_m / 10 ** math.floor(math.log10(a.cell_m))
    assert m in (1.0, 2.0, 5.0)
    assert 8 <= max(a.size) / a.cell_m <= 40


def test_diverging_scale() -> None:
    c = geometry.diverging_rgb([-10, -0.3, 0.0, 0.3, 10, np.nan], 0.3)
    assert c[0].tolist() == c[1].tolist()  # clamped
    assert c[3].tolist() == c[4].tolist()
    assert c[1][2] > c[1][0]  # negative is blue
    assert c[3][0] > c[3][2]  # positive is red
    assert c[2].tolist() == [255, 235, 90]  # centre: pale yellow, not the planned white
    ev = np.array([True, True, False])
    tc = geometry.track_colors(np.array([0.1, np.nan, 0.1]), ev, 0.3)
    assert tuple(tc[1]) == geometry.UNKNOWN_RGB
    assert tuple(tc[2]) == geometry.GREY_RGB


def _dist_to_polyline(px: float, py: float, e: np.ndarray, n: np.ndarray) -> float:
    """Distance of a point to the polyline through (e, n)."""
    best = math.inf
    for i in range(len(e) - 1):
        de, dn = e[i + 1] - e[i], n[i + 1] - n[i]
        L2 = de * de + dn * dn
        t = 0.0 if L2 == 0 else min(1.0, max(0.0, ((px - e[i]) * de + (py - n[i]) * dn) / L2))
        best = min(best, math.hypot(px - e[i] - t * de, py - n[i] - t * dn))
    return best


def test_simplify_straight_curve_and_flags() -> None:
    e = np.linspace(0, 10, 1001)
    n = np.zeros_like(e)
    keep = np.zeros(e.size, dtype=bool)
    keep[503] = True
    idx = geometry.simplify(e, n, 0.05, keep)
    assert idx.tolist() == [0, 503, 1000]  # a straight line: its ends and the forced point
    assert geometry.simplify(e[:2], n[:2], 1.0).tolist() == [0, 1]
    assert geometry.simplify(e, n, 0.0).size == e.size  # tolerance 0: raw
    # a circle of 10 m: the chord sagitta r (1 - cos(a / 2)) <= tol sets the vertex count
    a = np.linspace(0, 2 * np.pi, 2001)
    ce, cn = 10 * np.cos(a), 10 * np.sin(a)
    idx = geometry.simplify(ce, cn, 0.05, None)
    need = 2 * np.pi / (2 * np.arccos(1 - 0.05 / 10))
    assert need <= idx.size - 1 <= 2.5 * need
    # the colour value: a straight line whose error ramps keeps vertices so the linearly
    # interpolated value stays within value_tol
    err = np.where(e < 5, 0.0, (e - 5) * 0.1)  # 0 then a ramp to 0.5
    idx = geometry.simplify(e, n, 0.05, None, err, 0.02)
    assert 3 <= idx.size <= 10
    vi = np.interp(e, e[idx], err[idx])
    assert np.abs(vi - err).max() <= 0.02 + 1e-9


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=2, max_size=60),
    st.floats(0.01, 5.0),
)
def test_simplify_bounds_every_dropped_point(pts: list[tuple[float, float]], tol: float) -> None:
    e = np.array([p[0] for p in pts])
    n = np.array([p[1] for p in pts])
    idx = geometry.simplify(e, n, tol, None)
    assert idx[0] == 0 and idx[-1] == len(pts) - 1
    assert np.all(np.diff(idx) > 0)
    # each dropped point lies within tol of the chord of the kept points around it
    for a, b in itertools.pairwise(idx):
        for i in range(a + 1, b):
            d = _dist_to_polyline(e[i], n[i], e[[a, b]], n[[a, b]])
            assert d <= tol * (1 + 1e-9) + 1e-9


def test_heading_quaternion() -> None:
    w, _x, _y, z = geometry.heading_wxyz(90.0)  # east = +x: identity
    assert w == pytest.approx(1.0) and z == pytest.approx(0.0)
    w, _x, _y, z = geometry.heading_wxyz(0.0)  # north: +90 deg about z
    assert math.degrees(2 * math.atan2(z, w)) == pytest.approx(90.0)


# ------------------------------------------------------------------ model


def test_model_tracks_errors_runs_and_finals() -> None:
    trial = load_trial(DEMO_TRIAL)
    m = ViewerModel(trial)
    now = time.time_ns()
    for i in range(1, 21):
        m.handle(_fix(trial, "r2", i, -60 + i * 0.5, -20.0 + 0.1, speed_mps=1.5), now)
    m.handle(_fix(trial, "r2", 5, 0.0, 0.0), now)  # duplicate seq: ignored
    tr = m.rovers["r2"].track
    assert len(tr) == 20
    assert tr.north_m.view[0] == pytest.approx(-19.9, abs=1e-6)
    # the evaluator's errors: only the latest at first, then the exact per-fix list
    m.handle(
        schema.LiveMetrics(
            rover="r2", run=1, state="running", t_pub_ns=now, last_seq=10, error_m=0.1
        ),
        now,
    )
    m.handle(
        schema.LiveMetrics(
            rover="r2",
            run=1,
            state="running",
            t_pub_ns=now,
            last_seq=20,
            error_m=0.3,
            recent_seq=[18, 19, 20],
            recent_error_m=[0.25, float("nan"), 0.3],
        ),
        now,
    )
    err = tr.display_errors(20)
    assert np.isnan(err[:9]).all()  # before the first published error: unknown
    assert err[9] == pytest.approx(0.1)
    assert err[17] == pytest.approx(0.25)
    assert err[18] == pytest.approx(0.275)  # NaN from the wire is ignored: interpolated
    assert m.rovers["r2"].run_info(1).first_seq == 10
    m.handle(schema.FinalReport(rover="r2", run=1, t_pub_ns=now, report={"duration_s": 9.5}), now)
    m.handle(schema.FinalReport(rover="r2", run=1, t_pub_ns=now, report={"duration_s": 9.5}), now)
    assert m.finals == [("r2", 1)]
    assert m.run_fix_range("r2", 1) == (9, 20)
    # an unknown rover is shown, marked as not in the trial
    m.handle(_fix(trial, "zz9", 1, 0.0, 0.0), now)
    assert not m.rovers["zz9"].listed
    # base antenna from its status
    m.handle(
        schema.BaseStatus(
            base="b7",
            t_pub_ns=now,
            antenna_lat_deg=trial.origin.lat_deg,
            antenna_lon_deg=trial.origin.lon_deg,
        ),
        now,
    )
    assert m.bases["b7"].east_m == pytest.approx(0.0, abs=1e-6)


def test_silent_evaluator_leaves_no_stale_colour() -> None:
    trial = load_trial(DEMO_TRIAL)
    m = ViewerModel(trial)
    for i in range(1, 41):  # 10 Hz
        m.handle(_fix(trial, "r1", i, float(i), 0.0), 0)
    tr = m.rovers["r1"].track
    tr.set_errors([5], [0.2])
    err = tr.display_errors(40)
    assert np.isfinite(err[4:20]).all()  # held 1.5 s after the last published error
    assert np.isnan(err[20:]).all()  # then unknown, never the stale value
    tr.set_errors([40], [0.1])  # a later error 3.5 s after: too far apart to interpolate
    err = tr.display_errors(40)
    assert np.isnan(err[25:39]).all() and err[39] == pytest.approx(0.1)


def test_marker_heading_from_course_or_motion() -> None:
    trial = load_trial(DEMO_TRIAL)
    m = ViewerModel(trial)
    m.handle(_fix(trial, "r1", 1, 0.0, 0.0), 0)
    m.handle(_fix(trial, "r1", 2, 0.0, 1.0), 0)  # moved north, no course
    h = m.rovers["r1"].heading_deg
    assert min(h, 360.0 - h) == pytest.approx(0.0, abs=0.01)
    m.handle(_fix(trial, "r1", 3, 0.0, 1.0, course_deg=123.0), 0)
    assert m.rovers["r1"].heading_deg == 123.0
    # a late fix (older GNSS time) does not move the marker back
    m.handle(_fix(trial, "r1", 0, 5.0, 5.0), 0)
    assert m.rovers["r1"].last_fix is not None and m.rovers["r1"].last_fix.seq == 3


def test_fix_batch_with_bad_items_keeps_good_ones() -> None:
    trial = load_trial(DEMO_TRIAL)
    m = ViewerModel(trial)
    good = _fix(trial, "r3", 1, 10.0, 0.0).to_dict()
    bad = dict(good, seq=2, lat_deg="north")
    missing = {k: v for k, v in good.items() if k != "lat_deg"}
    m.handle(schema.FixBatch(rover="r3", t_pub_ns=1, fixes=[good, bad, missing]), 0)
    assert len(m.rovers["r3"].track) == 1
    assert m.counts == {"fix_batch_item:bad_field": 1, "fix_batch_item:missing_field": 1}


def test_layers_batch_merge_and_bound_nodes() -> None:
    trial = load_trial(DEMO_TRIAL)
    m = ViewerModel(trial)
    lay = TrackLayers("/t", fanout=4, tolerances_m=(0.0, 0.1, 0.5))
    rovers = ["r1", "r2", "r3"]
    added = removed = 0
    max_nodes = 0
    seq = 0
    for _tick in range(200):
        for _ in range(5):
            seq += 1
            ang = seq * 0.01
            for k, rid in enumerate(rovers):
                m.handle(_fix(trial, rid, seq, 8 * math.cos(ang) + 30 * k, 8 * math.sin(ang)), 0)
        tracks = {r: m.rovers[r].track for r in rovers}
        ops = lay.update(tracks, {r: seq for r in rovers}, 0, 0.3, min_new=5)
        added += sum(o.op == "add" for o in ops)
        removed += sum(o.op == "remove" for o in ops)
        for o in ops:
            if o.op == "add":
                assert o.points is not None and o.colors is not None
                assert o.points.shape == o.colors.shape and o.points.shape[1:] == (2, 3)
        max_nodes = max(max_nodes, lay.node_count())
    assert lay.drawn_upto == {"r1": 1000, "r2": 1000, "r3": 1000}
    assert added - removed == lay.node_count()
    # one node per flush for ALL rovers; bounded by the fan-out per level
    assert added <= 200 + 200 // 4 + 200 // 16 + 1
    assert max_nodes <= 3 + 3 + 200 // 16 + 1
    assert lay.update(tracks, {r: seq for r in rovers}, 0, 0.3) == []  # nothing new, nothing sent
    # far below resending every whole track every tick
    whole_every_tick = sum(3 * i * 5 * 2 * 3 * 5 for i in range(1, 201))
    assert lay.bytes_sent < whole_every_tick / 20
    # a rebuild draws each whole track as one node: first and last fix of every rover in it
    ops = lay.rebuild(tracks, 0, 0.3)
    adds = [o for o in ops if o.op == "add"]
    assert len(adds) == 1 and lay.node_count() == 1
    assert sum(o.op == "remove" for o in ops) == added - removed
    pts = adds[0].points
    assert pts is not None
    for r in rovers:
        tr = tracks[r]
        for i in (0, len(tr) - 1):
            p = np.array([tr.east_m.view[i], tr.north_m.view[i]], dtype=np.float32)
            assert (np.abs(pts[:, :, :2] - p).sum(axis=2) < 1e-3).any()


def test_layers_break_gaps_and_grey_low_quality() -> None:
    trial = load_trial(DEMO_TRIAL)
    m = ViewerModel(trial)
    t0 = 10**18
    for i in range(1, 11):
        m.handle(_fix(trial, "r2", i, float(i), 0.0, q=4 if i <= 5 else 1, t0=t0), 0)
    # a 10 s gap in GNSS time, then more fixes
    for i in range(11, 15):
        m.handle(_fix(trial, "r2", i, float(i), 0.0, t0=t0 + 10 * 10**9), 0)
    lay = TrackLayers("/t")
    ops = lay.update({"r2": m.rovers["r2"].track}, {"r2": 14}, trial.min_rank, 0.3)
    (op,) = ops
    assert op.points is not None and op.colors is not None
    xs = op.points[:, :, 0]
    # no segment joins fix 10 and fix 11 across the gap
    assert not ((xs[:, 0] == 10.0) & (xs[:, 1] == 11.0)).any()
    grey = np.all(op.colors == np.array(geometry.GREY_RGB, dtype=np.uint8), axis=2)
    # fixes 6..10 are single (below rtk_fixed): their endpoints grey, not removed
    seg_from_7 = np.flatnonzero(np.isclose(xs[:, 0], 7.0))
    assert seg_from_7.size == 1 and grey[seg_from_7[0]].all()


def test_drawable_waits_for_errors_then_settles() -> None:
    trial = load_trial(DEMO_TRIAL)
    m = ViewerModel(trial)
    t_rx = 10**18
    for i in range(1, 11):
        m.handle(_fix(trial, "r2", i, float(i), 0.0), t_rx + i * 10**8)
    tr = m.rovers["r2"].track
    now = t_rx + 10 * 10**8
    assert drawable_upto(tr, now, 1.0) == 0  # just arrived, no error known
    tr.set_errors([6], [0.05])
    assert drawable_upto(tr, now, 1.0) == 6
    assert drawable_upto(tr, now + 2 * 10**9, 1.0) == 10  # settled: drawn anyway


# ------------------------------------------------------------------ panels


def test_metric_rows_paper_units_and_nulls() -> None:
    rep = {
        "speed_kmh": {"max": 9.754, "min": 7.438, "avg": 8.337},
        "duration_s": 348.0,
        "length_m": 805.883,
        "curvature_energy": 0.002,
        "error_m": {
            "n": 349,
            "max": 3.939,
            "mean_abs": 1.917,
            "ex": 1.177,
            "en": 1.944,
            "he": 0.675,
            "he_clamped": True,
        },
        "heading_error_deg": {"n": 1, "max_abs": None, "mean_abs": None},
        "fixes": {"total": 350, "used": 349},
    }
    rows = {a: (b, c) for a, b, c in panels.metric_rows(rep)}
    assert rows["Max speed"] == ("9.754", "km/h")
    assert rows["Avg speed"] == ("8.337", "km/h")
    assert rows["T (time)"] == ("348.0", "s")
    assert rows["P_L (length)"] == ("805.88", "m")
    assert rows["Ex / En / He"] == ("1.177 / 1.944 / 0.675*", "m")
    assert rows["Heading err. max / mean"] == ("— / —", "deg")
    assert rows["Fixes used / total"][0] == "349 / 350"
    html = panels.metric_table_html(rep, "r3")
    assert "He clamped" in html
    st_rows = panels.metric_rows(
        {"arrivals": 5, "total_error_m": {"max": 0.1, "ex": 0.05, "en": 0.02, "he": None}}
    )
    assert st_rows[0] == ("Arrivals", "5", "")
    assert st_rows[1][1] == "0.100 / 0.050 / 0.020 / —"


def test_distribution_series_and_bad_input() -> None:
    w = 0.02
    edges = [(-4.5 + i) * w for i in range(10)]
    prob = [0.0, 0, 0, 0.26, 0.6, 0.13, 0.01, 0, 0, 0, 0.0]
    x, y = panels.distribution_series({"edges_m": edges, "probability": prob})  # type: ignore[misc]
    assert x.size == y.size == 44
    assert x[0] == pytest.approx(-5.5 * w) and x[-1] == pytest.approx(5.5 * w)
    assert y.max() == pytest.approx(0.6)
    assert panels.distribution_series(None) is None
    assert panels.distribution_series({"edges_m": edges, "probability": prob[:-1]}) is None
    assert panels.distribution_series({"edges_m": ["a"] * 10, "probability": prob}) is None


def test_status_colours() -> None:
    assert panels.corr_age_color(1.0) == panels.GREEN
    assert panels.corr_age_color(12.0) == panels.AMBER
    assert panels.corr_age_color(45.0) == panels.RED
    assert panels.corr_age_color(None) == panels.RED
    h = panels.status_html(
        solution="rtk_float",
        corr_age_s=8.0,
        fix_age_s=0.2,
        sats=17,
        run_state="running",
        run=2,
        pending=None,
        listed=True,
        evaluator_seen=True,
    )
    assert "RTK float" in h and panels.AMBER in h and "run 2" in h


# ------------------------------------------------------------------ view (what the page shows)


def test_intake_decodes_counts_bad_samples_and_keeps_order() -> None:
    from viewer.view import Intake

    trial = load_trial(DEMO_TRIAL)
    model = ViewerModel(trial)
    intake = Intake()
    key = "navtest/demo/rover/r1/fix"
    for i in range(1, 6):
        intake.push(key, _fix(trial, "r1", i, float(i), 0.0, speed_mps=1.0).encode(), 10**18)
    intake.push(key, b"\xc1 not msgpack", 10**18)
    intake.push(key, _fix(trial, "r2", 9, 0.0, 0.0).encode(), 10**18)  # r2's fix on r1's key
    intake.push(key, _fix(trial, "r1", 6, 6.0, 0.0).encode(), 10**18)
    assert intake.drain(model) == 8
    assert intake.rejects == {"rover:not_msgpack": 1, "rover:rover_mismatch": 1}
    assert intake.fix_count == 6
    assert model.rovers["r1"].track.seq.view.tolist() == [1, 2, 3, 4, 5, 6]
    assert "r2" not in model.rovers or len(model.rovers["r2"].track) == 0


def test_intake_bounds_live_samples_waiting_for_the_tick() -> None:
    from viewer.view import Intake

    trial = load_trial(DEMO_TRIAL)
    model = ViewerModel(trial)
    intake = Intake(max_waiting=3)
    key = "navtest/demo/rover/r1/fix"
    taken = [
        intake.offer(key, _fix(trial, "r1", i, float(i), 0.0).encode(), 10**18) for i in range(5)
    ]
    assert taken == [True, True, True, False, False]
    assert intake.rejects == {"rover:inbox_full": 2}
    intake.push(key, _fix(trial, "r1", 9, 9.0, 0.0).encode(), 10**18)  # replays: no bound
    assert intake.drain(model) == 4
    assert intake.offer(key, _fix(trial, "r1", 10, 10.0, 0.0).encode(), 10**18)


def test_intake_counts_a_flood_of_bad_samples_in_one_log_line(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from viewer.view import Intake

    intake = Intake()
    with caplog.at_level("WARNING", logger="navtest.viewer"):
        for _ in range(10_000):
            intake.reject("navtest/demo/rover/r1/fix", "not_msgpack", "junk")
    assert intake.rejects == {"rover:not_msgpack": 10_000}
    assert len(caplog.records) == 1


def test_view_markers_plots_labels_and_static_scene() -> None:
    from viewer import view

    trial = load_trial(DEMO_TRIAL)
    model = ViewerModel(trial)
    fixes = [
        _fix(trial, "r1", i, float(i), 0.0, speed_mps=2.0, course_deg=90.0) for i in range(1, 3001)
    ]
    model.add_fixes("r1", fixes, 10**18)
    m = view.markers(model)
    k = m.ids.index("r1")
    assert m.scales[k] == 1.0 and m.positions[k, 0] == pytest.approx(3000.0, abs=1e-3)
    assert all(m.scales[i] == 0 for i, rid in enumerate(m.ids) if rid != "r1")  # no fix yet
    assert m.key() == view.markers(model).key()
    # 300 s at 10 Hz thinned to 600 points, x = s before the newest fix, km/h
    ps = view.plot_series(model.rovers["r1"].track, 300.0, 600)
    assert ps.speed is not None and ps.heading is not None
    assert len(ps.speed[0]) == 600 and ps.speed[0][-1] == 0.0 and ps.speed[0][0] >= -300.0
    assert np.allclose(ps.speed[1], 7.2) and np.allclose(ps.heading[1], 90.0)
    assert view.plot_series(model.rovers["r2"].track, 300.0, 600) == view.PlotSeries(None, None)
    # the finished-runs dropdown: newest first, and back
    labels = view.run_labels([("r1", 1), ("r2", 3)])
    assert labels == ("r2 · run 3", "r1 · run 1")
    assert [view.parse_run_label(x) for x in labels] == [("r2", 3), ("r1", 1)]
    assert view.run_labels([]) == ("none yet",) and view.parse_run_label("none yet") is None
    # the static scene: a label per rover's path or target, segments in two arrays
    st = view.static_scene(trial, 1.0, labels_visible=True)
    assert len(st.labels) == len(trial.rovers) and st.thin is not None and st.bold is not None
    assert st.thin.shape[1:] == (2, 3) and st.bold.shape[1:] == (2, 3)
    # zoom over r1's planned path; the camera looks at its middle
    pos, look = view.zoom_target(trial, "r1", model.rovers["r1"].track) or ((0, 0, 0), (0, 0, 0))
    spec = trial.rover("r1")
    assert spec is not None and spec.path is not None
    pts = geometry.planned_points(spec.path)
    mid = (pts.min(axis=0) + pts.max(axis=0)) / 2
    assert look[:2] == pytest.approx(tuple(mid)) and pos[2] > 0


def test_status_panels_show_each_links_state_reconnects_and_last_return() -> None:
    """The rover's and the base's reconnect fields, fed as status messages into the model,
    come out as one line each: state, count, and the time of the status whose count rose."""
    from viewer import view

    model = ViewerModel(load_trial(DEMO_TRIAL))
    t0 = 1_780_322_400_000_000_000  # 2026-06-01 14:00:00 UTC
    rover = schema.RoverStatus(
        rover="r1", t_pub_ns=t0, source_reconnects=1, zenoh_state="connected"
    )
    model.handle(rover, t0)
    # 131 s later the receiver link came back twice more; Zenoh still up
    model.handle(dataclasses.replace(rover, t_pub_ns=t0 + 131 * 10**9, source_reconnects=3), t0)
    rv = model.rovers["r1"]
    line = view.rover_links_html(rv)
    assert "receiver: connected, 3 reconnects, last 14:02:11 UTC · zenoh: connected" in line
    assert panels.GREY in line and line in view.status_html(rv, t0, replay=False)

    # a link down shows its last failure, in red; a count seen only once has no time
    base = schema.BaseStatus(base="b1", t_pub_ns=t0, state="reconnecting", source_reconnects=2,
                             source_error="caster refused: 401", zenoh_state="disconnected",
                             zenoh_reconnects=1, zenoh_error="tcp/127.0.0.1:7447 lost")  # fmt: skip
    model.handle(base, t0)
    bline = view.base_links_html(model.bases["b1"], "b1")
    assert (
        "base b1 source: reconnecting (caster refused: 401), 2 reconnects · "
        "zenoh: disconnected (tcp/127.0.0.1:7447 lost), 1 reconnect<" in bline
    )
    assert panels.RED in bline
    summary = view.summary_html([], 0, 1, 0.0, 0, 0, 0, (bline,))
    assert "caster refused" in summary
    assert view.rover_links_html(model.rover("r9")) == ""  # no status yet


def test_a_restarted_rover_s_fixes_extend_its_track() -> None:
    """A rover started again counts seq from 0: its new fixes (later GNSS times) are not
    duplicates of the first run's, and a seq then names the newest fix that had it."""
    trial = load_trial(DEMO_TRIAL)
    m = ViewerModel(trial)
    now = time.time_ns()
    for i in range(10):
        m.handle(_fix(trial, "r2", i, -60 + i * 0.5, -20.0), now)
    m.handle(_fix(trial, "r2", 3, -60 + 3 * 0.5, -20.0), now)  # a duplicate delivery
    for i in range(5):  # the restarted process, 60 s later
        m.handle(_fix(trial, "r2", i, -50 + i * 0.5, -20.0, t0=10**18 + 60 * 10**9), now)
    tr = m.rovers["r2"].track
    assert len(tr) == 15
    assert tr.index_of(2) == 12
    assert tr.east_m.view[-1] == pytest.approx(-48.0, abs=1e-6)


def test_a_long_trial_keeps_only_the_trail_and_its_nodes() -> None:
    """Three rovers at 1 Hz for 2 hours of GNSS time, trimmed to a 10-minute trail every
    10 s as the app does: each track keeps at most the trail (plus the trim's slack), its
    columns' memory shrinks with it, errors still land by seq, the nodes' index ranges stay
    inside the tracks, and the scene's nodes stay bounded instead of growing with the run."""
    trial = load_trial(DEMO_TRIAL)
    m = ViewerModel(trial)
    lay = TrackLayers("/t", fanout=4, tolerances_m=(0.0, 0.1, 0.5))
    rovers = ["r1", "r2", "r3"]
    trail_s = 600.0
    live: set[str] = set()
    max_len = max_nodes = 0
    for tick in range(720):  # 10 s of fixes a tick
        for s in range(tick * 10, (tick + 1) * 10):
            ang = s * 0.01
            for k, rid in enumerate(rovers):
                f = _fix(trial, rid, s, 8 * math.cos(ang) + 30 * k, 8 * math.sin(ang))
                t = 10**18 + s * 10**9
                m.handle(dataclasses.replace(f, t_gnss_ns=t), t)  # (arriving as made)
        tracks = {r: m.rovers[r].track for r in rovers}
        ops = lay.update(tracks, {r: len(tracks[r]) for r in rovers}, 0, 0.3, min_new=5)
        for rid, k in m.trim(trail_s).items():
            ops += lay.shift(rid, k)
        for o in ops:
            if o.op == "add":
                live.add(o.name)
            else:
                live.discard(o.name)
        assert live == {c.name for lv in lay.levels for c in lv if c.segments}
        for r in rovers:
            tr = tracks[r]
            assert 0 <= lay.drawn_upto[r] <= len(tr)
            for lv in lay.levels:
                for c in lv:
                    a, b = c.ranges.get(r, (0, 1))
                    assert 0 <= a < b <= len(tr)
        max_len = max(max_len, max(len(tracks[r]) for r in rovers))
        max_nodes = max(max_nodes, lay.node_count())
    tr = m.rovers["r1"].track
    newest = int(tr.t_ns.view[-1])
    assert newest - int(tr.t_ns.view[0]) <= (trail_s + 256 + 10) * 1e9
    assert max_len <= trail_s + 256 + 10  # the trail and the trim's block, not 2 h (7,200)
    assert tr.t_ns.raw.shape[0] <= 4 * max_len  # the backing arrays shrank too
    assert max_nodes <= 3 + 3 + 12, max_nodes  # bounded by the trail, not by the run
    # errors still find their fixes by seq after the indices moved
    last = int(tr.seq.view[-1])
    assert tr.set_errors([last, 5], [0.01, 0.02]) == 1  # seq 5 was forgotten
    assert tr.error_m.view[tr.index_of(last)] == 0.01
    # a 1 s trail at 10 Hz: the fixes more than 1 s before the newest go in one block
    m2 = ViewerModel(trial)
    for s in range(3000):
        m2.handle(_fix(trial, "r1", s, s * 0.1, 0.0), 10**18 + s * 100_000_000)
    assert m2.trim(1.0) == {"r1": 2989} and len(m2.rovers["r1"].track) == 11
    assert m2.trim(1.0) == {}  # nothing more to forget
    # a fix dated years ahead (a week-number rollover) does not empty the track: the trail
    # counts by arrival
    bad = dataclasses.replace(_fix(trial, "r1", 3000, 0.0, 0.0), t_gnss_ns=10**18 + 10**17)
    m2.handle(bad, 10**18 + 3000 * 100_000_000)
    assert m2.trim(1.0) == {} and len(m2.rovers["r1"].track) == 12
    # ... nor freeze its marker: the next real fix moves it
    assert m2.rovers["r1"].last_fix is not None and m2.rovers["r1"].last_fix.seq == 2999
    m2.handle(_fix(trial, "r1", 3001, 5.0, 0.0), 10**18 + 3001 * 100_000_000)
    assert m2.rovers["r1"].last_fix.seq == 3001 and m2.counts["marker_time_ahead"] == 1


def test_rovers_not_in_the_trial_are_capped() -> None:
    """Rover ids come from the network: a peer inventing 1,000 of them gets 64 followed (each
    a track and a panel), the rest counted `rover_cap`, and the trial's rovers go on."""
    trial = load_trial(DEMO_TRIAL)
    m = ViewerModel(trial)
    listed = len(m.rovers)
    for k in range(1000):
        m.handle(_fix(trial, f"bogus{k}", 1, 0.0, 0.0), 0)
        m.handle(schema.LiveMetrics(rover=f"bogus{k}", run=0, state="idle", t_pub_ns=1), 0)
    assert len(m.rovers) == listed + 64
    assert m.counts["rover_cap"] == 2 * (1000 - 64)
    m.handle(_fix(trial, "r1", 1, 1.0, 2.0), 0)
    m.handle(_fix(trial, "bogus3", 2, 1.0, 2.0), 0)  # one already followed goes on too
    assert len(m.rovers["r1"].track) == 1 and len(m.rovers["bogus3"].track) == 2
    # the live path (Intake, fixes batched per rover): the same cap, among the rejects
    from viewer.view import Intake

    m2, intake = ViewerModel(trial), Intake()
    for k in range(200):
        key = f"navtest/demo/rover/x{k}/fix"
        intake.push(key, _fix(trial, f"x{k}", 1, 0.0, 0.0).encode(), 10**18)
    intake.push("navtest/demo/rover/r1/fix", _fix(trial, "r1", 1, 0.0, 0.0).encode(), 10**18)
    assert intake.drain(m2) == 201
    assert len(m2.rovers) == listed + 64 and intake.rejects == {"rover:rover_cap": 136}
    assert len(m2.rovers["r1"].track) == 1
