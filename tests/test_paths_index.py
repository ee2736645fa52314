"""The indexed polyline matcher (segment grids, horizontal bands) equals the brute-force
one bit for bit: random polylines and polygons, points near, on and far from them."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from evaluator.paths import PolylineModel


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    n_vertices=st.integers(33, 300),
    closed=st.booleans(),
    step_m=st.sampled_from([0.02, 1.0, 50.0]),
    spread_m=st.sampled_from([0.0, 0.01, 1.0, 1000.0]),
    grid_snap=st.booleans(),
)
def test_indexed_match_equals_brute_force(
    seed: int, n_vertices: int, closed: bool, step_m: float, spread_m: float, grid_snap: bool
) -> None:
    rng = np.random.default_rng(seed)
    v = np.cumsum(rng.normal(size=(n_vertices, 2)) * step_m, axis=0)
    if grid_snap:
        # vertices and points on a lattice: exact ties between segments, points on vertices
        v = np.round(v / step_m) * step_m
    keep = np.ones(len(v), dtype=bool)
    keep[1:] = np.any(v[1:] != v[:-1], axis=1)
    v = v[keep]
    if len(v) < 34:
        return
    model = PolylineModel(tuple(map(tuple, v)), closed, "polygon" if closed else "polyline")
    n = 3000
    near = v[rng.integers(0, len(v), n)] + rng.normal(size=(n, 2)) * spread_m
    if grid_snap:
        near = np.round(near / step_m * 2) * step_m / 2
    x, y = near[:, 0], near[:, 1]
    fast = model._match_indexed(x, y)
    ref = model.match_brute(x, y)
    np.testing.assert_array_equal(fast.error_m, ref.error_m)
    np.testing.assert_array_equal(fast.tangent_deg, ref.tangent_deg)
    np.testing.assert_array_equal(fast.s_m, ref.s_m)


def test_long_polyline_dispatches_to_the_index_with_the_same_result() -> None:
    s = np.linspace(0.0, 500.0, 2000)
    v = np.c_[s, 10.0 * np.sin(s / 20.0)]
    model = PolylineModel(tuple(map(tuple, v)), False, "polyline")
    rng = np.random.default_rng(7)
    u = rng.uniform(0, 500, 5000)
    x, y = u, 10.0 * np.sin(u / 20.0) + rng.normal(size=u.size) * 0.1
    got = model.match(x, y)
    assert model._grid_cache is not None  # went through the index
    ref = model.match_brute(x, y)
    np.testing.assert_array_equal(got.error_m, ref.error_m)
    np.testing.assert_array_equal(got.s_m, ref.s_m)
