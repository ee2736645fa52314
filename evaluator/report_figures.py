"""The report's PNG figures, one per run or static test, from a report dict
(`evaluator.report`): matplotlib on the Agg backend, imported on first use."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from evaluator.paths import path_model
from evaluator.report_markdown import fmt_num

F64 = npt.NDArray[np.float64]


def _legend(ax: Any) -> None:
    """A legend of the labelled artists, or a note that there is nothing to show (a run
    without used fixes): no matplotlib warning on stderr either way."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no fix to show", transform=ax.transAxes, ha="center", va="center")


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


def _over_time(
    ax: Any, s: dict[str, Any], key: str, scale: float, ylabel: str, title: str,
    zero_line: bool = True,
) -> None:  # fmt: skip
    """One panel of a series against the time since the first used fix (`scale` x its
    values), broken at gaps; a line at 0 for a signed one."""
    if key in s:
        ax.plot(*break_gaps(s["t_s"], np.asarray(s[key], dtype=np.float64) * scale), lw=0.8)
    if zero_line:
        ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("time since first used fix (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)


def figure_run(item: dict[str, Any], path: Path) -> None:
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
    _legend(ax)
    _over_time(axs[0, 1], s, "error_m", 1.0, "signed error (m)", "position error over time")
    ax = axs[1, 0]
    d = item["distribution"]
    probs = [0.0 if v is None else v for v in d["probability"]]
    w = d["bin_width_m"]
    centres = [-5 * w, *[(-4 + i) * w for i in range(9)], 5 * w]
    ax.bar(centres, probs, width=0.9 * w, color=["0.6"] + ["C0"] * 9 + ["0.6"])
    ax.set_xlabel(f"signed error (m), bins of {w:g} m (grey: tails)")
    ax.set_ylabel("probability")
    ax.set_title("error distribution")
    _over_time(axs[1, 1], s, "speed_mps", 3.6, f"speed (km/h, {item['speed_source']})",
               "speed over time", zero_line=False)  # fmt: skip
    _over_time(axs[2, 0], s, "heading_error_deg", 1.0, "heading deviation (deg)",
               "heading minus path tangent over time")  # fmt: skip
    ax = axs[2, 1]
    ax.axis("off")
    er = item["error_m"]
    txt = "\n".join(
        [
            f"used fixes {item['fixes']['used']} of {item['fixes']['total']}",
            f"T {fmt_num(item['duration_s'], 1)} s, P_L {fmt_num(item['length_m'])} m",
            f"speed max/avg/min {fmt_num(item['speed_kmh']['max'])} / {fmt_num(item['speed_kmh']['avg'])} / {fmt_num(item['speed_kmh']['min'])} km/h",
            f"max|e| {fmt_num(er['max'])} m, mean|e| {fmt_num(er['mean_abs'])} m",
            f"Ex {fmt_num(er['ex'])}, En {fmt_num(er['en'])}, He {fmt_num(er['he'])} m",
            f"B_E {fmt_num(item['curvature_energy'])}, resampled {fmt_num(item['curvature_energy_resampled'])} 1/m²",
        ]
    )
    ax.text(0.02, 0.98, txt, va="top", family="monospace", fontsize=10)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def figure_static(item: dict[str, Any], path: Path) -> None:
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
    _legend(ax)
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
