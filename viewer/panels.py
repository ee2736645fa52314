"""Pure HTML/text builders for the viewer's GUI panels: status badges, the paper's metric table,
the colour legend and the distribution chart data. Strings and arrays in, strings and arrays
out (tested without a browser). Values shown are the evaluator's; nothing is recomputed."""

from __future__ import annotations

import html
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from viewer import geometry

F64 = npt.NDArray[np.float64]

GREEN = "#1f9d55"
AMBER = "#d69e2e"
RED = "#e53e3e"
GREY = "#718096"

#: correction age (s) thresholds: fresh (RTK fixed holds) / ageing (float) / stale (single)
CORR_FRESH_S = 5.0
CORR_STALE_S = 30.0
#: no fix for this long marks the rover's link red
FIX_SILENT_S = 3.0
#: live metrics older than this mark the run state as not current
EVAL_SILENT_S = 3.0

SOLUTION_COLOR = {
    "rtk_fixed": GREEN,
    "rtk_float": AMBER,
    "dgps": RED,
    "single": RED,
    "invalid": RED,
    "none": GREY,
}
SOLUTION_LABEL = {
    "rtk_fixed": "RTK fixed",
    "rtk_float": "RTK float",
    "dgps": "DGPS",
    "single": "single",
    "invalid": "invalid",
    "none": "no fix yet",
}
SOLUTION_SHORT = {
    "rtk_fixed": "FIX",
    "rtk_float": "FLOAT",
    "dgps": "DGPS",
    "single": "SINGLE",
    "invalid": "INVALID",
    "none": "—",
}
SOLUTION_RGB = {
    "rtk_fixed": (40, 200, 90),
    "rtk_float": (240, 180, 40),
    "dgps": (235, 70, 60),
    "single": (235, 70, 60),
    "invalid": (150, 150, 150),
    "none": (150, 150, 150),
}


def corr_age_color(age_s: float | None) -> str:
    """Green when corrections are fresh, amber while ageing, red when stale or absent."""
    if age_s is None or not math.isfinite(age_s):
        return RED
    if age_s <= CORR_FRESH_S:
        return GREEN
    if age_s <= CORR_STALE_S:
        return AMBER
    return RED


def fmt(v: Any, digits: int = 3) -> str:
    """A number for a table cell: '—' for null/absent/non-finite (n < 2 gives null)."""
    if v is None or isinstance(v, bool) or not isinstance(v, int | float):
        return "—"
    if not math.isfinite(v):
        return "—"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


def _get(d: Any, *path: str) -> Any:
    for p in path:
        if not isinstance(d, dict):
            return None
        d = d.get(p)
    return d


def badge(text: str, color: str) -> str:
    """An inline coloured pill."""
    return (
        f'<span style="background:{color};color:#fff;border-radius:4px;padding:1px 6px;'
        f'font-weight:600;white-space:nowrap">{html.escape(text)}</span>'
    )


#: link states of a status message that mean the link is down
LINK_DOWN = ("reconnecting", "disconnected", "stopped")


def link_text(name: str, state: str, reconnects: int, last_ns: int | None, error: str = "") -> str:
    """One link of a process in a few words: "receiver: connected, 2 reconnects, last
    14:02:11 UTC"; the last failure in brackets while the link is down; `last_ns` (ns since
    1970) shown as UTC time of day, left out when unknown."""
    txt = f"{name}: {state or 'unknown'}"
    if state in LINK_DOWN and error:
        txt += f" ({error[:60]})"
    if reconnects:
        txt += f", {reconnects} reconnect{'' if reconnects == 1 else 's'}"
        if last_ns is not None:
            txt += f", last {time.strftime('%H:%M:%S', time.gmtime(last_ns / 1e9))} UTC"
    return txt


def links_html(texts: list[str], down: bool) -> str:
    """A process's links on one line (see `link_text`), red while one is down."""
    color = RED if down else GREY
    return f'<div style="color:{color}">{html.escape(" · ".join(texts))}</div>'


def status_html(
    *,
    solution: str,
    corr_age_s: float | None,
    fix_age_s: float | None,
    sats: int | None,
    run_state: str,
    run: int | None,
    pending: str | None,
    listed: bool,
    evaluator_seen: bool,
    replay: bool = False,
    evaluator_age_s: float | None = None,
    links: str = "",
) -> str:
    """The status block of a rover panel: solution type, correction age, fix age, run state,
    and `links` (HTML, `links_html`: the agent's receiver and Zenoh links)."""
    sol = badge(SOLUTION_LABEL.get(solution, solution), SOLUTION_COLOR.get(solution, GREY))
    age = "none" if corr_age_s is None else f"{corr_age_s:.1f} s"
    corr = badge(f"corr. age {age}", corr_age_color(corr_age_s))
    if fix_age_s is None:
        link = badge("no fixes yet", GREY)
    elif fix_age_s > FIX_SILENT_S and not replay:
        link = badge(f"silent {fix_age_s:.0f} s", RED)
    else:
        link = badge("fixes live", GREEN) if not replay else badge("replay", GREY)
    state_color = {"running": GREEN, "finished": GREY, "idle": AMBER}.get(run_state, GREY)
    run_txt = run_state if run in (None, 0) else f"{run_state} · run {run}"
    if not evaluator_seen:
        run_txt = "no evaluator"
        state_color = GREY
    elif evaluator_age_s is not None and evaluator_age_s > EVAL_SILENT_S and not replay:
        # the live contract is >= 2 Hz: a state this old is not current
        run_txt = f"evaluator silent {evaluator_age_s:.0f} s (last: {run_txt})"
        state_color = RED
    rs = badge(run_txt, state_color)
    extra = ""
    if pending:
        extra = f' <span style="color:{AMBER}">{html.escape(pending)} requested…</span>'
    unlisted = (
        "" if listed else f'<div style="color:{AMBER}">not in the trial file: no planned path</div>'
    )
    sat_txt = "" if sats is None else f" · {sats} sats"
    return (
        f'<div style="line-height:1.9;font-size:0.85em">{sol} {corr}{sat_txt}<br>'
        f"{link} {rs}{extra}{unlisted}{links}</div>"
    )


@dataclass(frozen=True)
class FleetRow:
    """One rover's line in the fleet table (compact mode, many rovers)."""

    rover: str
    solution: str
    corr_age_s: float | None
    fix_age_s: float | None
    run_state: str | None
    run: int | None
    error_now_m: float | None
    max_abs_m: float | None
    mean_abs_m: float | None


def fleet_html(rows: list[FleetRow], replay: bool = False) -> str:
    """A compact table of every rover: solution, correction age, run, current / max / mean
    error (the evaluator's numbers), with problems first so they are seen among many."""

    def rank(r: FleetRow) -> tuple[int, str]:
        silent = r.fix_age_s is None or (r.fix_age_s > FIX_SILENT_S and not replay)
        bad = SOLUTION_COLOR.get(r.solution) != GREEN or corr_age_color(r.corr_age_s) != GREEN
        return (0 if silent else 1 if bad else 2, r.rover)

    cell = 'style="padding:0 4px;white-space:nowrap"'
    num = 'style="padding:0 4px;text-align:right;font-family:monospace"'
    head = (
        "<tr><th>rover</th><th>solution</th><th>corr. s</th><th>run</th>"
        "<th>e now</th><th>max |e|</th><th>mean |e|</th></tr>"
    )
    body = []
    for r in sorted(rows, key=rank):
        col = SOLUTION_COLOR.get(r.solution, GREY)
        silent = r.fix_age_s is None or (r.fix_age_s > FIX_SILENT_S and not replay)
        sol = (
            "silent" if silent and r.fix_age_s is not None else SOLUTION_SHORT.get(r.solution, "—")
        )
        if silent:
            col = RED if r.fix_age_s is not None else GREY
        word = {"running": "run", "finished": "done", "idle": "idle"}.get(r.run_state or "", "—")
        run = word if r.run_state in (None, "idle") else f"{word} {r.run}"
        corr = "—" if r.corr_age_s is None else f"{r.corr_age_s:.0f}"
        body.append(
            f"<tr><td {cell}><b>{html.escape(r.rover)}</b></td>"
            f'<td {cell}><span style="color:{col};font-weight:600">{sol}</span></td>'
            f'<td {num} ><span style="color:{corr_age_color(r.corr_age_s)}">{corr}</span></td>'
            f"<td {cell}>{html.escape(run)}</td>"
            f"<td {num}>{fmt(r.error_now_m, 2)}</td><td {num}>{fmt(r.max_abs_m, 2)}</td>"
            f"<td {num}>{fmt(r.mean_abs_m, 2)}</td></tr>"
        )
    return (
        f'<div style="font-size:0.75em">{len(rows)} rovers · errors in m · problems first'
        '<table style="border-collapse:collapse;width:100%">'
        f"{head}{''.join(body)}</table></div>"
    )


def metric_rows(metrics: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(row label, value, unit) of the paper's table for a run report (live or final):
    speeds in km/h, T, P_L, B_E, position errors with Ex/En/He, heading error, fix counts.
    A static test's report gives arrivals and the X/Y/total error figures instead."""
    rows: list[tuple[str, str, str]] = []
    if "arrivals" in metrics or "total_error_m" in metrics:
        rows.append(("Arrivals", fmt(metrics.get("arrivals")), ""))
        for key, name in (("x_error_m", "X"), ("y_error_m", "Y"), ("total_error_m", "Total")):
            d = metrics.get(key)
            if isinstance(d, dict):
                rows.append(
                    (
                        f"{name} error max / Ex / En / He",
                        " / ".join(fmt(d.get(k)) for k in ("max", "ex", "en", "he")),
                        "m",
                    )
                )
        r = metrics.get("radial_m")
        if isinstance(r, dict) and r.get("n"):
            rows.append(("CEP50 / R95", f"{fmt(r.get('cep50'))} / {fmt(r.get('r95'))}", "m"))
            rows.append(("DRMS / 2DRMS", f"{fmt(r.get('drms'))} / {fmt(r.get('drms2'))}", "m"))
        return rows
    sp = metrics.get("speed_kmh")
    rows.append(("Max speed", fmt(_get(sp, "max")), "km/h"))
    rows.append(("Min speed", fmt(_get(sp, "min")), "km/h"))
    rows.append(("Avg speed", fmt(_get(sp, "avg")), "km/h"))
    rows.append(("T (time)", fmt(metrics.get("duration_s"), 1), "s"))
    rows.append(("P_L (length)", fmt(metrics.get("length_m"), 2), "m"))
    if metrics.get("length_bridged_m"):
        rows.append(("  of which bridged", fmt(metrics.get("length_bridged_m"), 2), "m"))
    rows.append(("B_E (curv. energy)", fmt(metrics.get("curvature_energy")), "1/m²"))
    if metrics.get("curvature_energy_resampled") is not None:
        rows.append(("B_E resampled", fmt(metrics.get("curvature_energy_resampled")), "1/m²"))
    em = metrics.get("error_m")
    rows.append(("Max error |e|", fmt(_get(em, "max")), "m"))
    rows.append(("Mean error |e|", fmt(_get(em, "mean_abs")), "m"))
    he = fmt(_get(em, "he"))
    if _get(em, "he_clamped") is True:
        he += "*"
    rows.append(("Ex / En / He", f"{fmt(_get(em, 'ex'))} / {fmt(_get(em, 'en'))} / {he}", "m"))
    if _get(em, "he_abs") is not None:
        rows.append(("He_abs √|S²−En²|", fmt(_get(em, "he_abs")), "m"))
    if _get(em, "rms") is not None:
        rows.append(("RMS / p50 / p95 |e|", " / ".join(
            fmt(_get(em, k)) for k in ("rms", "p50_abs", "p95_abs")), "m"))  # fmt: skip
    hd = metrics.get("heading_error_deg")
    rows.append(
        (
            "Heading err. max / mean",
            f"{fmt(_get(hd, 'max_abs'), 2)} / {fmt(_get(hd, 'mean_abs'), 2)}",
            "deg",
        )
    )
    if _get(hd, "en") is not None:
        rows.append(
            ("Heading err. Ex / En", f"{fmt(_get(hd, 'ex'), 2)} / {fmt(_get(hd, 'en'), 2)}", "deg")
        )
    av = metrics.get("availability")
    if isinstance(av, dict):
        share = av.get("fixed_share")
        rows.append(("RTK fixed", fmt(None if share is None else 100.0 * share, 1), "% of T"))
        refix = av.get("refix_s")
        if isinstance(refix, list) and refix:
            rows.append((f"Re-fix ({len(refix)} losses) max", fmt(max(refix), 1), "s"))
    byq = metrics.get("by_quality_error_m")
    if isinstance(byq, dict):
        for q, st in byq.items():
            if q != "rtk_fixed" and isinstance(st, dict):
                rows.append((f"{q} |e| mean / p95", f"{fmt(st.get('mean_abs'))} / "
                             f"{fmt(st.get('p95_abs'))}", "m"))  # fmt: skip
    fx = metrics.get("fixes")
    if isinstance(fx, dict):
        rows.append(("Fixes used / total", f"{fmt(fx.get('used'))} / {fmt(fx.get('total'))}", ""))
        out = fx.get("outliers")
        if isinstance(out, dict) and any(out.values()):
            rows.append(("Outliers left out", fmt(sum(int(v) for v in out.values())), ""))
    return rows


def metric_table_html(metrics: dict[str, Any], title: str = "") -> str:
    """The paper's table as a compact HTML table (values right-aligned, units beside)."""
    rows = metric_rows(metrics)
    head = f'<div style="font-weight:600;margin:2px 0">{html.escape(title)}</div>' if title else ""
    body = "".join(
        f'<tr><td style="padding:0 6px 0 0">{html.escape(a)}</td>'
        f'<td style="text-align:right;font-family:monospace">{html.escape(b)}</td>'
        f'<td style="padding-left:4px;color:{GREY}">{html.escape(c)}</td></tr>'
        for a, b, c in rows
    )
    note = ""
    if _get(metrics, "error_m", "he_clamped") is True:
        note = f'<div style="color:{GREY};font-size:0.8em">* He clamped: S² &lt; En²</div>'
    return (
        f'{head}<table style="font-size:0.8em;border-collapse:collapse;width:100%">{body}</table>'
        f"{note}"
    )


def legend_html(limit_m: float, min_quality: str, grid_cell_m: float) -> str:
    """The colour legend: the diverging error scale with units and sign meaning, plus the
    grey / unknown classes and the scene's other symbols."""
    grad = geometry.legend_css_gradient()
    g = "rgb({},{},{})".format(*geometry.GREY_RGB)
    u = "rgb({},{},{})".format(*geometry.UNKNOWN_RGB)
    sw = "display:inline-block;width:14px;height:8px;vertical-align:middle;margin-right:4px"
    return (
        '<div style="font-size:0.8em">'
        "<b>Track colour = signed error e</b> (m)<br>"
        f'<div style="height:12px;border-radius:3px;background:{grad};margin:3px 0"></div>'
        '<div style="display:flex;justify-content:space-between;font-family:monospace">'
        f"<span>−{limit_m:g}</span><span>0</span><span>+{limit_m:g} m</span></div>"
        "<div>+ outside a closed path / left of a line or sine; − inside / right</div>"
        f'<div><span style="{sw};background:{g}"></span>below {html.escape(min_quality)}'
        " (not evaluated, shown greyed)</div>"
        f'<div><span style="{sw};background:{u}"></span>error not yet published by the evaluator</div>'
        f'<div><span style="{sw};background:#ebebeb"></span>planned path'
        " · ring: static target capture radius</div>"
        "<div>Marker arrow: heading; colour = solution (green fixed · amber float · red single)</div>"
        f"<div>Grid cell {grid_cell_m:g} m · x = east, y = north</div>"
        "</div>"
    )


def distribution_series(distribution: dict[str, Any] | None) -> tuple[F64, F64] | None:
    """(x_m, probability) of a histogram drawn as a filled step outline: 9 bins plus the
    two tails (drawn one bin wide beyond ±4.5 w), from the evaluator's distribution dict."""
    if not isinstance(distribution, dict):
        return None
    edges = distribution.get("edges_m")
    prob = distribution.get("probability")
    if not isinstance(edges, list) or not isinstance(prob, list):
        return None
    if len(edges) < 2 or len(prob) != len(edges) + 1:
        return None
    try:
        e = np.asarray(edges, dtype=np.float64)
        p = np.asarray(prob, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(p))):
        return None
    w = float(e[1] - e[0])
    full = np.concatenate([[e[0] - w], e, [e[-1] + w]])
    xs: list[float] = []
    ys: list[float] = []
    for i, pi in enumerate(p):
        a, b = float(full[i]), float(full[i + 1])
        xs += [a, a, b, b]
        ys += [0.0, float(pi), float(pi), 0.0]
    return np.asarray(xs), np.asarray(ys)
