"""Trial reports: `build_report` (fixes in, report dict out) and `write_report` (report.json,
report.md in the paper's table form, PNG figures). The Markdown and text rendering live in
`evaluator.report_markdown`, the figures in `evaluator.report_figures`; their public
functions are importable from here too.

The report dict follows the "navtest.report/1" schema of the metric-engine issue (see
docs/metrics.md). Keys starting with "_" are private to this process (per-run series kept for
the figures) and are never written to JSON: `public_report` strips them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from evaluator.metrics import DEFAULT_RESAMPLE_M, SCHEMA, evaluate_run
from evaluator.outliers import OutlierFilter
from evaluator.paths import bearing_deg, path_model, wrap_deg
from evaluator.report_figures import break_gaps, figure_run, figure_static, prepare_figures
from evaluator.report_markdown import render_markdown, summary_text
from evaluator.runs import segment_runs, split_by_windows
from navtest.fixes import FixArray
from navtest.quality import RANK_BY_NAME, rank_of
from navtest.trial import RoverSpec, Trial

__all__ = [
    "MAX_PLOT_POINTS",
    "InputReport",
    "Split",
    "assemble_report",
    "break_gaps",
    "build_report",
    "json_safe",
    "prepare_figures",
    "public_report",
    "render_markdown",
    "summary_text",
    "write_json",
    "write_report",
]


class InputReport(Protocol):
    """What the report needs of navtest.logio's InputReport: its source and its JSON form."""

    source: str

    def to_json(self) -> dict[str, Any]: ...


F64 = npt.NDArray[np.float64]
#: figures plot at most this many points per run (evenly decimated)
MAX_PLOT_POINTS = 20_000

Split = str | Sequence[tuple[int, int]]


def json_safe(x: Any) -> Any:
    """A copy of `x` with numpy scalars/arrays as Python values, NaN/inf as None, and
    private ("_"-prefixed) keys dropped."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return [json_safe(v) for v in x.tolist()]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return x


def public_report(report: dict[str, Any]) -> dict[str, Any]:
    """The report as it goes on disk and on the wire: JSON types only, no private keys."""
    out = json_safe(report)
    assert isinstance(out, dict)
    return out


def _series(fixes: FixArray, rover: RoverSpec, trial: Trial, min_quality: str) -> dict[str, Any]:
    """Decimated per-fix series of the used fixes, for the figures (not part of the JSON)."""
    used = (
        (rank_of(fixes.quality) >= RANK_BY_NAME[min_quality])
        & np.isfinite(fixes.lat_deg)
        & np.isfinite(fixes.lon_deg)
    )
    valid = np.isfinite(fixes.lat_deg) & np.isfinite(fixes.lon_deg)
    # outliers (evaluator.outliers) are left out of the figures as of every metric
    has_pos = valid & (rank_of(fixes.quality) >= 1)
    fine = OutlierFilter().update(fixes.t_ns, fixes.lat_deg, fixes.lon_deg, has_pos) == 0
    valid &= fine
    used &= fine
    frame = trial.frame()
    out: dict[str, Any] = {}
    vi = np.flatnonzero(valid & ~used)
    if vi.size:
        vi = vi[:: max(1, vi.size // MAX_PLOT_POINTS)]
        e, n, _u = frame.to_enu(fixes.lat_deg[vi], fixes.lon_deg[vi], fixes.h_m[vi])
        out["rejected_east_m"], out["rejected_north_m"] = e, n
    ui = np.flatnonzero(used)
    if ui.size == 0:
        return out
    e, n, _u = frame.to_enu(fixes.lat_deg[ui], fixes.lon_deg[ui], fixes.h_m[ui])
    t = fixes.t_ns[ui]
    de, dn = np.diff(e, prepend=e[0]), np.diff(n, prepend=n[0])
    dt = np.diff(t, prepend=t[0]).astype(np.float64) * 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        vpos = np.where(dt > 0, np.hypot(de, dn) / dt, np.nan)
    sog = fixes.speed_mps[ui]
    speed = sog if np.all(np.isfinite(sog)) else vpos
    cog = fixes.course_deg[ui]
    course = np.where(np.isfinite(cog), cog, bearing_deg(de, dn))
    step = max(1, ui.size // MAX_PLOT_POINTS)
    sl = slice(None, None, step)
    out.update(t_s=(t[sl] - t[0]) * 1e-9, east_m=e[sl], north_m=n[sl], speed_mps=speed[sl])
    if rover.path is not None:
        mt = path_model(rover.path).match(e, n)
        out["error_m"] = mt.error_m[sl]
        out["heading_error_deg"] = wrap_deg(course - mt.tangent_deg)[sl]
    return out


def assemble_report(
    trial: Trial,
    runs: Sequence[dict[str, Any]],
    static: Sequence[dict[str, Any]],
    inputs: Sequence[dict[str, Any]] = (),
    notes: Sequence[str] = (),
) -> dict[str, Any]:
    """A report dict from already evaluated items (e.g. the live evaluator's final runs)."""
    from navtest import __version__

    return {
        "schema": SCHEMA,
        "trial": trial.name,
        "generator": f"navtest {__version__}",
        "min_quality": trial.min_quality,
        "runs": list(runs),
        "static": list(static),
        "input": list(inputs),
        "notes": list(notes),
    }


def build_report(
    trial: Trial,
    items: Sequence[tuple[str, FixArray, InputReport | None]],
    *,
    split: Split = "whole",
    min_quality: str | None = None,
    bin_width_m: float | None = None,
    resample_m: float = DEFAULT_RESAMPLE_M,
    first_run: dict[str, int] | None = None,
    series: bool = True,
) -> dict[str, Any]:
    """Evaluate every (rover id, fixes, input report) item and assemble the trial report.

    Each item is one run of its rover unless `split` says "auto" (the automatic rule of
    evaluator.runs) or gives (t_start_ns, t_end_ns) windows. Runs of a rover are numbered from
    `first_run[rover]` (default 1) in order. A rover the trial does not list is evaluated as a
    bare track (speeds, length, curvature; no errors) with a note. `series=False` skips the
    per-run series kept for figures.
    """
    mq = min_quality or trial.min_quality
    next_run: dict[str, int] = dict(first_run or {})
    runs: list[dict[str, Any]] = []
    static: list[dict[str, Any]] = []
    inputs: list[dict[str, Any]] = []
    notes: list[str] = []
    for rover_id, fixes0, inp in items:
        rover = trial.rover(rover_id)
        if rover is None:
            notes.append(f"rover {rover_id!r} is not in trial {trial.name!r}: track metrics only")
            rover = RoverSpec(rover_id)
        fixes = fixes0
        if len(fixes) > 1 and np.any(np.diff(fixes.t_ns) < 0):
            fixes = fixes.sorted_by_time()
            notes.append(f"rover {rover_id!r}: fixes were not in time order; sorted by GNSS time")
        if inp is not None:
            inputs.append({"rover": rover_id, **inp.to_json()})
        if isinstance(split, str):
            slices = segment_runs(fixes, rover, trial, mode=split)
            if split == "auto" and not slices and len(fixes):
                why = "static test" if rover.static is not None else "no complete run"
                notes.append(
                    f"rover {rover_id!r}: automatic split found {why}; evaluated as one run"
                )
                slices = [slice(0, len(fixes))]
        else:
            slices = split_by_windows(fixes, list(split))
        if len(fixes) == 0:
            # still report the rover: zero fixes, null figures, and the input's error counts
            notes.append(f"rover {rover_id!r}: no fixes in its input")
            slices = [slice(0, 0)]
        for sl in slices:
            part = fixes.take(sl)
            n_run = next_run.get(rover_id, 1)
            next_run[rover_id] = n_run + 1
            item = evaluate_run(
                part,
                rover,
                trial,
                run=n_run,
                resample_m=resample_m,
                bin_width_m=bin_width_m,
                min_quality=mq,
            )
            if inp is not None:
                item["source"] = inp.source
            if series:
                item["_series"] = _series(part, rover, trial, mq)
            (static if rover.static is not None else runs).append(item)
    report = assemble_report(trial, runs, static, inputs, notes)
    report["min_quality"] = mq
    return report


def write_report(report: dict[str, Any], out_dir: Path, *, figures: bool = True) -> list[Path]:
    """Write report.json, report.md and (unless `figures` is False) one PNG figure per
    run/static test into `out_dir` (created if missing); returns the paths written. Works on
    reports without per-run series too (figures then show the planned path and the
    distribution only)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for item in report.get("runs", []) if figures else []:
        name = f"{_safe(item['rover'])}-run{item['run']}.png"
        figure_run(item, out_dir / name)
        item["figure"] = name
        written.append(out_dir / name)
    for item in report.get("static", []) if figures else []:
        name = f"{_safe(item['rover'])}-static{item.get('run', 1)}.png"
        figure_static(item, out_dir / name)
        item["figure"] = name
        written.append(out_dir / name)
    j = out_dir / "report.json"
    j.write_text(json.dumps(public_report(report), indent=2, allow_nan=False) + "\n")
    m = out_dir / "report.md"
    m.write_text(render_markdown(report))
    return [j, m, *written]


def _safe(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in s)


def write_json(report: dict[str, Any], path: Path) -> Path:
    """Write the public report as JSON (no NaN/Infinity: null) to `path`."""
    p = Path(path)
    if p.parent and not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(public_report(report), indent=2, allow_nan=False) + "\n")
    return p
