"""`navtest ape`: evo's nearest-timestamp association, Umeyama alignment, statistics, lat/lon."""

from __future__ import annotations

import json
import math
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evaluator.ape import ape_translation, associate, error_stats, umeyama
from navtest.frame import LocalFrame, Origin
from navtest.logio.tum import write_tum
from navtest_cli.main import main

EVO_APE = Path("/tmp/evo-venv/bin/evo_ape")


def _evo_matching(
    stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float
) -> tuple[list[int], list[int]]:
    """A literal transcription of evo.core.sync.matching_time_indices (sorted case)."""
    m1: list[int] = []
    m2: list[int] = []
    for i1, s1 in enumerate(stamps_1):
        if s1 < stamps_2[0] - max_diff or s1 > stamps_2[-1] + max_diff:
            continue
        i2 = int(np.searchsorted(stamps_2, s1, side="right"))
        if i2 >= len(stamps_2):
            i2 = len(stamps_2) - 1
        ub = stamps_2[i2] - s1
        lb = s1 - stamps_2[i2 - 1] if i2 > 0 else float("inf")
        if ub <= max_diff and ub < lb:
            best = i2
        elif lb <= max_diff and lb <= ub:
            best = i2 - 1
        else:
            continue
        m1.append(i1)
        m2.append(best)
    return m1, m2


def _evo_associate(
    ref_t: np.ndarray, est_t: np.ndarray, max_diff: float, offset: float
) -> tuple[list[int], list[int]]:
    second_longer = est_t.size > ref_t.size
    if second_longer:
        a, b = _evo_matching(ref_t, est_t + offset, max_diff)
        return a, b
    a, b = _evo_matching(est_t, ref_t - offset, max_diff)
    return b, a


@settings(max_examples=80, deadline=None)
@given(
    n_ref=st.integers(1, 60),
    n_est=st.integers(1, 60),
    step=st.sampled_from([0.005, 0.01, 0.02, 0.1]),
    jitter=st.floats(0.0, 0.03),
    offset=st.sampled_from([0.0, 0.015, -0.2]),
    seed=st.integers(0, 2**31),
)
def test_association_equals_evo(
    n_ref: int, n_est: int, step: float, jitter: float, offset: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    ref_t = (100.0 + np.arange(n_ref) * step).astype(np.float64)
    est_t = np.sort(
        100.0 + rng.uniform(-0.05, n_est * step, n_est) + rng.uniform(-jitter, jitter, n_est)
    )
    if seed % 5 == 0:
        est_t = ref_t[: min(n_ref, n_est)].copy()  # exact ties
    est_t = est_t.astype(np.float64)
    i_ref, i_est = associate(ref_t, est_t, 0.01, offset)
    e_ref, e_est = _evo_associate(ref_t, est_t, 0.01, offset)
    assert i_ref.tolist() == e_ref
    assert i_est.tolist() == e_est


def test_umeyama_recovers_known_transform() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(0, 10, (500, 3))
    a = 0.7
    r = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    y = 1.5 * x @ r.T + np.array([3.0, -2.0, 0.5])
    r2, t2, c2 = umeyama(x, y, with_scale=True)
    np.testing.assert_allclose(r2, r, atol=1e-9)
    np.testing.assert_allclose(t2, [3.0, -2.0, 0.5], atol=1e-9)
    assert c2 == pytest.approx(1.5)
    t = np.arange(500.0)
    res = ape_translation(t, y, t, x, align=True, correct_scale=True)
    assert res["stats"]["max"] < 1e-8


def test_stats_are_evos_definitions() -> None:
    e = np.array([0.1, 0.2, 0.4, 0.3])
    s = error_stats(e)
    assert s["rmse"] == pytest.approx(math.sqrt(np.mean(e**2)))
    assert s["std"] == pytest.approx(float(np.std(e)))  # population std
    assert s["median"] == pytest.approx(0.25)
    assert s["sse"] == pytest.approx(float(np.sum(e**2)))


def test_latlon_tum_and_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frame = LocalFrame(Origin(41.76, 123.42, 40.0))
    t = 1000.0 + np.arange(200) * 0.1
    e = np.linspace(0, 100, 200)
    n = 5 * np.sin(e / 10)
    lat, lon, h = frame.to_geodetic(e, n, np.zeros(200))
    # the estimate is 0.3 m east of the reference everywhere
    lat2, lon2, h2 = frame.to_geodetic(e + 0.3, n, np.zeros(200))
    ref = tmp_path / "ref.tum"
    est = tmp_path / "est.tum"
    write_tum(ref, t, np.column_stack([lat, lon, h]))
    write_tum(est, t + 0.004, np.column_stack([lat2, lon2, h2]))
    out = tmp_path / "ape.json"
    rc = main(["ape", str(ref), str(est), "--latlon", "--json", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0 and "rmse" in printed
    stats = json.loads(out.read_text())["stats"]
    assert set(stats) >= {"rmse", "mean", "median", "std", "min", "max"}
    assert stats["mean"] == pytest.approx(0.3, abs=1e-4)
    assert stats["std"] < 1e-4


@pytest.mark.skipif(
    not EVO_APE.exists(), reason=f"evo not installed at {EVO_APE} (throw-away venv)"
)
def test_same_numbers_as_evo_ape(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(5)
    t = 50.0 + np.arange(3000) * 0.01
    ref = np.column_stack([np.sin(t), np.cos(t / 2), 0.1 * t])
    te = t[rng.random(3000) > 0.2]
    te = te + rng.uniform(-0.012, 0.012, te.size)
    est = np.column_stack([np.interp(te, t, ref[:, i]) for i in range(3)]) + rng.normal(
        0, 0.02, (te.size, 3)
    )
    rp, ep = tmp_path / "r.tum", tmp_path / "e.tum"
    write_tum(rp, t, ref)
    write_tum(ep, te, est)
    for extra in ([], ["-a"]):
        out = tmp_path / "o.json"
        assert main(["ape", str(rp), str(ep), "--json", str(out), *extra]) == 0
        capsys.readouterr()
        ours = json.loads(out.read_text())["stats"]
        p = subprocess.run(
            [str(EVO_APE), "tum", str(rp), str(ep), *extra],
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
        )
        for k in ("rmse", "mean", "median", "std", "min", "max"):
            m = re.search(rf"^\s*{k}\s+([-0-9.e]+)\s*$", p.stdout, re.M)
            assert m, p.stdout
            assert ours[k] == pytest.approx(float(m.group(1)), abs=2e-6)
