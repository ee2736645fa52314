"""Path models: signed errors of points placed at known offsets, tangents, arc positions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from evaluator.paths import PathModel, path_model, wrap_deg
from navtest.trial import CirclePath, LinePath, PolygonPath, PolylinePath, SinePath


def fl(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Finite floats in [lo, hi]."""
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def _check_offsets(model: PathModel, s: np.ndarray, left: np.ndarray, tol: float = 1e-9) -> None:
    e, n = model.offset_points(s, left)
    m = model.match(e, n)
    np.testing.assert_allclose(m.error_m, model.left_sign * left, atol=tol)
    if model.closed:
        ds = np.mod(m.s_m - s + model.length_m / 2, model.length_m) - model.length_m / 2
    else:
        ds = m.s_m - s
    np.testing.assert_allclose(ds, 0.0, atol=1e-6 * max(1.0, model.length_m))
    dt = wrap_deg(m.tangent_deg - model.tangent_at(s))
    np.testing.assert_allclose(dt, 0.0, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    cx=fl(-500, 500),
    cy=fl(-500, 500),
    r=fl(0.5, 300),
    ccw=st.booleans(),
    b0=fl(0, 360),
    frac=st.lists(fl(0.0, 0.999), min_size=1, max_size=20),
    off=fl(-0.45, 0.45),
)
def test_circle_known_offsets(
    cx: float, cy: float, r: float, ccw: bool, b0: float, frac: list[float], off: float
) -> None:
    model = path_model(CirclePath((cx, cy), r, "ccw" if ccw else "cw", b0))
    s = np.array(frac) * model.length_m
    _check_offsets(model, s, np.full(s.size, off * r), tol=1e-9 * max(1.0, r))
    # outside is positive whatever the direction
    e, n = model.offset_points(s, np.full(s.size, off * r))
    err = model.match(e, n).error_m
    outside = np.hypot(e - cx, n - cy) > r
    assert np.all((err > 0) == outside)


@settings(max_examples=60, deadline=None)
@given(
    x1=fl(-1000, 1000),
    y1=fl(-1000, 1000),
    ang=fl(0, 360),
    length=fl(1, 2000),
    frac=st.lists(fl(0.0, 1.0), min_size=1, max_size=20),
    off=fl(-50, 50),
)
def test_line_known_offsets_left_positive(
    x1: float, y1: float, ang: float, length: float, frac: list[float], off: float
) -> None:
    a = math.radians(ang)
    p2 = (x1 + length * math.sin(a), y1 + length * math.cos(a))
    model = path_model(LinePath((x1, y1), p2))
    s = np.array(frac) * model.length_m
    _check_offsets(model, s, np.full(s.size, off), tol=1e-8)


def test_line_formula_matches_paper() -> None:
    # paper's formula (8) for P1 (0,0) -> P2 (10,0): a point north (left) is positive
    model = path_model(LinePath((0.0, 0.0), (10.0, 0.0)))
    m = model.match(np.array([3.0, 3.0]), np.array([2.0, -1.5]))
    np.testing.assert_allclose(m.error_m, [2.0, -1.5])
    np.testing.assert_allclose(m.tangent_deg, [90.0, 90.0])


def _polygon_points(
    model: PathModel, margin: float, rng: np.random.Generator, k: int
) -> np.ndarray:
    """Arc positions at least `margin` away from every vertex."""
    assert hasattr(model, "cum")
    cum = np.asarray(model.cum)
    out: list[float] = []
    for _ in range(100_000):
        if len(out) == k:
            break
        s = rng.uniform(0, model.length_m)
        if np.min(np.abs(cum - s)) > margin and (not model.closed or model.length_m - s > margin):
            out.append(s)
    assert out, "no arc position far enough from the vertices"
    return np.array(out)


@settings(max_examples=40, deadline=None)
@given(
    w=fl(8, 300),
    h=fl(8, 300),
    rot=fl(0, 360),
    reverse=st.booleans(),
    off=fl(-2.0, 2.0),
    seed=st.integers(0, 2**31),
)
def test_polygon_outside_positive_any_direction(
    w: float, h: float, rot: float, reverse: bool, off: float, seed: int
) -> None:
    a = math.radians(rot)
    ca, sa = math.cos(a), math.sin(a)
    pts = [
        (x * ca - y * sa + 7.0, x * sa + y * ca - 3.0) for x, y in ((0, 0), (w, 0), (w, h), (0, h))
    ]
    if reverse:
        pts = pts[::-1]
    model = path_model(PolygonPath(tuple(pts)))
    rng = np.random.default_rng(seed)
    s = _polygon_points(model, 2.5, rng, 10)
    _check_offsets(model, s, np.full(s.size, off), tol=1e-8)
    # outside positive regardless of vertex order: the centroid is inside
    cx = float(np.mean([p[0] for p in pts]))
    cy = float(np.mean([p[1] for p in pts]))
    assert model.match(np.array([cx]), np.array([cy])).error_m[0] < 0


def test_nonconvex_polygon_sign_and_distance() -> None:
    # an L shape: the notch point (3, 3) is outside, (1, 1) inside
    pts = ((0, 0), (4, 0), (4, 2), (2, 2), (2, 4), (0, 4))
    model = path_model(PolygonPath(pts))
    m = model.match(np.array([3.0, 1.0, 5.0]), np.array([3.0, 1.0, 1.0]))
    np.testing.assert_allclose(m.error_m, [1.0, -1.0, 1.0])


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    off=fl(-1.5, 1.5),
)
def test_open_polyline_left_positive(seed: int, off: float) -> None:
    rng = np.random.default_rng(seed)
    # a zig-zag with turns below 90 degrees, segments >= 10 m
    pts = [(0.0, 0.0)]
    heading = rng.uniform(0, 2 * math.pi)
    for _ in range(5):
        heading += rng.uniform(-1.2, 1.2)
        d = rng.uniform(10, 40)
        pts.append((pts[-1][0] + d * math.sin(heading), pts[-1][1] + d * math.cos(heading)))
    model = path_model(PolylinePath(tuple(pts)))
    s = _polygon_points(model, 4.0, rng, 10)
    _check_offsets(model, s, np.full(s.size, off), tol=1e-8)


@settings(max_examples=60, deadline=None)
@given(
    x0=fl(-200, 200),
    heading=fl(0, 360),
    a=fl(-5, 5),
    b=fl(4, 40),
    periods=fl(0.5, 6),
    frac=st.lists(fl(0.0, 1.0), min_size=1, max_size=20),
    off=fl(-1.0, 1.0),
)
def test_sine_perpendicular_known_offsets(
    x0: float, heading: float, a: float, b: float, periods: float, frac: list[float], off: float
) -> None:
    model = path_model(SinePath((x0, -x0), a, b, 2 * b * periods, heading))
    assert hasattr(model, "_safe_m")
    # offsets within 80% of the distance where the closest point is unique
    left = np.full(len(frac), off * 0.8 * float(model._safe_m) / 0.45)
    s = np.array(frac) * model.length_m
    _check_offsets(model, s, left, tol=1e-7)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31), heading=fl(0, 360))
# a point 87 m from the path, whose closest lobe the global grid's best point missed by 0.8 mm
@example(seed=582130, heading=0.44921875)
def test_sine_perpendicular_equals_brute_force(seed: int, heading: float) -> None:
    model = path_model(SinePath((3.0, 4.0), 2.0, 10.0, 60.0, heading))
    rng = np.random.default_rng(seed)
    e = rng.uniform(-30, 90, 100) + 3.0
    n = rng.uniform(-30, 90, 100) + 4.0
    m = model.match(e, n)
    # brute force: nearest of 6001 curve points, then a fine grid around it
    s = np.linspace(0.0, model.length_m, 6001)
    ce, cn = model.point_at(s)
    k = np.argmin(np.hypot(e[:, None] - ce[None, :], n[:, None] - cn[None, :]), axis=1)
    h = s[1] - s[0]
    fine = np.clip(s[k][:, None] + np.linspace(-2 * h, 2 * h, 2001)[None, :], 0, model.length_m)
    fe, fn = model.point_at(fine.ravel())
    d = np.min(
        np.hypot(e[:, None] - fe.reshape(fine.shape), n[:, None] - fn.reshape(fine.shape)), axis=1
    )
    np.testing.assert_allclose(np.abs(m.error_m), d, atol=1e-6)


def test_sine_vertical_mode_is_papers_formula() -> None:
    model = path_model(SinePath((10.0, 20.0), 2.0, 10.0, 60.0, 90.0, "vertical"))
    x = np.array([12.5, 30.0, 41.0])
    y = np.array([23.0, 19.0, 20.5])
    expected = y - 20.0 - 2.0 * np.sin((x - 10.0) * math.pi / 10.0)
    np.testing.assert_allclose(model.match(x, y).error_m, expected, atol=1e-12)


def test_tangents_follow_driving_direction() -> None:
    ccw = path_model(CirclePath((0.0, 0.0), 10.0, "ccw", 180.0))
    cw = path_model(CirclePath((0.0, 0.0), 10.0, "cw", 180.0))
    # at the south point a ccw circle heads east, a cw one west
    assert ccw.match(np.array([0.0]), np.array([-10.0])).tangent_deg[0] == pytest.approx(90.0)
    assert cw.match(np.array([0.0]), np.array([-10.0])).tangent_deg[0] == pytest.approx(270.0)
    sq = path_model(PolygonPath(((0, 0), (10, 0), (10, 10), (0, 10))))
    np.testing.assert_allclose(
        sq.match(np.array([5.0, 10.5, 5.0, -0.2]), np.array([0.3, 5.0, 9.0, 5.0])).tangent_deg,
        [90.0, 0.0, 270.0, 180.0],
    )
    sine = path_model(SinePath((0.0, 0.0), 2.0, 10.0, 40.0, 0.0))  # driven north
    t = sine.match(np.array([0.0]), np.array([5.0])).tangent_deg[0]  # at a crest: along heading
    assert abs(wrap_deg(np.array([t]))[0]) < 1e-6


def test_lengths() -> None:
    assert path_model(PolygonPath(((0, 0), (200, 0), (200, 200), (0, 200)))).length_m == 800.0
    assert path_model(CirclePath((0, 0), 0.98)).length_m == pytest.approx(2 * math.pi * 0.98)
    s = path_model(SinePath((0, 0), 2.0, 10.0, 60.0))
    # arc length of 2 sin(pi x / 10) over 60 m, by brute force
    x = np.linspace(0, 60, 600_001)
    y = 2 * np.sin(np.pi * x / 10)
    assert s.length_m == pytest.approx(float(np.sum(np.hypot(np.diff(x), np.diff(y)))), rel=1e-7)


@settings(max_examples=60, deadline=None)
@given(
    kinds=st.lists(st.sampled_from(["line", "circle", "polyline", "none"]), min_size=1,
                   max_size=8),
    counts=st.lists(st.integers(0, 6), min_size=8, max_size=8),
    seed=st.integers(0, 10_000),
)  # fmt: skip
def test_match_many_equals_each_models_match_bitwise(
    kinds: list[str], counts: list[int], seed: int
) -> None:
    """Matching many models' points at once (lines and circles vectorised per kind) gives,
    number for number, each model's own `match` of its points (None without a model)."""
    from evaluator.paths import match_many

    rng = np.random.default_rng(seed)
    models: list[PathModel | None] = []
    for k in kinds:
        a, b = rng.uniform(-300, 300, 2), rng.uniform(-300, 300, 2)
        if k == "line":
            models.append(path_model(LinePath(from_m=(a[0], a[1]), to_m=(b[0], b[1]))))
        elif k == "circle":
            spec = CirclePath(center_m=(a[0], a[1]), radius_m=float(rng.uniform(1, 50)),
                              direction=str(rng.choice(["ccw", "cw"])),
                              start_bearing_deg=float(rng.uniform(0, 360)))  # fmt: skip
            models.append(path_model(spec))
        elif k == "polyline":
            models.append(
                path_model(PolylinePath(vertices_m=((a[0], a[1]), (b[0], b[1]), (0.0, 0.0))))
            )
        else:
            models.append(None)
    cnt = counts[: len(models)]
    total = sum(cnt)
    east, north = rng.uniform(-400, 400, total), rng.uniform(-400, 400, total)
    got = match_many(models, east, north, cnt)
    pos = 0
    for m, k, g in zip(models, cnt, got, strict=True):
        e, n = east[pos : pos + k], north[pos : pos + k]
        pos += k
        if m is None:
            assert g is None
            continue
        want = m.match(e, n)
        assert g is not None
        for field in ("error_m", "tangent_deg", "s_m"):
            a_, b_ = getattr(g, field), getattr(want, field)
            assert a_.shape == (k,) and np.array_equal(a_, b_), (m.kind, field)


def test_line_match_is_papers_formula_8_verbatim() -> None:
    """The line's precomputed coefficients give exactly formula (8) as written."""
    m = path_model(LinePath(from_m=(3.5, -2.0), to_m=(-41.25, 17.125)))
    x = np.array([0.0, 10.0, -7.3, 123.456])
    y = np.array([0.0, -3.0, 8.8, -0.001])
    x1, y1, x2, y2 = 3.5, -2.0, -41.25, 17.125
    d = -((y2 - y1) * x + (x1 - x2) * y + (x2 * y1 - x1 * y2)) / math.hypot(y2 - y1, x1 - x2)
    assert np.array_equal(m.match(x, y).error_m, d)
