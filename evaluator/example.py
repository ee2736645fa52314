"""The bundled offline example (`navtest demo --offline`, `make demo` before the live system):
simulate one run per rover of the demo trial (circle, line, quadrilateral, sine, static point)
with realistic tracking error and receiver noise, evaluate them and write the report."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from evaluator.report import build_report, public_report, summary_text, write_report
from evaluator.synthetic import simulate_path_run, simulate_static
from navtest.fixes import FixArray
from navtest.trial import DEMO_TRIAL_PATH, Trial, load_trial

DEMO_TRIAL = DEMO_TRIAL_PATH


def _degrade(fixes: FixArray, rng: np.random.Generator, share: float) -> FixArray:
    """Mark a contiguous stretch (`share` of the run) as RTK float with 0.2 m extra noise, as a
    correction outage would: the report then shows fixes left out by the quality filter."""
    n = len(fixes)
    k = int(n * share)
    if k == 0:
        return fixes
    a = int(rng.integers(0, n - k))
    q = fixes.quality.copy()
    q[a : a + k] = 5
    lat = fixes.lat_deg.copy()
    lon = fixes.lon_deg.copy()
    lat[a : a + k] += rng.normal(0.0, 0.2 / 111_320.0, k)
    lon[a : a + k] += rng.normal(0.0, 0.2 / 83_000.0, k)
    return FixArray(**{**fixes.columns(), "quality": q, "lat_deg": lat, "lon_deg": lon})


def offline_example(
    out_dir: Path | str | None = None, trial: Trial | None = None, seed: int = 0
) -> dict[str, Any]:
    """Simulate, evaluate and (when `out_dir` is given) write report.json, report.md and
    figures there. Returns the public report dict (JSON types only)."""
    tr = trial or load_trial(DEMO_TRIAL)
    rng = np.random.default_rng(seed)
    items: list[tuple[str, FixArray, None]] = []
    for k, rover in enumerate(tr.rovers):
        if rover.static is not None:
            run, _truth = simulate_static(
                tr,
                rover,
                visits=rover.sim.visits,
                dwell_s=rover.sim.dwell_s,
                speed_mps=rover.sim.speed_mps,
                rate_hz=rover.sim.rate_hz,
                arrival_error_m=max(rover.sim.tracking_error_m, 0.01),
                noise_m=0.01,
                seed=seed + k,
            )
            items.append((rover.id, run.fixes, None))
            continue
        if rover.path is None:
            continue
        # the quadrilateral is the paper's field robot: metres of error, running outside
        big = rover.path.kind == "polygon"
        run = simulate_path_run(
            tr,
            rover,
            speed_mps=rover.sim.speed_mps,
            rate_hz=rover.sim.rate_hz,
            loops=rover.sim.loops,
            bias_m=-0.6 if big else 0.0,
            tracking_error_m=rover.sim.tracking_error_m * (3.0 if big else 1.0),
            noise_m=0.015,
            seed=seed + k,
        )
        items.append((rover.id, _degrade(run.fixes, rng, 0.05), None))
    report = build_report(tr, items)
    if out_dir is not None:
        write_report(report, Path(out_dir))
    pub = public_report(report)
    pub["summary"] = summary_text(pub)
    return pub


if __name__ == "__main__":  # pragma: no cover - manual use
    import sys

    print(offline_example(sys.argv[1] if len(sys.argv) > 1 else None)["summary"])
