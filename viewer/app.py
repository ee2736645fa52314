"""The viser web app: scene and GUI drawn from a ViewerModel, fed live from Zenoh or from a
recording. I/O edge of the viewer (viser server, Zenoh subscriber, control publisher).

Threads: Zenoh callbacks only enqueue raw samples; one tick thread decodes them, updates the
model and pushes scene/GUI changes in `server.atomic()` batches; viser's GUI callbacks (Start,
Stop, selections) take the same lock.
"""

from __future__ import annotations

import html
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from navtest import keys, schema
from navtest.errors import SchemaError
from navtest.quality import RANK_BY_NAME
from navtest.trial import CirclePath, LinePath, PolygonPath, PolylinePath, SinePath, Trial
from viewer import geometry, panels
from viewer.model import (
    RoverView,
    TrackLayers,
    ViewerModel,
    drawable_upto,
    solution_name,
    track_geometry,
)

log = logging.getLogger("navtest.viewer")

#: a raw sample: (key expression, payload bytes, receipt time ns)
Sample = tuple[str, bytes, int]

_ARROW_VERTS = np.array(
    [[0.9, 0.0, 0.0], [-0.5, 0.5, 0.0], [-0.25, 0.0, 0.0], [-0.5, -0.5, 0.0]],
    dtype=np.float32,
)
_ARROW_FACES = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)

#: above this many rovers, track nodes are flushed once a second and labels move at 1 Hz
MANY_ROVERS = 20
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
        self.label: Any = None
        self.zoom: Any = None
        self.last_label = ""
        self.marker_pose: tuple[float, float, float] | None = None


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
        self.inbox: queue.SimpleQueue[Sample] = queue.SimpleQueue()
        self.rejects: dict[str, int] = {}
        self._stop = threading.Event()
        self._gui: dict[str, _RoverGui] = {}
        self._last_gui = 0.0
        self._last_scene = 0.0
        self._fix_count = 0
        self._fix_rate = 0.0
        self._rate_t0 = time.monotonic()
        self._rate_n0 = 0
        self._now_ns: int | None = None  # replay clock; None = wall clock
        self._shown_run: tuple[str, int] | None = None
        self._selected: str | None = trial.rovers[0].id if trial.rovers else None
        self._markers: Any = None
        self._marker_state: tuple[Any, ...] | None = None
        self._last_labels = 0.0
        self._last_flush = 0.0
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
        self.server.scene.set_up_direction("+z")
        # A map seen from above needs no shadows: viser's default lights cast cascaded
        # shadows (three extra passes over the whole scene per frame) and light with an HDRI
        # environment map; in a browser without a GPU each frame then costs ~0.15 s.
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.server.scene.configure_environment_map(hdri=None)
        self._setup_camera()
        self._build_static_scene(base_pos)
        self._build_gui()
        self.server.on_client_connect(self._on_client)

    # ------------------------------------------------------------------ input

    def push(self, key: str, payload: bytes, rx_ns: int | None = None) -> None:
        """Enqueue a raw sample (thread-safe; called from Zenoh callbacks)."""
        self.inbox.put((key, payload, time.time_ns() if rx_ns is None else rx_ns))

    def _reject(self, key: str, reason: str, detail: str) -> None:
        kind = key.split("/")[2] if key.count("/") >= 3 else "?"
        k = f"{kind}:{reason}"
        n = self.rejects.get(k, 0) + 1
        self.rejects[k] = n
        if n == 1 or n % 1000 == 0:
            log.warning("rejected message on %s (%s, %d so far): %s", key, reason, n, detail)

    def apply(self, msg: schema.Message, rx_ns: int) -> None:
        """Apply one decoded message to the model."""
        if isinstance(msg, schema.Fix):
            self._fix_count += 1
        self.model.handle(msg, rx_ns)

    def drain(self, limit: int = 200_000) -> int:
        """Decode and apply queued samples; bad ones are counted per reason and skipped.
        Consecutive fixes of a rover are converted to ENU in one batch (one pyproj call per
        rover per drain, not per fix); any other message first flushes the pending fixes so
        the order of fixes and the errors that refer to them is kept."""
        n = 0
        pending: dict[str, tuple[list[schema.Fix], int]] = {}

        def flush() -> None:
            for rid, (fixes, rx) in pending.items():
                self._fix_count += len(fixes)
                try:
                    self.model.add_fixes(rid, fixes, rx)
                except Exception as e:  # a bug for one batch must not stop the viewer
                    self._reject(f"navtest/-/rover/{rid}/fix", "apply_failed", repr(e))
                    log.exception("applying fixes of %s failed", rid)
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
                self._reject(key, e.reason, str(e))
                continue
            rid = getattr(msg, "rover", None)
            if isinstance(rid, str) and f"/{rid}/" not in key + "/":
                self._reject(key, "rover_mismatch", f"message for rover {rid!r} on {key}")
                continue
            if isinstance(msg, schema.Fix):
                lst = pending.setdefault(msg.rover, ([], rx))[0]
                lst.append(msg)
                pending[msg.rover] = (lst, rx)
                continue
            flush()
            try:
                self.model.handle(msg, rx)
            except Exception as e:  # a bug for one message must not stop the viewer
                self._reject(key, "apply_failed", repr(e))
                log.exception("applying %s from %s failed", msg.TYPE, key)
        flush()
        return n

    # ------------------------------------------------------------------ scene

    def _base_guess(self) -> tuple[float, float]:
        ant = self.trial.base.antenna
        if ant is None:
            return (0.0, 0.0)
        e, n, _u = self.trial.frame().to_enu([ant.lat_deg], [ant.lon_deg], None)
        return (float(e[0]), float(n[0]))

    def _setup_camera(self) -> None:
        cx, cy = self.area.center
        span = max(self.area.size)
        cam = self.server.initial_camera
        cam.position = (cx, cy - 0.42 * span, 0.62 * span)
        cam.look_at = (cx, cy, 0.0)
        cam.up = (0.0, 0.0, 1.0)
        cam.far = max(1000.0, span * 20.0)

    def _on_client(self, client: Any) -> None:
        log.info("browser connected (client %s)", client.client_id)

    def _build_static_scene(self, base_pos: tuple[float, float]) -> None:
        sc = self.server.scene
        a = self.area
        w, h = a.size
        cx, cy = a.center
        sc.add_grid(
            "/ground",
            width=w,
            height=h,
            plane="xy",
            cell_size=a.cell_m,
            section_size=a.cell_m * 5,
            cell_color=(70, 80, 95),
            section_color=(115, 128, 148),
            plane_color=geometry.GROUND_RGB,
            plane_opacity=1.0,
            position=(cx, cy, -0.01),
            shadow_opacity=0.0,
            # the default fades the grid out 100 m from the camera: keep the whole area solid
            fade_distance=max(w, h) * 20.0,
            fade_strength=0.0,
            fade_from="origin",
        )
        # axis arrows at the SW corner: east (x) and north (y), one grid section long
        L = a.cell_m * 5
        o = (a.min_e + a.cell_m, a.min_n + a.cell_m)
        axes = np.array(
            [
                [[o[0], o[1], 0.02], [o[0] + L, o[1], 0.02]],
                [[o[0], o[1], 0.02], [o[0], o[1] + L, 0.02]],
            ],
            dtype=np.float32,
        )
        sc.add_line_segments(
            "/axes/lines",
            axes,
            np.array([[[230, 80, 80]] * 2, [[80, 200, 110]] * 2], dtype=np.uint8),
            thickness=3.0,
            thickness_units="screen",
        )
        sc.add_label(
            "/axes/E", f"E ({L:g} m)", position=(o[0] + L, o[1], 0.05), anchor="center-left"
        )
        sc.add_label(
            "/axes/N", f"N ({L:g} m)", position=(o[0], o[1] + L, 0.05), anchor="bottom-center"
        )
        many = len(self.trial.rovers) > MANY_ROVERS
        # Every planned path, start chevron, capture ring and target cross goes into one of
        # two line nodes (by line width), whatever the number of rovers: each scene node is a
        # draw call per frame, and with 100 rovers a node per path made every frame of a
        # GPU-less browser several times slower.
        thin: list[npt.NDArray[np.float32]] = []  # paths, capture rings (1.5 px)
        bold: list[npt.NDArray[np.float32]] = []  # start chevrons, target crosses (2 px)
        for r in self.trial.rovers:
            base = f"/planned/{r.id}"
            if r.path is not None:
                pts = geometry.planned_points(r.path)
                thin.append(geometry.dashed_segments(pts, self.marker_m * 0.6, 0.01))
                (sx, sy), ang = geometry.path_start_and_heading(r.path)
                bold.append(self._chevron(sx, sy, ang))
                sc.add_label(
                    f"{base}/label",
                    f"{r.id} {_path_desc(r.path)}",
                    position=(sx, sy, 0.05),
                    anchor="top-left",
                    font_screen_scale=0.7,
                    # labels are DOM elements: hundreds of them cost the browser its frame rate
                    visible=not many,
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
                sc.add_label(
                    f"{base}/label",
                    f"{r.id} target (capture r={c:g} m)",
                    position=(tx - c, ty, 0.05),
                    anchor="center-right",
                    font_screen_scale=0.8,
                    visible=not many,
                )
        for name, parts, width in (("/planned/paths", thin, 1.5), ("/planned/marks", bold, 2.0)):
            if parts:
                sc.add_line_segments(
                    name,
                    np.concatenate(parts),
                    geometry.PLANNED_RGB,
                    thickness=width,
                    thickness_units="screen",
                )
        self._base_nodes: dict[str, tuple[Any, Any]] = {}
        self._draw_base(self.trial.base.id, base_pos, "from trial file")
        for r in self.trial.rovers:
            self._rover_marker(r.id)
        self._refresh_markers()

    def _chevron(self, x: float, y: float, ang: float) -> npt.NDArray[np.float32]:
        """Segments (3, 2, 3) of a start chevron at (x, y) pointing along `ang` (rad from
        east), sized to the markers."""
        s = self.marker_m * 1.2
        tip = (x + s * math.cos(ang), y + s * math.sin(ang))
        l1 = (x + 0.5 * s * math.cos(ang + 2.5), y + 0.5 * s * math.sin(ang + 2.5))
        l2 = (x + 0.5 * s * math.cos(ang - 2.5), y + 0.5 * s * math.sin(ang - 2.5))
        seg = np.array(
            [
                [[*l1, 0.01], [*tip, 0.01]],
                [[*l2, 0.01], [*tip, 0.01]],
                [[x, y, 0.01], [*tip, 0.01]],
            ],
            dtype=np.float32,
        )
        return seg

    def _draw_base(self, bid: str, pos: tuple[float, float], state: str) -> None:
        sc = self.server.scene
        s = self.marker_m
        node = sc.add_icosphere(
            f"/bases/{bid}/mast",
            radius=s * 0.5,
            color=(90, 170, 255),
            position=(pos[0], pos[1], s * 0.5),
        )
        label = sc.add_label(
            f"/bases/{bid}/label",
            f"base {bid} · {state}",
            position=(pos[0], pos[1], s * 1.2),
            anchor="bottom-center",
        )
        self._base_nodes[bid] = (node, label)

    def _rover_marker(self, rid: str) -> _RoverGui:
        """The rover's GUI record and its label node (markers are one batched mesh)."""
        g = self._gui.get(rid)
        if g is None:
            g = self._gui[rid] = _RoverGui()
        if g.label is None:
            g.label = self.server.scene.add_label(
                f"/rover_labels/{rid}",
                rid,
                position=(0.0, 0.0, 0.1),
                anchor="bottom-left",
                visible=False,
            )
        return g

    def _refresh_markers(self) -> None:
        """Every rover's arrow (position, heading, solution colour) in one batched mesh: one
        message per tick for any number of rovers; rovers without a fix get scale 0."""
        ids = list(self.model.rovers)
        n = len(ids)
        pos = np.zeros((n, 3), dtype=np.float32)
        wxyz = np.zeros((n, 4), dtype=np.float32)
        wxyz[:, 0] = 1.0
        rgb = np.zeros((n, 3), dtype=np.uint8)
        scale = np.zeros(n, dtype=np.float32)
        for k, rid in enumerate(ids):
            rv = self.model.rovers[rid]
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
        state = (tuple(ids), pos.tobytes(), wxyz.tobytes(), rgb.tobytes(), scale.tobytes())
        if state == self._marker_state:
            return
        if self._markers is None or self._marker_state is None or self._marker_state[0] != state[0]:
            if self._markers is not None:
                self._markers.remove()
            self._markers = self.server.scene.add_batched_meshes_simple(
                "/rovers/markers",
                _ARROW_VERTS * self.marker_m,
                _ARROW_FACES,
                batched_wxyzs=wxyz,
                batched_positions=pos,
                batched_scales=scale,
                batched_colors=rgb,
                side="double",
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
            )
        else:
            self._markers.batched_positions = pos
            self._markers.batched_wxyzs = wxyz
            self._markers.batched_colors = rgb
            self._markers.batched_scales = scale
        self._marker_state = state
        # labels follow (throttled when there are many rovers: each is its own node)
        t = time.monotonic()
        if n > MANY_ROVERS and t - self._last_labels < 1.0:
            return
        self._last_labels = t
        for k, rid in enumerate(ids):
            if scale[k] == 0:
                continue
            g = self._rover_marker(rid)
            # with many rovers only the selected one is labelled (the fleet table lists all)
            show = n <= MANY_ROVERS or rid == self._selected
            p = (float(pos[k, 0]), float(pos[k, 1]))
            if not show:
                if g.label.visible:
                    g.label.visible = False
                continue
            if (
                g.marker_pose is None
                or not g.label.visible
                or math.dist(p, g.marker_pose[:2]) > self.marker_m * 0.3
            ):
                g.marker_pose = (p[0], p[1], 0.0)
                g.label.position = (p[0], p[1], 0.1)
                g.label.visible = True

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
            self._dist_plot = gui.add_uplot(
                (np.zeros(2), np.zeros(2)),
                (
                    {"label": "error e (m)"},
                    {
                        "label": "probability",
                        "stroke": "#3182ce",
                        "fill": "rgba(49,130,206,0.35)",
                        "width": 1.5,
                    },
                ),
                title="Error distribution (current run)",
                scales={"x": {"time": False}},
                axes=({"label": "signed error e (m)"}, {"label": "probability"}),
                aspect=1.6,
            )
            self._speed_plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1)),
                (
                    {"label": "t (s)"},
                    {"label": "speed (km/h)", "stroke": "#2f855a", "width": 1.5},
                ),
                title="Speed over ground (receiver)",
                scales={"x": {"time": False}},
                axes=({"label": "time to now (s)"}, {"label": "km/h"}),
                aspect=2.0,
            )
            self._heading_plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1)),
                (
                    {"label": "t (s)"},
                    {
                        "label": "heading (deg)",
                        "stroke": "#b7791f",
                        "width": 0,
                        "points": {"show": True, "size": 3},
                    },
                ),
                title="Heading (course over ground, 0 = north)",
                scales={"x": {"time": False}, "y": {"auto": False, "range": (0.0, 360.0)}},
                axes=({"label": "time to now (s)"}, {"label": "deg"}),
                aspect=2.0,
            )
        with gui.add_folder("Finished runs"):
            self._runs_dd = gui.add_dropdown("Run", ("none yet",), initial_value="none yet")
            self._runs_dd.on_update(lambda _e: self._on_run_select())
            self._run_show = gui.add_checkbox("Show its track in the scene", initial_value=True)
            self._run_show.on_update(lambda _e: self._on_run_select())
            self._run_html = gui.add_html(
                '<div style="font-size:0.8em;color:#718096">Runs appear here when the evaluator '
                "publishes their final report.</div>"
            )
            self._run_dist = gui.add_uplot(
                (np.zeros(2), np.zeros(2)),
                (
                    {"label": "error e (m)"},
                    {
                        "label": "probability",
                        "stroke": "#805ad5",
                        "fill": "rgba(128,90,213,0.35)",
                        "width": 1.5,
                    },
                ),
                title="Error distribution (selected finished run)",
                scales={"x": {"time": False}},
                axes=({"label": "signed error e (m)"}, {"label": "probability"}),
                aspect=1.6,
                visible=False,
            )
        self._runs_listed = 0

    def _rover_panel(self, rid: str) -> _RoverGui:
        gui = self.server.gui
        g = self._rover_marker(rid)
        spec = self.trial.rover(rid)
        desc = (
            "not in trial"
            if spec is None
            else (_path_desc(spec.path) if spec.path is not None else "static target")
        )
        g.folder = gui.add_folder(f"{rid} · {desc}", expand_by_default=len(self.trial.rovers) <= 6)
        with g.folder:
            g.status = gui.add_html(self._status_html(self.model.rover(rid)))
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
            g.table = gui.add_html(self._table_html(self.model.rover(rid)))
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
        spec = self.trial.rover(rid)
        pts: np.ndarray | None = None
        if spec is not None and spec.path is not None:
            pts = geometry.planned_points(spec.path)
        elif spec is not None and spec.static is not None:
            c = spec.static.capture_radius_m * 3
            t = np.asarray(spec.static.target_m)
            pts = np.array([t - c, t + c])
        else:
            with self.lock:
                tr = self.model.rover(rid).track
                if len(tr):
                    pts = np.column_stack([tr.east_m.view[-200:], tr.north_m.view[-200:]])
        if pts is None or not len(pts):
            return
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        cx, cy = (lo + hi) / 2
        span = float(max(hi[0] - lo[0], hi[1] - lo[1], 2.0)) * 1.3
        self._aim(
            client, (float(cx), float(cy) - 0.4 * span, 0.9 * span), (float(cx), float(cy), 0.0)
        )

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
                    self._fix_rate = (self._fix_count - self._rate_n0) / dt
                self._rate_t0, self._rate_n0 = t, self._fix_count
                self._refresh_gui()

    def _refresh_scene(self) -> None:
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
            self._apply_ops(ops)
        self._refresh_markers()
        for bid, bv in self.model.bases.items():
            if bv.east_m is not None and bv.north_m is not None:
                node, label = self._base_nodes.get(bid, (None, None))
                if node is None:
                    self._draw_base(bid, (bv.east_m, bv.north_m), "")
                    node, label = self._base_nodes[bid]
                s = self.marker_m
                p = (bv.east_m, bv.north_m, s * 0.5)
                if tuple(node.position) != p:
                    node.position = p
                    label.position = (bv.east_m, bv.north_m, s * 1.2)

    def _apply_ops(self, ops: list[Any]) -> None:
        sc = self.server.scene
        for op in ops:
            if op.op == "add":
                sc.add_line_segments(
                    op.name, op.points, op.colors, thickness=5.0, thickness_units="screen"
                )
            else:
                sc.remove_by_name(op.name)

    def _status_html(self, rv: RoverView) -> str:
        f = rv.last_fix
        now = self.now_ns()
        corr = f.corr_age_s if f is not None else None
        if corr is None and rv.status is not None:
            corr = rv.status.corr_age_s
        fix_age = None if rv.last_fix_rx_ns is None else (now - rv.last_fix_rx_ns) / 1e9
        live = rv.live
        pending = None
        if rv.pending is not None:
            pending = rv.pending[0]
            if (now - rv.pending[1]) / 1e9 > 10 and not self.replay_mode:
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
            evaluator_age_s=None if rv.live_rx_ns is None else (now - rv.live_rx_ns) / 1e9,
            replay=self.replay_mode,
        )

    def _table_html(self, rv: RoverView) -> str:
        live = rv.live
        if live is None:
            return '<div style="font-size:0.8em;color:#718096">no live metrics yet (evaluator not heard)</div>'
        err = "" if live.error_m is None else f" · e now {live.error_m:+.3f} m"
        title = f"Run {live.run} ({live.state}){err}"
        return panels.metric_table_html(live.metrics, title)

    def _refresh_rover_gui(self, rid: str, force: bool = False) -> None:
        rv = self.model.rovers[rid]
        g = self._rover_marker(rid)
        f = rv.last_fix
        sol = solution_name(f.quality if f is not None else None)
        lab = f"{rid} {panels.SOLUTION_SHORT[sol]}"
        if rv.live is not None and rv.live.error_m is not None:
            lab += f" {rv.live.error_m:+.2f} m"
        if lab != g.last_label:
            g.last_label = lab
            g.label.text = lab
        panel: _RoverGui | None = g
        if self.compact:
            panel = self._detail if rid == self._selected else None
        if panel is None or panel.status is None:
            return
        g = panel
        s = self._status_html(rv)
        if self.compact:
            s = f"<b>{html.escape(rid)}</b> " + s
        if force or s != g.last_status:
            g.last_status = s
            g.status.content = s
        t = self._table_html(rv)
        if force or t != g.last_table:
            g.last_table = t
            g.table.content = t

    def _fleet_html(self) -> str:
        now = self.now_ns()
        rows = []
        for rid, rv in self.model.rovers.items():
            f = rv.last_fix
            live = rv.live
            corr = f.corr_age_s if f is not None else None
            fix_age = None if rv.last_fix_rx_ns is None else (now - rv.last_fix_rx_ns) / 1e9
            em = live.metrics.get("error_m") if live is not None else None
            rows.append(
                panels.FleetRow(
                    rover=rid,
                    solution=solution_name(f.quality if f is not None else None),
                    corr_age_s=corr,
                    fix_age_s=fix_age,
                    run_state=live.state if live is not None else None,
                    run=live.run if live is not None else None,
                    error_now_m=live.error_m if live is not None else None,
                    max_abs_m=em.get("max") if isinstance(em, dict) else None,
                    mean_abs_m=em.get("mean_abs") if isinstance(em, dict) else None,
                )
            )
        return panels.fleet_html(rows, replay=self.replay_mode)

    def _refresh_gui(self) -> None:
        for rid in self.model.rovers:
            self._refresh_rover_gui(rid)
        if self._fleet is not None:
            self._fleet.content = self._fleet_html()
        now = self.now_ns()
        live_n = sum(
            1
            for rv in self.model.rovers.values()
            if rv.last_fix_rx_ns is not None
            and (now - rv.last_fix_rx_ns) / 1e9 <= panels.FIX_SILENT_S
        )
        bases = []
        for bid, bv in self.model.bases.items():
            st = bv.status
            age = None if bv.rx_ns is None else (now - bv.rx_ns) / 1e9
            if st is None or age is None or age > 5.0:
                bases.append(panels.badge(f"base {bid}: silent", panels.RED))
                txt = "silent"
            elif st.outage:
                bases.append(panels.badge(f"base {bid}: outage", panels.RED))
                txt = "OUTAGE (corrections held back)"
            else:
                col = {"connected": panels.GREEN, "sim": panels.GREEN}.get(st.state, panels.AMBER)
                col = panels.RED if st.state == "stopped" else col
                bases.append(panels.badge(f"base {bid}: {st.state}", col))
                txt = f"{st.state} · {st.bytes_per_s / 1000:.1f} kB/s"
            _node, label = self._base_nodes.get(bid, (None, None))
            if label is not None:
                label.text = f"base {bid} · {txt}"
        if not self.model.bases:
            bases.append(panels.badge("base: not heard", panels.GREY))
        rej = sum(self.rejects.values())
        rej_txt = (
            "" if not rej else f' · <span style="color:{panels.RED}">{rej} bad messages</span>'
        )
        self._summary.content = (
            f'<div style="font-size:0.85em;line-height:1.8">{" ".join(bases)}<br>'
            f"{live_n}/{len(self.model.rovers)} rovers live · {self._fix_rate:.0f} fixes/s{rej_txt}"
            # what the browser draws for the tracks (its cost per frame grows with this)
            f'<br><span style="color:{panels.GREY}">tracks: '
            f"{self.layers.segment_count()} segments in {self.layers.node_count()} nodes"
            "</span></div>"
        )
        self._refresh_plots()
        if len(self.model.finals) != self._runs_listed:
            self._runs_listed = len(self.model.finals)
            opts = tuple(f"{r} · run {n}" for r, n in reversed(self.model.finals)) or ("none yet",)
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
        tr = rv.track
        n = len(tr)
        if n < 2:
            return
        t = tr.t_ns.view
        t_last = int(t.max())
        sel = np.flatnonzero(t >= t_last - int(self.opts.plot_window_s * 1e9))
        order = sel[np.argsort(t[sel], kind="stable")]
        if order.size > self.opts.plot_points:
            order = order[np.linspace(0, order.size - 1, self.opts.plot_points).astype(np.intp)]
        x = (t[order] - t_last) / 1e9
        sp = tr.speed_mps.view[order] * 3.6
        ok = np.isfinite(sp)
        if ok.sum() >= 2:
            self._speed_plot.data = (x[ok], sp[ok])
        hd = tr.course_deg.view[order]
        ok = np.isfinite(hd)
        if ok.sum() >= 2:
            self._heading_plot.data = (x[ok], hd[ok] % 360.0)

    def _show_finished(self, label: str) -> None:
        sc = self.server.scene
        sc.remove_by_name("/finished")
        rid, _sep, rest = label.partition(" · run ")
        if not rest.isdigit() or rid not in self.model.rovers:
            return
        run = int(rest)
        ri = self.model.rovers[rid].runs.get(run)
        if ri is None or ri.report is None:
            return
        self._shown_run = (rid, run)
        rep = ri.report
        self._run_html.content = panels.metric_table_html(rep, f"{rid} · run {run} (final report)")
        d = panels.distribution_series(rep.get("distribution"))
        if d is not None:
            self._run_dist.data = d
            self._run_dist.visible = True
        else:
            self._run_dist.visible = False
        if not self._run_show.value:
            return
        rng = self.model.run_fix_range(rid, run)
        if rng is None:
            return
        tr = self.model.rovers[rid].track
        i0, i1 = rng
        # one node, drawn thicker above the live track
        g = track_geometry(
            tr,
            i0 + 1,
            i1,
            self.layers.tolerances_m[1],
            self.model.min_rank,
            self.opts.error_limit_m,
            0.05,
        )
        if g is not None:
            sc.add_line_segments(
                "/finished/track", g[0], g[1], thickness=7.0, thickness_units="screen"
            )
            e0 = float(tr.east_m.view[i0])
            n0 = float(tr.north_m.view[i0])
            sc.add_label(
                "/finished/label",
                f"{rid} run {run} (finished)",
                position=(e0, n0, 0.2),
                anchor="bottom-right",
            )

    # ------------------------------------------------------------------ replay support

    def reset_model(self) -> None:
        """Forget everything heard (a replay scrubbed backwards) and clear the tracks."""
        with self.lock, self.server.atomic():
            self._apply_ops(self.layers.reset())
            self.server.scene.remove_by_name("/finished")
            self.model = ViewerModel(self.trial)
            for g in self._gui.values():
                g.marker_pose = None
                if g.label is not None:
                    g.label.visible = False
            self._marker_state = None
            if self._markers is not None:
                self._markers.remove()
                self._markers = None
            self._runs_listed = -1

    def rebuild_tracks(self) -> None:
        """Redraw every track as one coarse node (after a jump of the replay clock or a new
        colour scale)."""
        with self.lock, self.server.atomic():
            tracks = {rid: rv.track for rid, rv in self.model.rovers.items()}
            self._apply_ops(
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


def _path_desc(path: Any) -> str:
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


# ---------------------------------------------------------------------- Zenoh edge


def subscribe(app: ViewerApp, session: Any, trial: str) -> list[Any]:
    """Subscribe the app to everything it shows of a trial (not the corrections: bulky and
    not drawn). Returns the subscribers (keep them alive)."""
    subs = []
    for key in (
        keys.rover_fix(trial),
        keys.rover_status(trial),
        keys.base_status(trial),
        keys.eval_live(trial),
        keys.eval_final(trial),
        keys.evaluator_status(trial),
    ):
        subs.append(
            session.declare_subscriber(
                key, lambda s: app.push(str(s.key_expr), s.payload.to_bytes())
            )
        )
    return subs


def query_history(app: ViewerApp, session: Any, trial: str, timeout_s: float = 3.0) -> int:
    """Ask the evaluator's queryable for every finished run's report and the live metrics
    (a viewer started late still lists earlier runs). Returns how many replies arrived."""
    n = 0
    for key in (keys.eval_final_run(trial, "*", "*"), keys.eval_live(trial)):
        try:
            for reply in session.get(key, timeout=timeout_s):
                ok = getattr(reply, "ok", None)
                if ok is not None:
                    app.push(str(ok.key_expr), ok.payload.to_bytes())
                    n += 1
        except Exception as e:  # no evaluator yet is normal
            log.info("query %s: %s", key, e)
    return n


def control_sender(session: Any, trial: str, sender: str) -> Callable[[str, str], None]:
    """A function that publishes a Control message (start/stop) for a rover."""

    def send(rover: str, action: str) -> None:
        msg = schema.Control(rover=rover, action=action, t_pub_ns=time.time_ns(), sender=sender)
        session.put(keys.control(trial, rover), msg.encode())

    return send


_ = RANK_BY_NAME
