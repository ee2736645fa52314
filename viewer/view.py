"""What the viewer's page shows, computed from the ViewerModel: pure functions and small
classes (no viser, no Zenoh, no clock of their own), so each can be tested without a server.

`Intake` decodes raw samples into the model; the rest turns model state into what the viser
layer (viewer.app) draws: panel HTML, the rovers' marker arrays, plot series, the static scene's
segments and labels, camera targets.
"""

from __future__ import annotations

import html
import logging
import math
import queue
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from navtest import schema
from navtest.errors import SchemaError
from navtest.ratelog import RateLog
from navtest.trial import CirclePath, LinePath, PolygonPath, PolylinePath, SinePath, Trial
from viewer import geometry, panels
from viewer.model import BaseView, RoverView, Track, ViewerModel, solution_name

log = logging.getLogger("navtest.viewer")

#: a raw sample: (key expression, payload bytes, receipt time ns)
Sample = tuple[str, bytes, int]
F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

#: a base whose status is older than this (s) is shown as silent
BASE_SILENT_S = 5.0
#: a run request unanswered this long (s) is flagged "no answer from the evaluator"
PENDING_WARN_S = 10.0
#: live samples waiting for a tick at most (the evaluator's and recorder's FifoChannels hold
#: as many): a stalled tick or a flood must not grow the inbox without bound
MAX_WAITING = 1 << 16


# ------------------------------------------------------------------------------ intake


class Intake:
    """Raw samples in (thread-safe `push`, from Zenoh callbacks or a replay), decoded and
    applied to a model by `drain`; bad samples are counted per "<kind>:<reason>"."""

    def __init__(self, max_waiting: int = MAX_WAITING) -> None:
        self.inbox: queue.SimpleQueue[Sample] = queue.SimpleQueue()
        #: `offer` refuses samples while this many wait
        self.max_waiting = max_waiting
        self._reject_log = RateLog(log, 5.0)
        #: refused samples by "<kind>:<reason>" since the start
        self.rejects: dict[str, int] = self._reject_log.counts
        #: fixes applied so far (the page's fixes/s)
        self.fix_count = 0

    def push(self, key: str, payload: bytes, rx_ns: int) -> None:
        """Enqueue one raw sample (receipt time `rx_ns`, ns); no bound (a replay's seek feeds
        a whole recording before it drains)."""
        self.inbox.put((key, payload, rx_ns))

    def offer(self, key: str, payload: bytes, rx_ns: int) -> bool:
        """Enqueue one live sample unless `max_waiting` already wait for the tick (then it is
        counted as "<kind>:inbox_full"); returns whether it was taken."""
        if self.inbox.qsize() >= self.max_waiting:
            self.reject(key, "inbox_full", f"{self.max_waiting} samples wait for the viewer")
            return False
        self.inbox.put((key, payload, rx_ns))
        return True

    def reject(self, key: str, reason: str, detail: str) -> None:
        """Count a refused sample; logged at most once per kind and reason every 5 s."""
        kind = key.split("/")[2] if key.count("/") >= 3 else "?"
        self._reject_log.hit(
            f"{kind}:{reason}",
            logging.WARNING,
            "rejected message on %s (%s): %s",
            key,
            reason,
            detail,
        )

    def _capped(self, key: str, rid: str, model: ViewerModel) -> None:
        self.reject(
            key, "rover_cap",
            f"rover {rid!r} is not in the trial and {model.max_unlisted} such rovers are "
            "followed already",
        )  # fmt: skip

    def drain(self, model: ViewerModel, limit: int = 200_000) -> int:
        """Decode and apply up to `limit` queued samples to `model`; returns how many were
        taken. Consecutive fixes of a rover are converted to ENU in one batch (one pyproj call
        per rover per drain); any other message first flushes the pending fixes, so fixes and
        the errors that refer to them stay in order."""
        n = 0
        pending: dict[str, tuple[list[schema.Fix], int]] = {}

        def flush() -> None:
            for rid, (fixes, rx) in pending.items():
                try:
                    if not model.add_fixes(rid, fixes, rx):
                        for _f in fixes:
                            self._capped(f"navtest/-/rover/{rid}/fix", rid, model)
                        continue
                except Exception as e:  # a bug for one batch must not stop the viewer
                    self.reject(f"navtest/-/rover/{rid}/fix", "apply_failed", repr(e))
                    log.exception("applying fixes of %s failed", rid)
                self.fix_count += len(fixes)
            pending.clear()

        while n < limit:
            try:
                key, payload, rx = self.inbox.get_nowait()
            except queue.Empty:
                break
            n += 1
            try:
                msg: schema.Message = schema.decode(payload)
            except SchemaError as e:
                self.reject(key, e.reason, str(e))
                continue
            rid = getattr(msg, "rover", None)
            if isinstance(rid, str) and f"/{rid}/" not in key + "/":
                self.reject(key, "rover_mismatch", f"message for rover {rid!r} on {key}")
                continue
            if isinstance(msg, schema.Fix):
                lst = pending.setdefault(msg.rover, ([], rx))[0]
                lst.append(msg)
                pending[msg.rover] = (lst, rx)
                continue
            flush()
            try:
                if not model.handle(msg, rx) and isinstance(rid, str):
                    self._capped(key, rid, model)
            except Exception as e:  # a bug for one message must not stop the viewer
                self.reject(key, "apply_failed", repr(e))
                log.exception("applying %s from %s failed", msg.TYPE, key)
        flush()
        return n


# ------------------------------------------------------------------------------ panels


def path_desc(path: Any) -> str:
    """A few words naming a planned path ("circle r=20 m ccw", "line", ...)."""
    if isinstance(path, CirclePath):
        return f"circle r={path.radius_m:g} m {path.direction}"
    if isinstance(path, LinePath):
        return "line"
    if isinstance(path, PolygonPath):
        return (
            "quadrilateral"
            if len(path.vertices_m) == 4
            else f"polygon ({len(path.vertices_m)} vertices)"
        )
    if isinstance(path, PolylinePath):
        return "polyline"
    if isinstance(path, SinePath):
        return f"sine a={path.amplitude_m:g} m"
    return str(getattr(path, "kind", "path"))


def rover_desc(trial: Trial, rid: str) -> str:
    """What a rover's panel title says it drives."""
    spec = trial.rover(rid)
    if spec is None:
        return "not in trial"
    return path_desc(spec.path) if spec.path is not None else "static target"


def _links(
    st: schema.RoverStatus | schema.BaseStatus,
    source: tuple[str, str],
    seen: dict[str, int],
) -> tuple[list[str], bool]:
    """(`panels.link_text` of each link of a status, whether one is down): the source link
    named and in the state `source` gives, the Zenoh link when the process tells it."""
    name, state = source
    texts = [
        panels.link_text(name, state, st.source_reconnects, seen.get("source"), st.source_error)
    ]
    down = state in panels.LINK_DOWN
    if st.zenoh_state or st.zenoh_reconnects:
        zenoh = panels.link_text(
            "zenoh", st.zenoh_state, st.zenoh_reconnects, seen.get("zenoh"), st.zenoh_error
        )
        texts.append(zenoh)
        down = down or st.zenoh_state in panels.LINK_DOWN
    return texts, down


def rover_links_html(rv: RoverView) -> str:
    """A rover agent's links on one line (receiver, Zenoh), "" before its first status."""
    if rv.status is None:
        return ""
    texts, down = _links(rv.status, ("receiver", rv.status.link_state), rv.reconnected_ns)
    return panels.links_html(texts, down)


def base_links_html(bv: BaseView, bid: str) -> str:
    """A base station's links on one line (its source: caster, serial port or TCP; Zenoh),
    "" before its first status."""
    if bv.status is None:
        return ""
    texts, down = _links(bv.status, (f"base {bid} source", bv.status.state), bv.reconnected_ns)
    return panels.links_html(texts, down)


def status_html(rv: RoverView, now_ns: int, replay: bool) -> str:
    """A rover's status block (solution, correction age, links, run state) at `now_ns`."""
    f = rv.last_fix
    corr = f.corr_age_s if f is not None else None
    if corr is None and rv.status is not None:
        corr = rv.status.corr_age_s
    fix_age = None if rv.last_fix_rx_ns is None else (now_ns - rv.last_fix_rx_ns) / 1e9
    live = rv.live
    pending = None
    if rv.pending is not None:
        pending = rv.pending[0]
        if (now_ns - rv.pending[1]) / 1e9 > PENDING_WARN_S and not replay:
            pending = f"{pending} (no answer from the evaluator)"
    return panels.status_html(
        solution=solution_name(f.quality if f is not None else None),
        corr_age_s=corr,
        fix_age_s=fix_age,
        sats=f.sats if f is not None else None,
        run_state=live.state if live is not None else "idle",
        run=live.run if live is not None else None,
        pending=pending,
        listed=rv.listed,
        evaluator_seen=live is not None,
        evaluator_age_s=None if rv.live_rx_ns is None else (now_ns - rv.live_rx_ns) / 1e9,
        replay=replay,
        links=rover_links_html(rv),
    )


def table_html(rv: RoverView) -> str:
    """A rover's live metric table (the evaluator's figures of the current run)."""
    live = rv.live
    if live is None:
        return '<div style="font-size:0.8em;color:#718096">no live metrics yet (evaluator not heard)</div>'
    err = "" if live.error_m is None else f" · e now {live.error_m:+.3f} m"
    return panels.metric_table_html(live.metrics, f"Run {live.run} ({live.state}){err}")


def marker_label(rid: str, rv: RoverView) -> str:
    """The scene label beside a rover's marker: id, solution, error now."""
    f = rv.last_fix
    lab = f"{rid} {panels.SOLUTION_SHORT[solution_name(f.quality if f is not None else None)]}"
    if rv.live is not None and rv.live.error_m is not None:
        lab += f" {rv.live.error_m:+.2f} m"
    return lab


def detail_status_html(rid: str, rv: RoverView, now_ns: int, replay: bool) -> str:
    """The compact mode's detail panel: the status block headed by the rover's id."""
    return f"<b>{html.escape(rid)}</b> " + status_html(rv, now_ns, replay)


def fleet_html(model: ViewerModel, now_ns: int, replay: bool) -> str:
    """The fleet table of the compact mode (one row per rover, problems first)."""
    rows = []
    for rid, rv in model.rovers.items():
        f = rv.last_fix
        live = rv.live
        em = live.metrics.get("error_m") if live is not None else None
        rows.append(
            panels.FleetRow(
                rover=rid,
                solution=solution_name(f.quality if f is not None else None),
                corr_age_s=f.corr_age_s if f is not None else None,
                fix_age_s=None if rv.last_fix_rx_ns is None else (now_ns - rv.last_fix_rx_ns) / 1e9,
                run_state=live.state if live is not None else None,
                run=live.run if live is not None else None,
                error_now_m=live.error_m if live is not None else None,
                max_abs_m=em.get("max") if isinstance(em, dict) else None,
                mean_abs_m=em.get("mean_abs") if isinstance(em, dict) else None,
            )
        )
    return panels.fleet_html(rows, replay=replay)


def base_state(bv: BaseView, now_ns: int, bid: str) -> tuple[str, str]:
    """(badge HTML, label text) of a base station at `now_ns`: silent, outage or its state."""
    st = bv.status
    age = None if bv.rx_ns is None else (now_ns - bv.rx_ns) / 1e9
    if st is None or age is None or age > BASE_SILENT_S:
        return panels.badge(f"base {bid}: silent", panels.RED), "silent"
    if st.outage:
        return panels.badge(f"base {bid}: outage", panels.RED), "OUTAGE (corrections held back)"
    col = {"connected": panels.GREEN, "sim": panels.GREEN}.get(st.state, panels.AMBER)
    col = panels.RED if st.state == "stopped" else col
    return panels.badge(f"base {bid}: {st.state}", col), (
        f"{st.state} · {st.bytes_per_s / 1000:.1f} kB/s"
    )


def live_rovers(model: ViewerModel, now_ns: int) -> int:
    """How many rovers sent a fix within panels.FIX_SILENT_S of `now_ns`."""
    return sum(
        1
        for rv in model.rovers.values()
        if rv.last_fix_rx_ns is not None
        and (now_ns - rv.last_fix_rx_ns) / 1e9 <= panels.FIX_SILENT_S
    )


def summary_html(
    badges: list[str],
    live_n: int,
    rovers_n: int,
    fix_rate: float,
    rejected: int,
    segments: int,
    nodes: int,
    base_links: tuple[str, ...] = (),
) -> str:
    """The summary line under the header: bases, rovers live, fixes/s, bad messages, and
    what the browser draws for the tracks (its cost per frame grows with the segments);
    `base_links`: each base's links (`base_links_html`) under its badge."""
    rej = (
        ""
        if not rejected
        else f' · <span style="color:{panels.RED}">{rejected} bad messages</span>'
    )
    return (
        f'<div style="font-size:0.85em;line-height:1.8">{" ".join(badges)}'
        f"{''.join(base_links) or '<br>'}"
        f"{live_n}/{rovers_n} rovers live · {fix_rate:.0f} fixes/s{rej}"
        f'<br><span style="color:{panels.GREY}">tracks: '
        f"{segments} segments in {nodes} nodes"
        "</span></div>"
    )


def run_labels(finals: list[tuple[str, int]]) -> tuple[str, ...]:
    """The finished-runs dropdown's options, newest first ("none yet" when empty)."""
    return tuple(f"{r} · run {n}" for r, n in reversed(finals)) or ("none yet",)


def parse_run_label(label: str) -> tuple[str, int] | None:
    """(rover, run) of a finished-runs dropdown option, None for "none yet"."""
    rid, _sep, rest = label.partition(" · run ")
    return (rid, int(rest)) if rest.isdigit() else None


# ------------------------------------------------------------------------------ scene


@dataclass(frozen=True)
class Markers:
    """Every rover's arrow as arrays for one batched mesh; rovers with no fix get scale 0."""

    ids: tuple[str, ...]
    positions: F32  # (n, 3) east, north, up (m)
    wxyzs: F32  # (n, 4) heading quaternions
    colors: npt.NDArray[np.uint8]  # (n, 3) solution colours
    scales: F32  # (n,)

    def key(self) -> tuple[Any, ...]:
        """Equal for equal markers (to skip resending an unchanged mesh)."""
        return (
            self.ids,
            self.positions.tobytes(),
            self.wxyzs.tobytes(),
            self.colors.tobytes(),
            self.scales.tobytes(),
        )


def markers(model: ViewerModel) -> Markers:
    """The markers of every rover of `model` at its last fix (heading, solution colour)."""
    ids = tuple(model.rovers)
    n = len(ids)
    pos = np.zeros((n, 3), dtype=np.float32)
    wxyz = np.zeros((n, 4), dtype=np.float32)
    wxyz[:, 0] = 1.0
    rgb = np.zeros((n, 3), dtype=np.uint8)
    scale = np.zeros(n, dtype=np.float32)
    for k, rid in enumerate(ids):
        rv = model.rovers[rid]
        f = rv.last_fix
        tr = rv.track
        if f is None or len(tr) == 0:
            continue
        i = tr.index_of(f.seq)
        i = len(tr) - 1 if i is None else i
        pos[k] = (tr.east_m.view[i], tr.north_m.view[i], 0.06)
        wxyz[k] = geometry.heading_wxyz(rv.heading_deg)
        rgb[k] = panels.SOLUTION_RGB[solution_name(f.quality)]
        scale[k] = 1.0
    return Markers(ids, pos, wxyz, rgb, scale)


#: where a label's text sits relative to its position (viser's anchors)
Anchor = Literal[
    "top-left",
    "top-center",
    "top-right",
    "center-left",
    "center-center",
    "center-right",
    "bottom-left",
    "bottom-center",
    "bottom-right",
]


@dataclass(frozen=True)
class Label:
    """A text label of the static scene."""

    name: str
    text: str
    position: tuple[float, float, float]
    anchor: Anchor
    font_screen_scale: float
    visible: bool


@dataclass(frozen=True)
class StaticScene:
    """The planned paths, start chevrons, capture rings and target crosses of a trial as two
    line-segment arrays (thin: paths and rings; bold: chevrons and crosses) and their labels."""

    thin: F32 | None  # (k, 2, 3) segments, or None
    bold: F32 | None
    labels: tuple[Label, ...]


def chevron(x: float, y: float, ang: float, size_m: float) -> F32:
    """Segments (3, 2, 3) of a start chevron at (x, y) pointing along `ang` (rad from east)."""
    s = size_m
    tip = (x + s * math.cos(ang), y + s * math.sin(ang))
    l1 = (x + 0.5 * s * math.cos(ang + 2.5), y + 0.5 * s * math.sin(ang + 2.5))
    l2 = (x + 0.5 * s * math.cos(ang - 2.5), y + 0.5 * s * math.sin(ang - 2.5))
    return np.array(
        [
            [[*l1, 0.01], [*tip, 0.01]],
            [[*l2, 0.01], [*tip, 0.01]],
            [[x, y, 0.01], [*tip, 0.01]],
        ],
        dtype=np.float32,
    )


def static_scene(trial: Trial, marker_m: float, labels_visible: bool) -> StaticScene:
    """What of `trial` is drawn once: every planned path dashed, its start chevron, every
    static target's cross and capture ring, and their labels (`labels_visible`: labels are
    DOM elements, and hundreds of them cost the browser its frame rate)."""
    thin: list[F32] = []
    bold: list[F32] = []
    labels: list[Label] = []
    for r in trial.rovers:
        base = f"/planned/{r.id}"
        if r.path is not None:
            pts = geometry.planned_points(r.path)
            thin.append(geometry.dashed_segments(pts, marker_m * 0.6, 0.01))
            (sx, sy), ang = geometry.path_start_and_heading(r.path)
            bold.append(chevron(sx, sy, ang, marker_m * 1.2))
            labels.append(
                Label(
                    f"{base}/label",
                    f"{r.id} {path_desc(r.path)}",
                    (sx, sy, 0.05),
                    "top-left",
                    0.7,
                    labels_visible,
                )
            )
        if r.static is not None:
            tx, ty = r.static.target_m
            c = r.static.capture_radius_m
            ring = geometry.circle_points((tx, ty), c, 0.01)
            thin.append(geometry.polyline_segments(ring, 0.01))
            k = c * 0.3
            bold.append(
                np.array(
                    [
                        [[tx - k, ty, 0.01], [tx + k, ty, 0.01]],
                        [[tx, ty - k, 0.01], [tx, ty + k, 0.01]],
                    ],
                    dtype=np.float32,
                )
            )
            labels.append(
                Label(
                    f"{base}/label",
                    f"{r.id} target (capture r={c:g} m)",
                    (tx - c, ty, 0.05),
                    "center-right",
                    0.8,
                    labels_visible,
                )
            )
    return StaticScene(
        np.concatenate(thin) if thin else None,
        np.concatenate(bold) if bold else None,
        tuple(labels),
    )


def axes_segments(area: geometry.Area) -> tuple[F32, float, tuple[float, float]]:
    """(segments (2, 2, 3) of the east and north axis arrows, their length m, their origin)
    at the area's south-west corner, one grid section long."""
    L = area.cell_m * 5
    o = (area.min_e + area.cell_m, area.min_n + area.cell_m)
    seg = np.array(
        [
            [[o[0], o[1], 0.02], [o[0] + L, o[1], 0.02]],
            [[o[0], o[1], 0.02], [o[0], o[1] + L, 0.02]],
        ],
        dtype=np.float32,
    )
    return seg, L, o


def zoom_target(
    trial: Trial, rid: str, track: Track
) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """(camera position, look-at) over a rover's planned path, its static target, or else its
    last 200 fixes; None when there is nothing to look at."""
    spec = trial.rover(rid)
    pts: F64 | None = None
    if spec is not None and spec.path is not None:
        pts = geometry.planned_points(spec.path)
    elif spec is not None and spec.static is not None:
        c = spec.static.capture_radius_m * 3
        t = np.asarray(spec.static.target_m)
        pts = np.array([t - c, t + c])
    elif len(track):
        pts = np.column_stack([track.east_m.view[-200:], track.north_m.view[-200:]])
    if pts is None or not len(pts):
        return None
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    cx, cy = (lo + hi) / 2
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 2.0)) * 1.3
    return (float(cx), float(cy) - 0.4 * span, 0.9 * span), (float(cx), float(cy), 0.0)


@dataclass(frozen=True)
class PlotSeries:
    """The selected rover's plots over the last window: x = s before its newest fix."""

    speed: tuple[F64, F64] | None  # (x s, speed km/h)
    heading: tuple[F64, F64] | None  # (x s, course deg in [0, 360))


def plot_series(track: Track, window_s: float, max_points: int) -> PlotSeries:
    """Speed and heading of `track` over the last `window_s` of GNSS time, thinned evenly to
    at most `max_points`; a series with fewer than two finite points is None."""
    if len(track) < 2:
        return PlotSeries(None, None)
    t = track.t_ns.view
    t_last = int(t.max())
    sel = np.flatnonzero(t >= t_last - int(window_s * 1e9))
    order = sel[np.argsort(t[sel], kind="stable")]
    if order.size > max_points:
        order = order[np.linspace(0, order.size - 1, max_points).astype(np.intp)]
    x = (t[order] - t_last) / 1e9
    sp = track.speed_mps.view[order] * 3.6
    hd = track.course_deg.view[order]
    ok_s, ok_h = np.isfinite(sp), np.isfinite(hd)
    return PlotSeries(
        (x[ok_s], sp[ok_s]) if ok_s.sum() >= 2 else None,
        (x[ok_h], hd[ok_h] % 360.0) if ok_h.sum() >= 2 else None,
    )


@dataclass(frozen=True)
class PlotSpec:
    """How a uPlot panel is drawn (series styles, title, scales, axes, aspect ratio);
    `points` is the length of the empty series it starts with."""

    series: tuple[dict[str, Any], ...]
    title: str
    scales: dict[str, Any]
    axes: tuple[dict[str, Any], ...]
    aspect: float
    points: int


def _distribution_plot(title: str, stroke: str, fill: str) -> PlotSpec:
    return PlotSpec(
        (
            {"label": "error e (m)"},
            {"label": "probability", "stroke": stroke, "fill": fill, "width": 1.5},
        ),
        title,
        {"x": {"time": False}},
        ({"label": "signed error e (m)"}, {"label": "probability"}),
        1.6,
        2,
    )


#: the page's plots: the selected rover's live ones and the chosen finished run's
PLOTS: dict[str, PlotSpec] = {
    "error_distribution": _distribution_plot(
        "Error distribution (current run)", "#3182ce", "rgba(49,130,206,0.35)"
    ),
    "speed": PlotSpec(
        ({"label": "t (s)"}, {"label": "speed (km/h)", "stroke": "#2f855a", "width": 1.5}),
        "Speed over ground (receiver)",
        {"x": {"time": False}},
        ({"label": "time to now (s)"}, {"label": "km/h"}),
        2.0,
        1,
    ),
    "heading": PlotSpec(
        (
            {"label": "t (s)"},
            {
                "label": "heading (deg)",
                "stroke": "#b7791f",
                "width": 0,
                "points": {"show": True, "size": 3},
            },
        ),
        "Heading (course over ground, 0 = north)",
        {"x": {"time": False}, "y": {"auto": False, "range": (0.0, 360.0)}},
        ({"label": "time to now (s)"}, {"label": "deg"}),
        2.0,
        1,
    ),
    "finished_distribution": _distribution_plot(
        "Error distribution (selected finished run)", "#805ad5", "rgba(128,90,213,0.35)"
    ),
}
