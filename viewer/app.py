"""The viser web app: scene and GUI drawn from a ViewerModel, fed live from Zenoh (viewer.link)
or from a recording (viewer.replay). The thin viser layer: what to show is computed in
viewer.view and viewer.model, this module only puts it on the page.

Threads: Zenoh callbacks only enqueue raw samples; one tick thread decodes them, updates the
model and pushes scene/GUI changes in `server.atomic()` batches; viser's GUI callbacks (Start,
Stop, selections) take the same lock.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from navtest import schema
from navtest.trial import Trial
from viewer import geometry, panels, view
from viewer.model import TrackLayers, ViewerModel, drawable_upto, track_geometry
from viewer.scene import MANY_ROVERS, Scene
from viewer.view import Sample

log = logging.getLogger("navtest.viewer")


def _uplot(gui: Any, spec: view.PlotSpec, visible: bool = True) -> Any:
    """A uPlot panel from a view.PlotSpec, empty until its first data."""
    empty = (np.zeros(spec.points), np.zeros(spec.points))
    return gui.add_uplot(
        empty,
        spec.series,
        title=spec.title,
        scales=spec.scales,
        axes=spec.axes,
        aspect=spec.aspect,
        visible=visible,
    )


#: above this many rovers the GUI shows a fleet table and one detail panel, not a panel each
COMPACT_ROVERS = 12


@dataclass
class ViewerOptions:
    """Display settings."""

    #: the error colour scale spans ±error_limit_m
    error_limit_m: float = 0.3
    #: scene refresh period (s); GUI text and plots refresh at gui_period_s
    tick_s: float = 0.25
    gui_period_s: float = 1.0
    #: a new track node every this many new fixes of a rover (or after settle_s)
    batch_fixes: int = 5
    settle_s: float = 1.0
    #: speed/heading plots show this much history (s) at most this many points
    plot_window_s: float = 300.0
    plot_points: int = 600
    #: marker size (m); 0 = automatic from the trial area
    marker_m: float = 0.0
    #: each rover's track keeps the fixes that arrived in the last trail_s (s) before its
    #: latest, so a viewer watching a week of trials stays bounded (~330 bytes a fix);
    #: 0 = keep every fix
    trail_s: float = 3600.0
    #: how often the tracks are trimmed to trail_s (s)
    trim_period_s: float = 10.0


class _RoverGui:
    """GUI handles of one rover's panel."""

    def __init__(self) -> None:
        self.folder: Any = None
        self.status: Any = None
        self.table: Any = None
        self.start: Any = None
        self.stop: Any = None
        self.last_status = ""
        self.last_table = ""
        self.zoom: Any = None


class ViewerApp:
    """A viser server showing one trial. Feed it with `push()` (raw samples) or `apply()`
    (decoded messages); `tick()` draws; `run_forever()` ticks until `stop()`."""

    def __init__(
        self,
        trial: Trial,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        options: ViewerOptions | None = None,
        send_control: Callable[[str, str], None] | None = None,
        replay_mode: bool = False,
        read_only: bool = False,
    ) -> None:
        import viser

        self.trial = trial
        self.opts = options or ViewerOptions()
        self.model = ViewerModel(trial)
        #: a public screen: no Start/Stop buttons, and nothing is ever published
        self.read_only = read_only
        self.send_control = None if read_only else send_control
        self.replay_mode = replay_mode
        self.lock = threading.RLock()
        self.intake = view.Intake()
        self._stop = threading.Event()
        self._gui: dict[str, _RoverGui] = {}
        self._last_gui = 0.0
        self._last_scene = 0.0
        self._fix_rate = 0.0
        self._rate_t0 = time.monotonic()
        self._rate_n0 = 0
        self._now_ns: int | None = None  # replay clock; None = wall clock
        self._shown_run: tuple[str, int] | None = None
        self._selected: str | None = trial.rovers[0].id if trial.rovers else None
        self._last_flush = 0.0
        self._last_trim = 0.0
        self._known: set[str] = set()
        # at most one new track node per second with many rovers (each holds all rovers' news)
        self._flush_s = 1.0 if len(trial.rovers) > MANY_ROVERS else 0.0
        self.compact = len(trial.rovers) > COMPACT_ROVERS
        base_pos = self._base_guess()
        self.area = geometry.trial_area(trial, np.array([base_pos]))
        span = max(self.area.size)
        self.marker_m = self.opts.marker_m or max(0.4, span / 60.0)
        # tracks simplified to sub-pixel tolerances of this area (each segment drawn costs the
        # browser time every frame; raw fixes at 10 Hz are far denser than the pixels)
        self.layers = TrackLayers(
            "/tracks",
            tolerances_m=geometry.track_tolerances(span, len(trial.rovers) > MANY_ROVERS),
        )
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.url = f"http://{host}:{self.server.get_port()}"
        self.server.gui.configure_theme(control_width="large", dark_mode=False)
        many = len(trial.rovers) > MANY_ROVERS
        static = view.static_scene(trial, self.marker_m, labels_visible=not many)
        self.scene = Scene(self.server, self.area, self.marker_m, static, len(trial.rovers))
        self.scene.draw_base(trial.base.id, base_pos, "from trial file")
        for r in trial.rovers:
            self.scene.add_rover(r.id)
        self.scene.refresh_markers(self.model, self._selected)
        self._build_gui()
        self.server.on_client_connect(self._on_client)

    # ------------------------------------------------------------------ input

    @property
    def inbox(self) -> queue.SimpleQueue[Sample]:
        """Raw samples waiting for the next `drain`."""
        return self.intake.inbox

    @property
    def rejects(self) -> dict[str, int]:
        """Refused samples so far by "<kind>:<reason>"."""
        return self.intake.rejects

    def push(self, key: str, payload: bytes, rx_ns: int | None = None) -> None:
        """Enqueue a raw sample (thread-safe; replays and the history query)."""
        self.intake.push(key, payload, time.time_ns() if rx_ns is None else rx_ns)

    def offer(self, key: str, payload: bytes) -> bool:
        """Enqueue a live sample from a Zenoh callback, refused and counted while the inbox is
        full (view.Intake.offer); returns whether it was taken."""
        return self.intake.offer(key, payload, time.time_ns())

    def apply(self, msg: schema.Message, rx_ns: int) -> None:
        """Apply one decoded message to the model."""
        if isinstance(msg, schema.Fix):
            self.intake.fix_count += 1
        self.model.handle(msg, rx_ns)

    def drain(self, limit: int = 200_000) -> int:
        """Decode and apply queued samples (view.Intake.drain); returns how many."""
        return self.intake.drain(self.model, limit)

    # ------------------------------------------------------------------ scene

    def _base_guess(self) -> tuple[float, float]:
        ant = self.trial.base.antenna
        if ant is None:
            return (0.0, 0.0)
        e, n, _u = self.trial.frame().to_enu([ant.lat_deg], [ant.lon_deg], None)
        return (float(e[0]), float(n[0]))

    def _on_client(self, client: Any) -> None:
        log.info("browser connected (client %s)", client.client_id)

    # ------------------------------------------------------------------ GUI

    def _build_gui(self) -> None:
        gui = self.server.gui
        mode = "replay of a recording" if self.replay_mode else "live over Zenoh"
        if self.read_only:
            mode += " · read-only"
        self._header = gui.add_html(
            f'<div style="font-size:0.9em"><b>navtest · trial {self.trial.name}</b> · {mode}<br>'
            f"metrics use fixes ≥ {self.trial.min_quality}</div>"
        )
        self._summary = gui.add_html("")
        ov = gui.add_button("Overview (whole trial area)")
        ov.on_click(lambda e: self._overview(e.client))
        self.replay_folder = gui.add_folder("Replay", visible=self.replay_mode)
        with gui.add_folder("Legend", expand_by_default=True):
            self._legend = gui.add_html(
                panels.legend_html(
                    self.opts.error_limit_m, self.trial.min_quality, self.area.cell_m
                )
            )
            self._scale = gui.add_number(
                "Colour scale ± (m)",
                initial_value=self.opts.error_limit_m,
                min=0.01,
                max=100.0,
                step=0.01,
            )
            self._scale.on_update(lambda e: self._on_scale(e.client))
        self._rover_folder = gui.add_folder("Rovers")
        self._fleet: Any = None
        self._detail: _RoverGui | None = None
        with self._rover_folder:
            if self.compact:
                # a panel per rover does not scale: one fleet table, one detail panel
                self._fleet = gui.add_html("")
            else:
                for r in self.trial.rovers:
                    self._rover_panel(r.id)
        with gui.add_folder("Selected rover" if self.compact else "Plots (selected rover)"):
            ids = [r.id for r in self.trial.rovers] or ["—"]
            self._select = gui.add_dropdown("Rover", tuple(ids), initial_value=ids[0])
            self._select.on_update(lambda _e: self._on_select())
            if self.compact:
                self._detail = self._detail_panel()
            self._dist_plot = _uplot(gui, view.PLOTS["error_distribution"])
            self._speed_plot = _uplot(gui, view.PLOTS["speed"])
            self._heading_plot = _uplot(gui, view.PLOTS["heading"])
        with gui.add_folder("Finished runs"):
            self._runs_dd = gui.add_dropdown("Run", ("none yet",), initial_value="none yet")
            self._runs_dd.on_update(lambda _e: self._on_run_select())
            self._run_show = gui.add_checkbox("Show its track in the scene", initial_value=True)
            self._run_show.on_update(lambda _e: self._on_run_select())
            self._run_html = gui.add_html(
                '<div style="font-size:0.8em;color:#718096">Runs appear here when the evaluator '
                "publishes their final report.</div>"
            )
            self._run_dist = _uplot(gui, view.PLOTS["finished_distribution"], visible=False)
        self._runs_listed = 0

    def _rover_panel(self, rid: str) -> _RoverGui:
        gui = self.server.gui
        self.scene.add_rover(rid)
        g = self._gui.setdefault(rid, _RoverGui())
        desc = view.rover_desc(self.trial, rid)
        g.folder = gui.add_folder(f"{rid} · {desc}", expand_by_default=len(self.trial.rovers) <= 6)
        with g.folder:
            rv = self.model.rover(rid)
            g.status = gui.add_html(view.status_html(rv, self.now_ns(), self.replay_mode))
            if not self.read_only:
                disabled = self.replay_mode or self.send_control is None
                g.start = gui.add_button(
                    f"Start run {rid}", color="green", icon=None, disabled=disabled
                )
                g.stop = gui.add_button(f"Stop run {rid}", color="red", disabled=disabled)
                g.start.on_click(lambda _e, r=rid: self._control(r, "start"))
                g.stop.on_click(lambda _e, r=rid: self._control(r, "stop"))
            g.zoom = gui.add_button(f"Zoom to {rid}", icon=None)
            g.zoom.on_click(lambda e, r=rid: self._zoom(r, e.client))
            g.table = gui.add_html(view.table_html(rv))
        return g

    def _detail_panel(self) -> _RoverGui:
        """Compact mode: status, Start/Stop, zoom and metric table of the selected rover."""
        gui = self.server.gui
        g = _RoverGui()
        g.status = gui.add_html("")
        disabled = self.replay_mode or self.send_control is None

        def act(action: str) -> None:
            if self._selected is not None:
                self._control(self._selected, action)

        def zoom(client: Any) -> None:
            if self._selected is not None:
                self._zoom(self._selected, client)

        if not self.read_only:
            g.start = gui.add_button("Start run (selected)", color="green", disabled=disabled)
            g.stop = gui.add_button("Stop run (selected)", color="red", disabled=disabled)
            g.start.on_click(lambda _e: act("start"))
            g.stop.on_click(lambda _e: act("stop"))
        g.zoom = gui.add_button("Zoom to selected")
        g.zoom.on_click(lambda e: zoom(e.client))
        g.table = gui.add_html("")
        return g

    def _zoom(self, rid: str, client: Any) -> None:
        """Move the clicking browser's camera over a rover's planned path (or its track)."""
        if client is None:
            return
        with self.lock:
            target = view.zoom_target(self.trial, rid, self.model.rover(rid).track)
        if target is not None:
            self._aim(client, *target)

    @staticmethod
    def _aim(
        client: Any, position: tuple[float, float, float], look_at: tuple[float, float, float]
    ) -> None:
        """Point one browser's camera (z up, so north stays up the screen)."""
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = position
            client.camera.look_at = look_at

    def _overview(self, client: Any) -> None:
        if client is None:
            return
        cam = self.server.initial_camera
        p, la = cam.position, cam.look_at
        self._aim(
            client,
            (float(p[0]), float(p[1]), float(p[2])),
            (float(la[0]), float(la[1]), float(la[2])),
        )

    def _control(self, rid: str, action: str) -> None:
        if self.read_only or self.send_control is None:
            # a read-only screen has no buttons; a forged GUI event still publishes nothing
            log.warning("ignored a run %s for %s: this viewer cannot control runs", action, rid)
            return
        try:
            self.send_control(rid, action)
        except Exception as e:  # the network may be gone; say so, keep running
            log.error("could not send %s for %s: %s", action, rid, e)
            return
        log.info("sent run %s for rover %s", action, rid)
        with self.lock:
            self.model.rover(rid).pending = (action, time.time_ns())
            self._refresh_rover_gui(rid, force=True)

    def _on_scale(self, client: Any) -> None:
        if client is None:
            return
        v = float(self._scale.value)
        if not (v > 0 and math.isfinite(v)):
            return
        with self.lock:
            self.opts.error_limit_m = v
            self._legend.content = panels.legend_html(v, self.trial.min_quality, self.area.cell_m)
        self.rebuild_tracks()  # recolour every track once at the new scale

    def _on_select(self) -> None:
        with self.lock:
            v = str(self._select.value)
            self._selected = v if v in self.model.rovers else None
            if self.compact and self._selected is not None:
                self._refresh_rover_gui(self._selected, force=True)
            self._refresh_plots()

    def _on_run_select(self) -> None:
        with self.lock:
            self._show_finished(str(self._runs_dd.value))

    # ------------------------------------------------------------------ refresh

    def now_ns(self) -> int:
        """Current time: the replay clock in replay mode, else the wall clock (ns)."""
        return self._now_ns if self._now_ns is not None else time.time_ns()

    def set_clock(self, t_ns: int | None) -> None:
        """Drive the display clock (replay); None returns to the wall clock."""
        self._now_ns = t_ns

    def tick(self) -> None:
        """Drain the inbox, then push scene changes (and GUI text when due) in one batch."""
        self.drain()
        with self.lock, self.server.atomic():
            t = time.monotonic()
            # every scene change makes each browser re-render the 3D view; with many rovers
            # the scene is refreshed at half the rate (a render costs ~0.1 s in software WebGL)
            period = self.opts.tick_s * (2.0 if len(self.model.rovers) > MANY_ROVERS else 1.0)
            if t - self._last_scene >= period * 0.95:
                self._last_scene = t
                self._refresh_scene()
            if t - self._last_gui >= self.opts.gui_period_s:
                self._last_gui = t
                dt = t - self._rate_t0
                if dt > 0:
                    self._fix_rate = (self.intake.fix_count - self._rate_n0) / dt
                self._rate_t0, self._rate_n0 = t, self.intake.fix_count
                self._refresh_gui()

    def _trim(self) -> None:
        """Forget fixes older than the trail (ViewerOptions.trail_s) and their scene nodes."""
        t = time.monotonic()
        if self.opts.trail_s <= 0 or t - self._last_trim < self.opts.trim_period_s:
            return
        self._last_trim = t
        ops = []
        for rid, k in self.model.trim(self.opts.trail_s).items():
            ops += self.layers.shift(rid, k)
        if ops:
            self.scene.apply_ops(ops)

    def _refresh_scene(self) -> None:
        self._trim()
        now = self.now_ns()
        upto: dict[str, int] = {}
        newest_rx = 0
        for rid, rv in list(self.model.rovers.items()):
            if rid not in self._known:
                self._known.add(rid)
                if not self.compact and (rid not in self._gui or self._gui[rid].folder is None):
                    with self._rover_folder:
                        self._rover_panel(rid)
                if rid not in self._select.options:
                    self._select.options = tuple(self.model.rovers)
            tr = rv.track
            upto[rid] = drawable_upto(tr, now, self.opts.settle_s)
            if len(tr):
                newest_rx = max(newest_rx, int(tr.rx_ns.view[-1]))
        if time.monotonic() - self._last_flush >= self._flush_s:
            tracks = {rid: rv.track for rid, rv in self.model.rovers.items()}
            n_rov = max(1, len(tracks))
            ops = self.layers.update(
                tracks,
                upto,
                self.model.min_rank,
                self.opts.error_limit_m,
                min_new=self.opts.batch_fixes * n_rov,
            )
            if not ops and (now - newest_rx) / 1e9 > self.opts.settle_s:
                # traffic has stopped: draw the last few fixes too
                ops = self.layers.update(tracks, upto, self.model.min_rank, self.opts.error_limit_m)
            if ops:
                self._last_flush = time.monotonic()
            self.scene.apply_ops(ops)
        self.scene.refresh_markers(self.model, self._selected)
        self.scene.move_bases(self.model)

    def _refresh_rover_gui(self, rid: str, force: bool = False) -> None:
        rv = self.model.rovers[rid]
        self.scene.set_rover_text(rid, view.marker_label(rid, rv))
        panel = self._gui.get(rid)
        if self.compact:
            panel = self._detail if rid == self._selected else None
        if panel is None or panel.status is None:
            return
        g = panel
        now = self.now_ns()
        s = (
            view.detail_status_html(rid, rv, now, self.replay_mode)
            if self.compact
            else view.status_html(rv, now, self.replay_mode)
        )
        if force or s != g.last_status:
            g.last_status = s
            g.status.content = s
        t = view.table_html(rv)
        if force or t != g.last_table:
            g.last_table = t
            g.table.content = t

    def _refresh_gui(self) -> None:
        for rid in self.model.rovers:
            self._refresh_rover_gui(rid)
        now = self.now_ns()
        if self._fleet is not None:
            self._fleet.content = view.fleet_html(self.model, now, self.replay_mode)
        badges, base_links = [], []
        for bid, bv in self.model.bases.items():
            badge, txt = view.base_state(bv, now, bid)
            badges.append(badge)
            base_links.append(view.base_links_html(bv, bid))
            self.scene.set_base_text(bid, txt)
        if not self.model.bases:
            badges.append(panels.badge("base: not heard", panels.GREY))
        self._summary.content = view.summary_html(
            badges,
            view.live_rovers(self.model, now),
            len(self.model.rovers),
            self._fix_rate,
            sum(self.rejects.values()),
            self.layers.segment_count(),
            self.layers.node_count(),
            tuple(base_links),
        )
        self._refresh_plots()
        if len(self.model.finals) != self._runs_listed:
            self._runs_listed = len(self.model.finals)
            opts = view.run_labels(self.model.finals)
            cur = str(self._runs_dd.value)
            self._runs_dd.options = opts
            self._runs_dd.value = cur if cur in opts else opts[0]  # type: ignore[misc]
            self._show_finished(str(self._runs_dd.value))

    def _refresh_plots(self) -> None:
        rid = self._selected
        if rid is None or rid not in self.model.rovers:
            return
        rv = self.model.rovers[rid]
        live = rv.live
        d = panels.distribution_series(
            live.metrics.get("distribution") if live is not None else None
        )
        if d is not None:
            self._dist_plot.data = d
        ps = view.plot_series(rv.track, self.opts.plot_window_s, self.opts.plot_points)
        if ps.speed is not None:
            self._speed_plot.data = ps.speed
        if ps.heading is not None:
            self._heading_plot.data = ps.heading

    def _show_finished(self, label: str) -> None:
        self.scene.clear_finished()
        picked = view.parse_run_label(label)
        if picked is None or picked[0] not in self.model.rovers:
            return
        rid, run = picked
        ri = self.model.rovers[rid].runs.get(run)
        if ri is None or ri.report is None:
            return
        self._shown_run = (rid, run)
        rep = ri.report
        self._run_html.content = panels.metric_table_html(rep, f"{rid} · run {run} (final report)")
        d = panels.distribution_series(rep.get("distribution"))
        if d is not None:
            self._run_dist.data = d
        self._run_dist.visible = d is not None
        rng = self.model.run_fix_range(rid, run)
        if not self._run_show.value or rng is None:
            return
        tr = self.model.rovers[rid].track
        i0, i1 = rng
        tol = self.layers.tolerances_m[1]
        seg = track_geometry(
            tr, i0 + 1, i1, tol, self.model.min_rank, self.opts.error_limit_m, 0.05
        )
        start = (float(tr.east_m.view[i0]), float(tr.north_m.view[i0]))
        self.scene.show_finished(seg, start, f"{rid} run {run} (finished)")

    # ------------------------------------------------------------------ replay support

    def reset_model(self) -> None:
        """Forget everything heard (a replay scrubbed backwards) and clear the tracks."""
        with self.lock, self.server.atomic():
            self.scene.apply_ops(self.layers.reset())
            self.model = ViewerModel(self.trial)
            self.scene.reset()
            self._runs_listed = -1

    def rebuild_tracks(self) -> None:
        """Redraw every track as one coarse node (after a jump of the replay clock or a new
        colour scale)."""
        with self.lock, self.server.atomic():
            tracks = {rid: rv.track for rid, rv in self.model.rovers.items()}
            self.scene.apply_ops(
                self.layers.rebuild(tracks, self.model.min_rank, self.opts.error_limit_m)
            )

    # ------------------------------------------------------------------ lifecycle

    def run_forever(self, step: Callable[[], None] | None = None) -> None:
        """Tick until stop() (step runs before each tick, e.g. the replay clock)."""
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                if step is not None:
                    step()
                self.tick()
            except Exception:
                log.exception("viewer tick failed; going on")
            self._stop.wait(max(0.0, self.opts.tick_s - (time.monotonic() - t0)))

    def stop(self) -> None:
        """Stop ticking and close the web server."""
        self._stop.set()
        self.server.stop()
