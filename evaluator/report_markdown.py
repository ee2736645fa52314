"""The report in words: report.md in the paper's table form (`render_markdown`) and the short
text summary the CLI prints (`summary_text`), from a report dict (`evaluator.report`)."""

from __future__ import annotations

import math
from typing import Any

from evaluator.metrics import DEFAULT_RESAMPLE_M


def fmt_num(x: Any, digits: int = 3) -> str:
    """A report figure as the tables write it: "n/a" for None or non-finite, yes/no, ints as
    they are, floats to `digits` decimals (small ones in significant digits)."""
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
        ("Maximum speed", "km/h", fmt_num(sk["max"])),
        ("Average speed (length / time)", "km/h", fmt_num(sk["avg"])),
        ("Minimum speed", "km/h", fmt_num(sk["min"])),
        ("Maximum position error max \\|e\\|", "m", fmt_num(er["max"])),
        ("Mean position error mean \\|e\\|", "m", fmt_num(er["mean_abs"])),
        ("Ex (expectation of e)", "m", fmt_num(er["ex"])),
        ("En (entropy of e)", "m", fmt_num(er["en"])),
        (
            "He = sqrt(S² - En²) (hyper-entropy of e)",
            "m",
            fmt_num(er["he"]) + (" (clamped to 0: S² < En²)" if er["he_clamped"] else ""),
        ),
        (
            "He_abs = sqrt(\\|S² - En²\\|) (the paper's Table 3 convention)",
            "m",
            fmt_num(er.get("he_abs")),
        ),
        ("RMS of e", "m", fmt_num(er.get("rms"))),
        (
            "50th / 95th percentile of \\|e\\|",
            "m",
            f"{fmt_num(er.get('p50_abs'))} / {fmt_num(er.get('p95_abs'))}",
        ),
        ("Maximum heading deviation", "deg", fmt_num(hd["max_abs"], 2)),
        ("Mean heading deviation", "deg", fmt_num(hd["mean_abs"], 2)),
        (
            "Heading Ex / En / He / He_abs (about the circular mean)",
            "deg",
            " / ".join(fmt_num(hd.get(k), 2) for k in ("ex", "en", "he", "he_abs")),
        ),
        ("Total time T", "s", fmt_num(item["duration_s"], 1)),
        ("Path length P_L", "m", fmt_num(item["length_m"])),
        ("of which bridged (below min_quality)", "m", fmt_num(item.get("length_bridged_m"))),
        (
            f"Curvature energy B_E ({item.get('curvature_points', 'n/a')} points)",
            "1/m²",
            fmt_num(item["curvature_energy"]),
        ),
        (
            f"B_E resampled every {item.get('curvature_resample_m', DEFAULT_RESAMPLE_M)} m",
            "1/m²",
            fmt_num(item["curvature_energy_resampled"]),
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
        f"| Time at RTK fixed | % of T | {fmt_num(None if share is None else 100 * share, 1)} |"
    )
    lines.append(f"| Time to first fixed | s | {fmt_num(av.get('time_to_first_fixed_s'), 1)} |")
    lines.append(
        f"| Re-fix times ({len(refix)} losses of fixed) | s | "
        f"{', '.join(fmt_num(x, 1) for x in refix) or 'none'} |"
    )
    byq = item.get("by_quality_error_m") or {}
    if byq:
        lines += ["", "| Error by fix quality (m) | n | mean \\|e\\| | RMS | p95 \\|e\\| | max \\|e\\| |",
                  "| --- | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
        for q, st in byq.items():
            lines.append(
                f"| {q} | {st['n']} | {fmt_num(st['mean_abs'])} | {fmt_num(st['rms'])} | "
                f"{fmt_num(st['p95_abs'])} | {fmt_num(st['max'])} |"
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
        he = fmt_num(s["he"], 4) + (" (clamped)" if s.get("he_clamped") else "")
        lines.append(
            f"| {lab} | {fmt_num(s['max'], 4)} | {fmt_num(s['ex'], 4)} | {fmt_num(s['en'], 4)} | {he} | "
            f"{fmt_num(s.get('he_abs'), 4)} |"
        )
    r = item.get("radial_m")
    if r:
        lines += [
            "",
            "| Radial error of the arrivals (m) | n | CEP50 | R95 | DRMS | 2DRMS |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
            f"| Total | {r['n']} | {fmt_num(r['cep50'], 4)} | {fmt_num(r['r95'], 4)} | "
            f"{fmt_num(r['drms'], 4)} | {fmt_num(r['drms2'], 4)} |",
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
                fmt_num(it["duration_s"], 1),
                fmt_num(it["length_m"], 2),
                fmt_num(it["speed_kmh"]["avg"]),
                fmt_num(er["max"]),
                fmt_num(er["mean_abs"]),
                fmt_num(er["ex"]),
                fmt_num(er["en"]),
                fmt_num(er["he"]),
                fmt_num(it["curvature_energy"], 4),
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
            f"arrivals {it['arrivals']}, total error max {fmt_num(tot['max'], 4)} m, "
            f"Ex {fmt_num(tot['ex'], 4)}, En {fmt_num(tot['en'], 4)}, He {fmt_num(tot['he'], 4)}"
        )
    return "\n".join(lines)
