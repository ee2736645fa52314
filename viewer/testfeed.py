"""Synthetic traffic for the viewer's tests and benchmark (NOT part of a real trial).

Publishes, for N rovers, what the field and live components would: Fix at a given rate along
each rover's planned path with a known lateral offset, RoverStatus and BaseStatus once a second,
and, standing in for the evaluator, LiveMetrics (with the known per-fix offsets as errors)
twice a second and a FinalReport when a Stop control arrives. The numbers in its metrics are
placeholders that exercise the viewer's table, not an evaluation.
Run: `python -m viewer.testfeed --trial T.toml --rovers 100 --rate 10 --listen ... --connect ...`
"""

from __future__ import annotations

import argparse
import math
import random
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from navtest import keys, schema
from navtest.pacing import Pacer
from navtest.trial import CirclePath, RoverSpec, Trial
from viewer import geometry


@dataclass
class _Rover:
    id: str
    pts: np.ndarray  # (N, 2) polyline
    cum: np.ndarray  # arc length at each vertex
    speed_mps: float
    s_m: float = 0.0
    offset_m: float = 0.0
    seq: int = 0
    run: int = 1
    state: str = "running"
    recent: list[tuple[int, float]] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)
    last_e: float = 0.0
    last_n: float = 0.0


def _rover_from_spec(spec: RoverSpec, rng: random.Random) -> _Rover:
    if spec.path is not None:
        pts = geometry.planned_points(spec.path)
    elif spec.static is not None:
        pts = geometry.circle_points(spec.static.target_m, spec.static.capture_radius_m * 0.5, 0.01)
    else:
        pts = geometry.circle_points((0.0, 0.0), 5.0)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    return _Rover(spec.id, pts, cum, spec.sim.speed_mps, s_m=rng.uniform(0, float(cum[-1])))


def _shifted(path: Any, shift: tuple[float, float]) -> Any:
    """A copy of a line / polygon / polyline / sine path moved by shift (E, N) metres."""
    import dataclasses

    changes: dict[str, Any] = {}
    for attr in ("from_m", "to_m", "start_m"):
        if hasattr(path, attr):
            p = getattr(path, attr)
            changes[attr] = (p[0] + shift[0], p[1] + shift[1])
    if hasattr(path, "vertices_m"):
        changes["vertices_m"] = tuple((x + shift[0], y + shift[1]) for x, y in path.vertices_m)
    return dataclasses.replace(path, **changes)


def synthetic_trial(base: Trial, n_rovers: int) -> Trial:
    """The base trial with rovers cloned (r1, r2, ... on copies of its paths, shifted on a
    lattice) until there are n_rovers: the benchmark's 100-rover trial."""
    import dataclasses

    specs = list(base.rovers)
    out: list[RoverSpec] = []
    k = 0
    while len(out) < n_rovers:
        for s in specs:
            if len(out) >= n_rovers:
                break
            shift = (k % 10) * 120.0, (k // 10) * 120.0
            path = s.path
            if isinstance(path, CirclePath):
                path = dataclasses.replace(
                    path, center_m=(path.center_m[0] + shift[0], path.center_m[1] + shift[1])
                )
            elif path is not None:
                path = _shifted(path, shift)
            static = s.static
            if static is not None:
                t = static.target_m
                static = dataclasses.replace(static, target_m=(t[0] + shift[0], t[1] + shift[1]))
            out.append(
                dataclasses.replace(
                    s, id=f"{s.id}-{k}" if n_rovers > len(specs) else s.id, path=path, static=static
                )
            )
        k += 1
    return dataclasses.replace(base, rovers=tuple(out))


class Feed:
    """Publishes the synthetic traffic on a Zenoh session until stop()."""

    def __init__(self, session: Any, trial: Trial, rate_hz: float = 5.0, seed: int = 1) -> None:
        self.session = session
        self.trial = trial
        self.rate_hz = rate_hz
        self.rng = random.Random(seed)
        self.frame = trial.frame()
        self.rovers = {r.id: _rover_from_spec(r, self.rng) for r in trial.rovers}
        self.stop_ev = threading.Event()
        self.lock = threading.Lock()
        self.published = 0
        self._pubs = {
            r: session.declare_publisher(keys.rover_fix(trial.name, r)) for r in self.rovers
        }
        self._ctl = session.declare_subscriber(keys.control_all(trial.name), self._on_control)

    def _on_control(self, sample: Any) -> None:
        try:
            c = schema.decode(sample.payload.to_bytes(), schema.Control)
        except Exception:
            return
        with self.lock:
            r = self.rovers.get(c.rover)
            if r is None:
                return
            if c.action == "stop" and r.state == "running":
                r.state = "finished"
                rep = self._metrics(r)
                rep["rover"] = r.id
                self.session.put(
                    keys.eval_final(self.trial.name, r.id),
                    schema.FinalReport(
                        rover=r.id, run=r.run, t_pub_ns=time.time_ns(), report=rep
                    ).encode(),
                )
            elif c.action == "start" and r.state != "running":
                r.run += 1
                r.state = "running"
                r.errors.clear()

    def _metrics(self, r: _Rover) -> dict[str, Any]:
        e = np.asarray(r.errors or [0.0])
        w = 0.1
        edges = [(-4.5 + i) * w for i in range(10)]
        counts, _ = np.histogram(np.clip(e, -5.5 * w, 5.5 * w), bins=[-1e9, *edges, 1e9])
        prob = (counts / max(1, e.size)).tolist()
        return {
            "speed_kmh": {
                "max": r.speed_mps * 3.6 * 1.05,
                "min": r.speed_mps * 3.6 * 0.95,
                "avg": r.speed_mps * 3.6,
            },
            "duration_s": e.size / self.rate_hz,
            "length_m": e.size / self.rate_hz * r.speed_mps,
            "curvature_energy": 0.01,
            "error_m": {
                "n": int(e.size),
                "max": float(np.abs(e).max()),
                "mean_abs": float(np.abs(e).mean()),
                "ex": float(e.mean()),
                "en": float(np.abs(e - e.mean()).mean() * math.sqrt(math.pi / 2)),
                "he": None if e.size < 2 else 0.01,
                "he_clamped": False,
            },
            "heading_error_deg": {"n": int(e.size), "max_abs": 3.0, "mean_abs": 1.0},
            "distribution": {"bin_width_m": w, "edges_m": edges, "probability": prob},
            "fixes": {"total": int(e.size), "used": int(e.size)},
        }

    def _step_rover(self, r: _Rover, dt: float, now_ns: int) -> None:
        L = float(r.cum[-1])
        r.s_m = (r.s_m + r.speed_mps * dt) % L
        i = int(np.searchsorted(r.cum, r.s_m, side="right") - 1)
        i = min(i, len(r.pts) - 2)
        a, b = r.pts[i], r.pts[i + 1]
        seg = float(r.cum[i + 1] - r.cum[i]) or 1.0
        u = (r.s_m - float(r.cum[i])) / seg
        d = (b - a) / seg
        left = np.array([-d[1], d[0]])
        r.offset_m = 0.95 * r.offset_m + self.rng.gauss(0.0, 0.02)
        p = a + u * (b - a) + r.offset_m * left
        lat, lon, h = self.frame.to_geodetic([p[0]], [p[1]], [0.0])
        course = (math.degrees(math.atan2(d[0], d[1]))) % 360.0
        r.seq += 1
        f = schema.Fix(
            rover=r.id,
            seq=r.seq,
            t_gnss_ns=now_ns,
            t_pub_ns=now_ns,
            lat_deg=float(lat[0]),
            lon_deg=float(lon[0]),
            h_m=float(h[0]),
            quality=5 if (r.seq // 100) % 6 == 5 else 4,
            sats=18,
            hdop=0.7,
            speed_mps=r.speed_mps,
            course_deg=course,
            corr_age_s=1.0,
            base="base1",
        )
        self._pubs[r.id].put(f.encode())
        self.published += 1
        r.recent.append((r.seq, r.offset_m))
        if r.state == "running":
            r.errors.append(r.offset_m)
        r.last_e, r.last_n = float(p[0]), float(p[1])

    def run(self) -> None:
        """Publish until stop(): fixes at rate_hz, live metrics at 2 Hz, statuses at 1 Hz."""
        period = 1.0 / self.rate_hz
        pace = Pacer(
            period,
            on_grid=False,
            max_behind_s=math.inf,
            clock=time.monotonic,
            sleep=self.stop_ev.wait,
        )
        t_live = t_status = 0.0
        while pace.wait() is not None and not self.stop_ev.is_set():
            now = time.monotonic()
            now_ns = time.time_ns()
            with self.lock:
                for r in self.rovers.values():
                    self._step_rover(r, period, now_ns)
                if now - t_live >= 0.5:
                    t_live = now
                    for r in self.rovers.values():
                        seqs = [s for s, _ in r.recent]
                        errs = [e for _, e in r.recent]
                        r.recent.clear()
                        m = schema.LiveMetrics(
                            rover=r.id,
                            run=r.run,
                            state=r.state,
                            t_pub_ns=now_ns,
                            metrics=self._metrics(r),
                            last_fix_t_ns=now_ns,
                            last_seq=r.seq,
                            east_m=r.last_e,
                            north_m=r.last_n,
                            error_m=errs[-1] if errs else None,
                            recent_seq=seqs,
                            recent_error_m=errs,
                        )
                        self.session.put(keys.eval_live(self.trial.name, r.id), m.encode())
                if now - t_status >= 1.0:
                    t_status = now
                    self.session.put(
                        keys.base_status(self.trial.name, "base1"),
                        schema.BaseStatus(
                            base="base1",
                            t_pub_ns=now_ns,
                            source="testfeed",
                            state="sim",
                            antenna_lat_deg=self.trial.origin.lat_deg,
                            antenna_lon_deg=self.trial.origin.lon_deg,
                            antenna_h_m=self.trial.origin.h_m,
                            bytes_per_s=1200.0,
                        ).encode(),
                    )
                    for r in self.rovers.values():
                        self.session.put(
                            keys.rover_status(self.trial.name, r.id),
                            schema.RoverStatus(
                                rover=r.id,
                                t_pub_ns=now_ns,
                                source="testfeed",
                                link_state="sim",
                                corrections="fresh",
                                corr_age_s=1.0,
                                base="base1",
                            ).encode(),
                        )

    def stop(self) -> None:
        """Stop publishing."""
        self.stop_ev.set()


def trial_to_toml(trial: Trial) -> str:
    """TOML text of a trial (paths, static targets, sim speeds), for the synthetic trials the
    benchmark and tests hand to `navtest viewer --trial`."""
    from navtest.trial import LinePath, PolygonPath, PolylinePath, SinePath

    def pt(p: tuple[float, float]) -> str:
        return f"[{p[0]!r}, {p[1]!r}]"

    o = trial.origin
    lines = [
        f'name = "{trial.name}"',
        f"origin = {{ lat_deg = {o.lat_deg!r}, lon_deg = {o.lon_deg!r}, h_m = {o.h_m!r} }}",
        f'min_quality = "{trial.min_quality}"',
        "",
    ]
    for r in trial.rovers:
        lines.append("[[rover]]")
        lines.append(f'id = "{r.id}"')
        p = r.path
        if isinstance(p, CirclePath):
            lines.append(
                f'path = {{ kind = "circle", center_m = {pt(p.center_m)}, radius_m = {p.radius_m!r}, '
                f'direction = "{p.direction}" }}'
            )
        elif isinstance(p, LinePath):
            lines.append(
                f'path = {{ kind = "line", from_m = {pt(p.from_m)}, to_m = {pt(p.to_m)} }}'
            )
        elif isinstance(p, PolygonPath | PolylinePath):
            vs = ", ".join(pt(v) for v in p.vertices_m)
            lines.append(f'path = {{ kind = "{p.kind}", vertices_m = [{vs}] }}')
        elif isinstance(p, SinePath):
            lines.append(
                f'path = {{ kind = "sine", start_m = {pt(p.start_m)}, amplitude_m = {p.amplitude_m!r}, '
                f"half_period_m = {p.half_period_m!r}, length_m = {p.length_m!r}, "
                f"heading_deg = {p.heading_deg!r} }}"
            )
        if r.static is not None:
            lines.append(
                f"static = {{ target_m = {pt(r.static.target_m)}, "
                f"capture_radius_m = {r.static.capture_radius_m!r} }}"
            )
        lines.append(f"sim = {{ speed_mps = {r.sim.speed_mps!r}, rate_hz = {r.sim.rate_hz!r} }}")
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    """CLI of the synthetic feed (tests and bench run it as a subprocess)."""
    from navtest.zconf import add_zenoh_args, open_session, options_from_args
    from viewer.cli import load_viewer_trial

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--trial", default="demo")
    p.add_argument("--rovers", type=int, default=0, help="clone the trial's rovers up to N")
    p.add_argument("--rate", type=float, default=5.0, help="fixes per second per rover")
    p.add_argument("--duration", type=float, default=None)
    add_zenoh_args(p)
    ns = p.parse_args()
    trial = load_viewer_trial(ns.trial)
    if ns.rovers:
        trial = synthetic_trial(trial, ns.rovers)
    session = open_session(options_from_args(ns))
    feed = Feed(session, trial, ns.rate)
    signal.signal(signal.SIGTERM, lambda *_: feed.stop())
    signal.signal(signal.SIGINT, lambda *_: feed.stop())
    if ns.duration:
        threading.Timer(ns.duration, feed.stop).start()
    print(f"testfeed: {len(trial.rovers)} rovers at {ns.rate} Hz", flush=True)
    feed.run()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
