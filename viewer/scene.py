"""The viewer's 3D scene on a viser server: the static trial (ground, axes, planned paths,
targets), the base stations, the rovers' batched markers and labels, the track nodes and the
highlighted finished run. It draws what viewer.view and viewer.model compute; callers hold
the app's lock and batch calls in `server.atomic()`.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from viewer import geometry, view
from viewer.model import NodeOp, ViewerModel

_ARROW_VERTS = np.array(
    [[0.9, 0.0, 0.0], [-0.5, 0.5, 0.0], [-0.25, 0.0, 0.0], [-0.5, -0.5, 0.0]],
    dtype=np.float32,
)
_ARROW_FACES = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)

#: above this many rovers, track nodes are flushed once a second and labels move at 1 Hz
MANY_ROVERS = 20


class _Label:
    """A rover's scene label: its node, the text shown, where it was last put."""

    def __init__(self, node: Any) -> None:
        self.node = node
        self.text = ""
        self.pose: tuple[float, float] | None = None


class Scene:
    """The scene nodes of one trial on `server` (a viser.ViserServer)."""

    def __init__(
        self,
        server: Any,
        area: geometry.Area,
        marker_m: float,
        static: view.StaticScene,
        n_rovers: int,
    ) -> None:
        self.server = server
        self.sc = server.scene
        self.area = area
        self.marker_m = marker_m
        self.many = n_rovers > MANY_ROVERS
        self._labels: dict[str, _Label] = {}
        self._bases: dict[str, tuple[Any, Any]] = {}
        self._markers: Any = None
        self._marker_key: tuple[Any, ...] | None = None
        self._last_labels = 0.0
        self.sc.set_up_direction("+z")
        # A map seen from above needs no shadows: viser's default lights cast cascaded
        # shadows (three extra passes over the whole scene per frame) and an HDRI map.
        self.sc.configure_default_lights(enabled=True, cast_shadow=False)
        self.sc.configure_environment_map(hdri=None)
        self._setup_camera()
        self._draw_static(static)

    def _setup_camera(self) -> None:
        cx, cy = self.area.center
        span = max(self.area.size)
        cam = self.server.initial_camera
        cam.position = (cx, cy - 0.42 * span, 0.62 * span)
        cam.look_at = (cx, cy, 0.0)
        cam.up = (0.0, 0.0, 1.0)
        cam.far = max(1000.0, span * 20.0)

    def _draw_static(self, st: view.StaticScene) -> None:
        sc, a = self.sc, self.area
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
        axes, L, o = view.axes_segments(a)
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
        for lab in st.labels:
            sc.add_label(
                lab.name,
                lab.text,
                position=lab.position,
                anchor=lab.anchor,
                font_screen_scale=lab.font_screen_scale,
                visible=lab.visible,
            )
        # every planned path, chevron, ring and cross in two line nodes (by width), whatever
        # the number of rovers: each scene node is a draw call per frame in the browser
        for name, seg, width in (
            ("/planned/paths", st.thin, 1.5),
            ("/planned/marks", st.bold, 2.0),
        ):
            if seg is not None:
                sc.add_line_segments(
                    name, seg, geometry.PLANNED_RGB, thickness=width, thickness_units="screen"
                )

    # ------------------------------------------------------------------ bases

    def draw_base(self, bid: str, pos: tuple[float, float], state: str) -> None:
        """A base station's mast and label at `pos` (east, north m)."""
        s = self.marker_m
        node = self.sc.add_icosphere(
            f"/bases/{bid}/mast",
            radius=s * 0.5,
            color=(90, 170, 255),
            position=(pos[0], pos[1], s * 0.5),
        )
        label = self.sc.add_label(
            f"/bases/{bid}/label",
            f"base {bid} · {state}",
            position=(pos[0], pos[1], s * 1.2),
            anchor="bottom-center",
        )
        self._bases[bid] = (node, label)

    def move_bases(self, model: ViewerModel) -> None:
        """Every base where its antenna position (1005/1006) puts it."""
        s = self.marker_m
        for bid, bv in model.bases.items():
            if bv.east_m is None or bv.north_m is None:
                continue
            if bid not in self._bases:
                self.draw_base(bid, (bv.east_m, bv.north_m), "")
            node, label = self._bases[bid]
            p = (bv.east_m, bv.north_m, s * 0.5)
            if tuple(node.position) != p:
                node.position = p
                label.position = (bv.east_m, bv.north_m, s * 1.2)

    def set_base_text(self, bid: str, text: str) -> None:
        """The text of a base's label (a base not drawn yet is left alone)."""
        if bid in self._bases:
            self._bases[bid][1].text = f"base {bid} · {text}"

    # ------------------------------------------------------------------ rovers

    def _label(self, rid: str) -> _Label:
        lab = self._labels.get(rid)
        if lab is None:
            node = self.sc.add_label(
                f"/rover_labels/{rid}",
                rid,
                position=(0.0, 0.0, 0.1),
                anchor="bottom-left",
                visible=False,
            )
            lab = self._labels[rid] = _Label(node)
        return lab

    def add_rover(self, rid: str) -> None:
        """Create a rover's label node (hidden until its first fix)."""
        self._label(rid)

    def set_rover_text(self, rid: str, text: str) -> None:
        """The text beside a rover's marker (sent only when it changed)."""
        lab = self._label(rid)
        if text != lab.text:
            lab.text = text
            lab.node.text = text

    def refresh_markers(self, model: ViewerModel, selected: str | None) -> None:
        """Every rover's arrow (position, heading, solution colour) in one batched mesh: one
        message per refresh for any number of rovers; the labels follow."""
        m = view.markers(model)
        key = m.key()
        if key == self._marker_key:
            return
        if self._markers is None or self._marker_key is None or self._marker_key[0] != m.ids:
            if self._markers is not None:
                self._markers.remove()
            self._markers = self.sc.add_batched_meshes_simple(
                "/rovers/markers",
                _ARROW_VERTS * self.marker_m,
                _ARROW_FACES,
                batched_wxyzs=m.wxyzs,
                batched_positions=m.positions,
                batched_scales=m.scales,
                batched_colors=m.colors,
                side="double",
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
            )
        else:
            self._markers.batched_positions = m.positions
            self._markers.batched_wxyzs = m.wxyzs
            self._markers.batched_colors = m.colors
            self._markers.batched_scales = m.scales
        self._marker_key = key
        # labels are nodes of their own: moved at 1 Hz with many rovers, and then only the
        # selected rover's is shown (the fleet table lists all)
        t = time.monotonic()
        if len(m.ids) > MANY_ROVERS and t - self._last_labels < 1.0:
            return
        self._last_labels = t
        for k, rid in enumerate(m.ids):
            if m.scales[k] == 0:
                continue
            lab = self._label(rid)
            p = (float(m.positions[k, 0]), float(m.positions[k, 1]))
            if len(m.ids) > MANY_ROVERS and rid != selected:
                if lab.node.visible:
                    lab.node.visible = False
                continue
            if (
                lab.pose is None
                or not lab.node.visible
                or math.dist(p, lab.pose) > self.marker_m * 0.3
            ):
                lab.pose = p
                lab.node.position = (p[0], p[1], 0.1)
                lab.node.visible = True

    # ------------------------------------------------------------------ tracks

    def apply_ops(self, ops: list[NodeOp]) -> None:
        """Add or remove track nodes as TrackLayers asks."""
        for op in ops:
            if op.op == "add":
                self.sc.add_line_segments(
                    op.name, op.points, op.colors, thickness=5.0, thickness_units="screen"
                )
            else:
                self.sc.remove_by_name(op.name)

    def show_finished(
        self, segments: tuple[Any, Any] | None, start: tuple[float, float], text: str
    ) -> None:
        """A finished run's track as one thick node above the live tracks, labelled at its
        start; `segments` = (points, colours) from model.track_geometry, or None."""
        self.clear_finished()
        if segments is None:
            return
        self.sc.add_line_segments(
            "/finished/track", segments[0], segments[1], thickness=7.0, thickness_units="screen"
        )
        self.sc.add_label(
            "/finished/label", text, position=(start[0], start[1], 0.2), anchor="bottom-right"
        )

    def clear_finished(self) -> None:
        """Remove the highlighted finished run."""
        self.sc.remove_by_name("/finished")

    def reset(self) -> None:
        """Hide every rover label and drop the markers (the model was reset)."""
        self.clear_finished()
        for lab in self._labels.values():
            lab.pose = None
            lab.node.visible = False
        self._marker_key = None
        if self._markers is not None:
            self._markers.remove()
            self._markers = None
