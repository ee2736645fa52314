"""Trial reports: `build_report` (fixes in, report dict out) and `write_report` (report.json,
report.md in the paper's table form, PNG figures).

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
from evaluator.runs import segment_runs, split_by_windows
from navtest.fixes import FixArray
from navtest.quality import RANK_BY_NAME, rank_of
from navtest.trial import RoverSpec, Trial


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


# ------------------------------------------------------------------------------ Markdown


def _num(x: Any, digits: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    v = float(x)
    if not math.isfinite(v):
        return "n/a"
    if v != 0 and abs(v) < 10 ** (-digits):
        return f"{v:.{digits}g}" if abs(v) >= 1e-3 else f"{v:.2e}"
    return f"{v:.{digits}f}"


def run_table(item: dict[str, Any]) -> str:
    """The paper's Table 1/3 for one run: speed, efficiency and accuracy rows with units."""
    sk, er, hd = item["speed_kmh"], item["error_m"], item["heading_error_deg"]
    rows = [
        ("Maximum speed", "km/h", _num(sk["max"])),
        ("Average speed (length / time)", "km/h", _num(sk["avg"])),
        ("Minimum speed", "km/h", _num(sk["min"])),
        ("Maximum position error max \\|e\\|", "m", _num(er["max"])),
        ("Mean position error mean \\|e\\|", "m", _num(er["mean_abs"])),
        ("Ex (expectation of e)", "m", _num(er["ex"])),
        ("En (entropy of e)", "m", _num(er["en"])),
        (
            "He = sqrt(S² - En²) (hyper-entropy of e)",
            "m",
            _num(er["he"]) + (" (clamped to 0: S² < En²)" if er["he_clamped"] else ""),
        ),
        (
            "He_abs = sqrt(\\|S² - En²\\|) (the paper's Table 3 convention)",
            "m",
            _num(er.get("he_abs")),
        ),
        ("RMS of e", "m", _num(er.get("rms"))),
        (
            "50th / 95th percentile of \\|e\\|",
            "m",
            f"{_num(er.get('p50_abs'))} / {_num(er.get('p95_abs'))}",
        ),
        ("Maximum heading deviation", "deg", _num(hd["max_abs"], 2)),
        ("Mean heading deviation", "deg", _num(hd["mean_abs"], 2)),
        (
            "Heading Ex / En / He / He_abs (about the circular mean)",
            "deg",
            " / ".join(_num(hd.get(k), 2) for k in ("ex", "en", "he", "he_abs")),
        ),
        ("Total time T", "s", _num(item["duration_s"], 1)),
        ("Path length P_L", "m", _num(item["length_m"])),
        ("of which bridged (below min_quality)", "m", _num(item.get("length_bridged_m"))),
        (
            f"Curvature energy B_E ({item.get('curvature_points', 'n/a')} points)",
            "1/m²",
            _num(item["curvature_energy"]),
        ),
        (
            f"B_E resampled every {item.get('curvature_resample_m', DEFAULT_RESAMPLE_M)} m",
            "1/m²",
            _num(item["curvature_energy_resampled"]),
        ),
    ]
    lines = ["| Metric | Unit | Value |", "| --- | --- | ---: |"]
    lines += [f"| {a} | {u} | {v} |" for a, u, v in rows]
    return "\n".join(lines)


def availability_table(item: dict[str, Any]) -> str:
    """RTK availability over the run and the error by solution type (a short table each)."""
    av = item.get("availability") or {}
    share = av.get("fixed_share")
    refix = av.get("refix_s") or []
    lines = ["| Availability | Unit | Value |", "| --- | --- | ---: |"]
    lines.append(
        f"| Time at RTK fixed | % of T | {_num(None if share is None else 100 * share, 1)} |"
    )
    lines.append(f"| Time to first fixed | s | {_num(av.get('time_to_first_fixed_s'), 1)} |")
    lines.append(
        f"| Re-fix times ({len(refix)} losses of fixed) | s | "
        f"{', '.join(_num(x, 1) for x in refix) or 'none'} |"
    )
    byq = item.get("by_quality_error_m") or {}
    if byq:
        lines += ["", "| Error by fix quality (m) | n | mean \\|e\\| | RMS | p95 \\|e\\| | max \\|e\\| |",
                  "| --- | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
        for q, st in byq.items():
            lines.append(
                f"| {q} | {st['n']} | {_num(st['mean_abs'])} | {_num(st['rms'])} | "
                f"{_num(st['p95_abs'])} | {_num(st['max'])} |"
            )
    return "\n".join(lines)


def distribution_table(dist: dict[str, Any]) -> str:
    """The paper's Table 2/4: probability of the signed error per bin, tails included."""
    edges = dist["edges_m"]
    w = dist["bin_width_m"]
    labels = [f"< {edges[0]:g}"]
    labels += [f"{edges[i]:g} .. {edges[i + 1]:g}" for i in range(len(edges) - 1)]
    labels += [f">= {edges[-1]:g}"]
    lines = [f"| Error interval (m), bins of {w:g} m | Probability |", "| --- | ---: |"]
    for lab, p in zip(labels, dist["probability"], strict=True):
        lines.append(f"| {lab} | {'n/a' if p is None else f'{p:.6f}'} |")
    return "\n".join(lines)


def static_table(item: dict[str, Any]) -> str:
    """The static single-point test: max, Ex, En, He of the X, Y and total errors (m)."""
    lines = [
        "| Error (m) | Max | Ex | En | He | He_abs |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for key, lab in (
        ("x_error_m", "X (east)"),
        ("y_error_m", "Y (north)"),
        ("total_error_m", "Total"),
    ):
        s = item[key]
        he = _num(s["he"], 4) + (" (clamped)" if s.get("he_clamped") else "")
        lines.append(
            f"| {lab} | {_num(s['max'], 4)} | {_num(s['ex'], 4)} | {_num(s['en'], 4)} | {he} | "
            f"{_num(s.get('he_abs'), 4)} |"
        )
    r = item.get("radial_m")
    if r:
        lines += [
            "",
            "| Radial error of the arrivals (m) | n | CEP50 | R95 | DRMS | 2DRMS |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
            f"| Total | {r['n']} | {_num(r['cep50'], 4)} | {_num(r['r95'], 4)} | "
            f"{_num(r['drms'], 4)} | {_num(r['drms2'], 4)} |",
        ]
    return "\n".join(lines)


def _fix_line(fx: dict[str, Any]) -> str:
    bq = fx["by_quality"]
    parts = ", ".join(f"{k} {v}" for k, v in bq.items())
    out = (
        f"Fixes: {fx['total']} total, {fx['used']} used (at or above {fx.get('min_quality', '?')}); "
        f"by quality: {parts}."
    )
    outl = {k: v for k, v in (fx.get("outliers") or {}).items() if v}
    if outl:
        out += " Outliers left out: " + ", ".join(f"{k} {v}" for k, v in outl.items()) + "."
    return out


def render_markdown(report: dict[str, Any]) -> str:
    """The whole report as Markdown: one table set per run and per static test."""
    out = [f"# Trial report: {report['trial']}", ""]
    out.append(f"Schema {report['schema']}; metrics use fixes at or above {report['min_quality']}.")
    out.append("")
    for item in report["runs"]:
        path = item.get("path") or {}
        out.append(
            f"## Rover {item['rover']}, run {item['run']} ({path.get('kind', 'no planned path')})"
        )
        out.append("")
        out.append(_fix_line(item["fixes"]))
        out.append(
            f"Speed source: {item['speed_source']}; heading source: {item['heading_source'] or 'n/a'}."
        )
        out.append("")
        out.append(run_table(item))
        out.append("")
        out.append(availability_table(item))
        out.append("")
        out.append(distribution_table(item["distribution"]))
        out.append("")
        for note in item.get("notes", []):
            out.append(f"- note: {note}")
        if item.get("notes"):
            out.append("")
        fig = item.get("figure")
        if fig:
            out += [f"![rover {item['rover']} run {item['run']}]({fig})", ""]
    for item in report["static"]:
        out.append(f"## Rover {item['rover']}: static test at {item['target_m']}")
        out.append("")
        out.append(_fix_line(item["fixes"]))
        out.append(
            f"Arrivals: {item['arrivals']} (stationary below {item['speed_threshold_mps']} m/s for "
            f">= {item['min_dwell_s']} s within {item['capture_radius_m']} m of the target)."
        )
        out.append("")
        out.append(static_table(item))
        out.append("")
        fig = item.get("figure")
        if fig:
            out += [f"![rover {item['rover']} static]({fig})", ""]
    if report.get("input"):
        out.append("## Input")
        out.append("")
        for inp in report["input"]:
            errs = ", ".join(f"{k} {v}" for k, v in (inp.get("errors") or {}).items()) or "none"
            out.append(
                f"- {inp.get('rover')}: {inp.get('source')} ({inp.get('format')}), "
                f"{inp.get('epochs')} epochs; malformed: {errs}"
            )
        out.append("")
    for note in report.get("notes", []):
        out.append(f"- note: {note}")
    return "\n".join(out).rstrip() + "\n"


def summary_text(report: dict[str, Any]) -> str:
    """A compact plain-text table of every run and static test (what the CLI prints); column
    widths follow the data, so metres-to-kilometres errors (a log far from the trial) stay
    aligned."""
    lines = [f"trial {report['trial']} (min_quality {report['min_quality']})"]
    head = [
        "rover",
        "run",
        "kind",
        "used",
        "T s",
        "P_L m",
        "avg km/h",
        "max|e| m",
        "mean|e| m",
        "Ex m",
        "En m",
        "He m",
        "B_E 1/m2",
    ]
    rows: list[list[str]] = []
    for it in report["runs"]:
        er = it["error_m"]
        kind = (it.get("path") or {}).get("kind", "-")
        rows.append(
            [
                str(it["rover"]),
                str(it["run"]),
                str(kind),
                str(it["fixes"]["used"]),
                _num(it["duration_s"], 1),
                _num(it["length_m"], 2),
                _num(it["speed_kmh"]["avg"]),
                _num(er["max"]),
                _num(er["mean_abs"]),
                _num(er["ex"]),
                _num(er["en"]),
                _num(er["he"]),
                _num(it["curvature_energy"], 4),
            ]
        )
    if rows:
        widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
        fmt = [str.ljust] + [str.rjust] * (len(head) - 1)
        for r in [head, *rows]:
            lines.append("  ".join(f(c, w) for f, c, w in zip(fmt, r, widths, strict=True)))
    for it in report["static"]:
        tot = it["total_error_m"]
        lines.append(
            f"{it['rover']} run {it['run']} static: {it['fixes']['used']} fixes used, "
            f"arrivals {it['arrivals']}, total error max {_num(tot['max'], 4)} m, "
            f"Ex {_num(tot['ex'], 4)}, En {_num(tot['en'], 4)}, He {_num(tot['he'], 4)}"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------------ figures


def _pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def prepare_figures() -> None:
    """Import matplotlib (Agg) ahead of the first figure (~0.3 s)."""
    _pyplot()


#: a time plot's line breaks where consecutive plotted fixes lie more than this many times
#: their median spacing apart (and at least `_GAP_MIN_S`): a spell below the quality
#: threshold, or fixes lost, shows as a gap instead of a straight line across it
_GAP_FACTOR = 5.0
_GAP_MIN_S = 1.0


def break_gaps(t_s: Any, y: Any) -> tuple[F64, F64]:
    """(t, y) with a NaN point inserted in every gap of t (s) longer than `_GAP_FACTOR` times
    the median step and `_GAP_MIN_S`, so that matplotlib breaks the line there."""
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(y, dtype=np.float64)
    if t.size < 3:
        return t, v
    dt = np.diff(t)
    lim = max(_GAP_FACTOR * float(np.median(dt)), _GAP_MIN_S)
    at = np.flatnonzero(dt > lim) + 1
    if at.size == 0:
        return t, v
    mid = 0.5 * (t[at - 1] + t[at])
    return np.insert(t, at, mid), np.insert(v, at, np.nan)


def _figure_run(item: dict[str, Any], path: Path) -> None:
    """One PNG per run: planned vs actual path, error, distribution, speed, heading."""
    plt = _pyplot()

    s = item.get("_series") or {}
    fig, axs = plt.subplots(3, 2, figsize=(12, 12), constrained_layout=True)
    title = f"{item['rover']} run {item['run']}"
    fig.suptitle(f"navtest: rover {title}")
    ax = axs[0, 0]
    p = item.get("path")
    if p:
        model = _model_from_desc(p)
        if model is not None:
            pe, pn = model.sample(max(model.length_m / 2000.0, 0.01))
            ax.plot(pe, pn, "k--", lw=1, label="planned")
    if "rejected_east_m" in s:
        ax.plot(
            s["rejected_east_m"],
            s["rejected_north_m"],
            ".",
            color="0.7",
            ms=2,
            label="below quality",
        )
    if "east_m" in s:
        c = s.get("error_m")
        if c is not None and len(c):
            lim = float(np.nanmax(np.abs(c))) or 1.0
            sc = ax.scatter(
                s["east_m"],
                s["north_m"],
                c=c,
                cmap="coolwarm",
                vmin=-lim,
                vmax=lim,
                s=4,
                label="actual",
            )
            fig.colorbar(sc, ax=ax, label="signed error (m)")
        else:
            ax.plot(s["east_m"], s["north_m"], "b.", ms=2, label="actual")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("planned vs actual path")
    ax.legend(loc="best", fontsize=8)
    ax = axs[0, 1]
    if "error_m" in s:
        ax.plot(*break_gaps(s["t_s"], s["error_m"]), lw=0.8)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("time since first used fix (s)")
    ax.set_ylabel("signed error (m)")
    ax.set_title("position error over time")
    ax = axs[1, 0]
    d = item["distribution"]
    probs = [0.0 if v is None else v for v in d["probability"]]
    w = d["bin_width_m"]
    centres = [-5 * w, *[(-4 + i) * w for i in range(9)], 5 * w]
    ax.bar(centres, probs, width=0.9 * w, color=["0.6"] + ["C0"] * 9 + ["0.6"])
    ax.set_xlabel(f"signed error (m), bins of {w:g} m (grey: tails)")
    ax.set_ylabel("probability")
    ax.set_title("error distribution")
    ax = axs[1, 1]
    if "speed_mps" in s:
        ax.plot(*break_gaps(s["t_s"], np.asarray(s["speed_mps"]) * 3.6), lw=0.8)
    ax.set_xlabel("time since first used fix (s)")
    ax.set_ylabel(f"speed (km/h, {item['speed_source']})")
    ax.set_title("speed over time")
    ax = axs[2, 0]
    if "heading_error_deg" in s:
        ax.plot(*break_gaps(s["t_s"], s["heading_error_deg"]), lw=0.8)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("time since first used fix (s)")
    ax.set_ylabel("heading deviation (deg)")
    ax.set_title("heading minus path tangent over time")
    ax = axs[2, 1]
    ax.axis("off")
    er = item["error_m"]
    txt = "\n".join(
        [
            f"used fixes {item['fixes']['used']} of {item['fixes']['total']}",
            f"T {_num(item['duration_s'], 1)} s, P_L {_num(item['length_m'])} m",
            f"speed max/avg/min {_num(item['speed_kmh']['max'])} / {_num(item['speed_kmh']['avg'])} / {_num(item['speed_kmh']['min'])} km/h",
            f"max|e| {_num(er['max'])} m, mean|e| {_num(er['mean_abs'])} m",
            f"Ex {_num(er['ex'])}, En {_num(er['en'])}, He {_num(er['he'])} m",
            f"B_E {_num(item['curvature_energy'])}, resampled {_num(item['curvature_energy_resampled'])} 1/m²",
        ]
    )
    ax.text(0.02, 0.98, txt, va="top", family="monospace", fontsize=10)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _figure_static(item: dict[str, Any], path: Path) -> None:
    """One PNG per static test: target, capture radius, fixes, arrival means."""
    plt = _pyplot()

    fig, ax = plt.subplots(figsize=(7, 7), constrained_layout=True)
    tx, ty = item["target_m"]
    r = item["capture_radius_m"]
    th = np.linspace(0, 2 * math.pi, 200)
    ax.plot(tx + r * np.cos(th), ty + r * np.sin(th), "k--", lw=1, label="capture radius")
    ax.plot([tx], [ty], "k+", ms=14, label="target")
    s = item.get("_series") or {}
    if "east_m" in s:
        ax.plot(s["east_m"], s["north_m"], ".", color="0.6", ms=2, label="fixes")
    arr = item.get("arrival_list", [])
    if arr:
        ax.plot(
            [a["east_m"] for a in arr], [a["north_m"] for a in arr], "ro", label="arrivals (mean)"
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"rover {item['rover']}: static test, {item['arrivals']} arrivals")
    ax.legend(loc="best", fontsize=8)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _model_from_desc(p: dict[str, Any]) -> Any:
    from navtest.trial import CirclePath, LinePath, PolygonPath, PolylinePath, SinePath

    def pt(v: Any) -> tuple[float, float]:
        return (float(v[0]), float(v[1]))

    try:
        k = p["kind"]
        if k == "circle":
            return path_model(
                CirclePath(pt(p["center_m"]), p["radius_m"], p["direction"], p["start_bearing_deg"])
            )
        if k == "line":
            return path_model(LinePath(pt(p["from_m"]), pt(p["to_m"])))
        if k == "polygon":
            return path_model(PolygonPath(tuple(pt(v) for v in p["vertices_m"])))
        if k == "polyline":
            return path_model(
                PolylinePath(tuple(pt(v) for v in p["vertices_m"]), bool(p.get("closed")))
            )
        if k == "sine":
            return path_model(
                SinePath(
                    pt(p["start_m"]),
                    p["amplitude_m"],
                    p["half_period_m"],
                    p["baseline_length_m"],
                    p["heading_deg"],
                    p["error"],
                )
            )
    except (KeyError, TypeError, ValueError):
        return None
    return None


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
        _figure_run(item, out_dir / name)
        item["figure"] = name
        written.append(out_dir / name)
    for item in report.get("static", []) if figures else []:
        name = f"{_safe(item['rover'])}-static{item.get('run', 1)}.png"
        _figure_static(item, out_dir / name)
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
