"""The bundled offline example (`navtest demo --offline`, `make demo` before the live system):
simulate one run per rover of the demo trial (circle, line, quadrilateral, sine, static point)
with realistic tracking error and receiver noise, evaluate them and write the report."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from evaluator.report import (
    assemble_report,
    build_report,
    public_report,
    summary_text,
    write_report,
)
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
            # the quadrilateral's robot rounds its corners (an offset held across a corner
            # would jump 1-2 m in one fix: speeds of twice the robot's)
            turn_s=3.0 if big else 0.0,
        )
        items.append((rover.id, _degrade(run.fixes, rng, 0.05), None))
    report = build_report(tr, items)
    if out_dir is not None:
        write_report(report, Path(out_dir))
    pub = public_report(report)
    pub["summary"] = summary_text(pub)
    return pub


#: the seed paper's two experiments: trial file with the simulator's parameters per rover
PAPER_SCENARIO = DEMO_TRIAL_PATH.parent / "paper.toml"

#: the paper's Tables 1 and 3 (shared/spec/METRICS.md): (row, unit, report key path, value)
_PAPER_RUN_ROWS: tuple[tuple[str, str, tuple[str, ...], float, float], ...] = (
    # (row, unit, key path, Table 1 value, Table 3 value)
    ("Maximum speed", "km/h", ("speed_kmh", "max"), 0.518, 9.754),
    ("Average speed", "km/h", ("speed_kmh", "avg"), 0.252, 8.337),
    ("Minimum speed", "km/h", ("speed_kmh", "min"), 0.045, 7.438),
    ("Maximum error", "m", ("error_m", "max"), 0.031, 3.939),
    ("Mean error", "m", ("error_m", "mean_abs"), 0.010, 1.917),
    ("Ex", "m", ("error_m", "ex"), -0.002, 1.177),
    ("En", "m", ("error_m", "en"), 0.012, 1.944),
    ("He (sqrt|S^2 - En^2|)", "m", ("error_m", "he_abs"), 0.004, 0.675),
    ("Total time T", "s", ("duration_s",), 91.0, 348.0),
    ("Path length P_L", "m", ("length_m",), 6.36, 805.883),
    ("Curvature energy B_E", "1/m^2", ("curvature_energy",), 46.921, 0.002),
)
#: Tables 2 and 4: probability per bin (the 9 bins of 0.02 m and of 1 m; tails 0)
_PAPER_DIST: dict[str, tuple[float, list[float]]] = {
    "selfcheck": (0.02, [0.0, 0.0, 0.0, 0.26087, 0.597826, 0.130435, 0.01087, 0.0, 0.0]),
    "field": (
        1.0,
        [0.0, 0.017192, 0.080229, 0.126074, 0.111748, 0.131805, 0.237822, 0.223496, 0.071633],
    ),
}
_TABLES = {"selfcheck": ("Table 1", "Table 2"), "field": ("Table 3", "Table 4")}


def load_scenario(path: Path | str) -> tuple[Trial, dict[str, dict[str, Any]]]:
    """A scenario file: an ordinary trial plus [scenario.ROVER] tables of simulator
    parameters (see navtest/data/paper.toml). Returns the trial and the parameters by rover."""
    import tomllib

    from navtest.errors import ConfigError
    from navtest.trial import parse_trial

    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{p}: cannot read the scenario file: {e}") from e
    sc = data.pop("scenario", {})
    trial = parse_trial(data, source=str(p))
    if not isinstance(sc, dict) or not all(isinstance(v, dict) for v in sc.values()):
        raise ConfigError(f"{p}: [scenario.ROVER] must be tables of simulator parameters")
    for rid in sc:
        if trial.rover(rid) is None:
            raise ConfigError(f"{p}: scenario.{rid}: no rover {rid!r} in the trial")
    return trial, sc


_SIM_KEYS = {
    "rate_hz", "speed_mps", "speed_wave_mps", "speed_wave_s", "loops", "error_bias_m",
    "tracking_error_m", "wander_scale_m", "noise_m", "sog_noise_mps", "stand_before_s",
    "stand_after_s", "quality", "noise_corr_s", "bin_width_m", "turn_s",
}  # fmt: skip


def simulate_scenario_log(trial: Trial, rover_id: str, params: dict[str, Any], seed: int) -> bytes:
    """The NMEA log (bytes) of one rover of a scenario, simulated with its parameters."""
    from evaluator.paths import path_model
    from evaluator.synthetic import nmea_log
    from navtest.errors import ConfigError

    bad = set(params) - _SIM_KEYS
    if bad:
        raise ConfigError(f"scenario.{rover_id}: unknown parameters {sorted(bad)}")
    rover = trial.rover(rover_id)
    assert rover is not None and rover.path is not None
    model = path_model(rover.path)
    run = simulate_path_run(
        trial,
        rover,
        speed_mps=float(params.get("speed_mps", 1.0)),
        rate_hz=float(params.get("rate_hz", 1.0)),
        loops=float(params.get("loops", 1)),
        # the report's signed error is left_sign x (offset to the left)
        bias_m=float(params.get("error_bias_m", 0.0)) * model.left_sign,
        tracking_error_m=float(params.get("tracking_error_m", 0.0)),
        noise_m=float(params.get("noise_m", 0.0)),
        quality=int(params.get("quality", 4)),
        seed=seed,
        speed_wave_mps=float(params.get("speed_wave_mps", 0.0)),
        speed_wave_s=float(params.get("speed_wave_s", 20.0)),
        stand_before_s=float(params.get("stand_before_s", 0.0)),
        stand_after_s=float(params.get("stand_after_s", 0.0)),
        wander_scale_m=float(params.get("wander_scale_m", 15.0)),
        sog_noise_mps=float(params.get("sog_noise_mps", 0.0)),
        noise_corr_s=float(params.get("noise_corr_s", 0.0)),
        turn_s=float(params.get("turn_s", 0.0)),
    )
    return nmea_log(run.fixes)


def _dig(d: Any, keys: tuple[str, ...]) -> Any:
    for k in keys:
        d = d.get(k) if isinstance(d, dict) else None
    return d


def paper_comparison(report: dict[str, Any]) -> list[dict[str, Any]]:
    """Rows {table, row, unit, paper, navtest} of Tables 1-4 for a paper-scenario report."""
    rows: list[dict[str, Any]] = []
    for rid, col in (("selfcheck", 3), ("field", 4)):
        item = next((r for r in report["runs"] if r["rover"] == rid), None)
        t_run, t_dist = _TABLES[rid]
        for row, unit, keys, p1, p3 in _PAPER_RUN_ROWS:
            paper = p1 if col == 3 else p3
            rows.append({"table": t_run, "row": row, "unit": unit, "paper": paper,
                         "navtest": None if item is None else _dig(item, keys)})  # fmt: skip
        w, probs = _PAPER_DIST[rid]
        dist = None if item is None else item.get("distribution")
        got = None if dist is None else dist.get("probability")
        for i, p in enumerate(probs):
            lo, hi = (i - 4.5) * w, (i - 3.5) * w
            rows.append({
                "table": t_dist, "row": f"{lo:g} .. {hi:g}", "unit": "probability", "paper": p,
                "navtest": None if got is None else got[i + 1],
            })  # fmt: skip
    return rows


def comparison_text(rows: list[dict[str, Any]]) -> str:
    """The comparison as a plain-text table: table, row, unit, paper, navtest."""
    out = [f"{'table':8} {'row':24} {'unit':12} {'paper':>10} {'navtest':>10}"]
    for r in rows:
        nv = r["navtest"]
        ns = "n/a" if nv is None else f"{nv:.3f}" if abs(nv) >= 0.01 or nv == 0 else f"{nv:.4f}"
        p = r["paper"]
        ps = f"{p:.3f}" if abs(p) >= 0.01 or p == 0 else f"{p:.4f}"
        if r["unit"] == "probability":
            ns = "n/a" if nv is None else f"{nv:.6f}"
            ps = f"{p:.6f}"
        out.append(f"{r['table']:8} {r['row']:24} {r['unit']:12} {ps:>10} {ns:>10}")
    return "\n".join(out)


def paper_example(
    out_dir: Path | str | None = None, scenario: Path | str = PAPER_SCENARIO, seed: int = 0
) -> dict[str, Any]:
    """Simulate the paper's two experiments (scenario file), write each rover's NMEA log,
    read it back as `navtest evaluate` does, evaluate with the automatic run rule and compare
    with Tables 1-4. Returns the public report with "paper_comparison" rows and a summary;
    with `out_dir`, the logs, report.json, report.md and figures go there."""
    import tempfile

    from evaluator.offline import read_input

    trial, params = load_scenario(scenario)
    items: list[tuple[str, FixArray, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        where = Path(out_dir) if out_dir is not None else Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        for k, rover in enumerate(trial.rovers):
            if rover.id not in params:
                continue
            log = where / f"{rover.id}.nmea"
            log.write_bytes(simulate_scenario_log(trial, rover.id, params[rover.id], seed + k))
            fixes, inp = read_input(log, trial)
            items.append((rover.id, fixes, inp))
        # each experiment with its table's bin width (Tables 2 and 4: 0.02 m and 1 m)
        parts = [
            build_report(trial, [it], split="auto", bin_width_m=params[it[0]].get("bin_width_m"))
            for it in items
        ]
        report = assemble_report(
            trial,
            [r for p in parts for r in p["runs"]],
            [r for p in parts for r in p["static"]],
            [r for p in parts for r in p["input"]],
            [r for p in parts for r in p["notes"]],
        )
        report["split"] = "auto"
        if out_dir is not None:
            write_report(report, Path(out_dir))
    pub = public_report(report)
    rows = paper_comparison(pub)
    pub["paper_comparison"] = rows
    pub["summary"] = summary_text(pub) + "\n\n" + comparison_text(rows)
    return pub


if __name__ == "__main__":  # pragma: no cover - manual use
    import sys

    print(offline_example(sys.argv[1] if len(sys.argv) > 1 else None)["summary"])
