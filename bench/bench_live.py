"""The live evaluator under load: 1,000 rovers x 10 Hz (10,000 fixes/s) into one process.

Targets: live metrics for every rover at >= 2 Hz, under one core, p99 latency from a fix's
publication to the live metrics that include it < 50 ms. Then the ceiling (the offered rate is
raised until the evaluator no longer keeps up), and the scale-out: two evaluator processes
sharing the rovers by key expression (`--rovers 'a$*'` and `--rovers 'b$*'`).

Processes (all real, loopback, explicit endpoints): the evaluator(s) (`navtest evaluator`,
trial "whole" mode so every rover is in a run), load generators (separate processes, each a
Zenoh session publishing schema.Fix for its share of rovers with the reliable BLOCK
publisher), and this process subscribing to every LiveMetrics.

Measured:
- fixes/s the evaluator counted (its EvaluatorStatus) against the offered rate;
- CPU of the evaluator process (utime+stime from /proc over the window), in cores;
- per rover, LiveMetrics per second (min over rovers, and the share of rovers >= 2 Hz);
- latency = receipt of a LiveMetrics - publication time of the newest fix it includes (the
  bench's fixes carry t_gnss_ns = their publish time, and LiveMetrics names its last fix's
  time): how old the freshest fix in the live metrics is when a client gets them. Every fix
  is in the metrics within this plus one live period.

    .venv/bin/python bench/bench_live.py [--quick]
The machine is shared (2 cores, other work running): figures are medians of windows.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
PY = sys.executable
PORT = 17580  # bench ports 17580-17589 (live helper's range)

TRIAL_HEAD = """
name = "lb"
origin = { lat_deg = 41.7600, lon_deg = 123.4200, h_m = 40.0 }
min_quality = "rtk_fixed"
[runs]
mode = "whole"
"""


def rover_ids(n: int) -> list[str]:
    """Half 'a...' and half 'b...' so two evaluators can split them by key expression."""
    return [f"{'ab'[i % 2]}{i:04d}" for i in range(n)]


def write_trial(path: Path, n: int) -> None:
    parts = [TRIAL_HEAD]
    for i, rid in enumerate(rover_ids(n)):
        e0 = (i % 40) * 30.0
        n0 = (i // 40) * 30.0
        if i % 2:
            parts.append(f'[[rover]]\nid = "{rid}"\npath = {{ kind = "line", from_m = [{e0}, {n0}], '
                         f'to_m = [{e0 + 600.0}, {n0}] }}\n')  # fmt: skip
        else:
            parts.append(f'[[rover]]\nid = "{rid}"\npath = {{ kind = "circle", center_m = [{e0}, {n0}], '
                         f'radius_m = 10.0, direction = "ccw" }}\n')  # fmt: skip
    path.write_text("\n".join(parts))


# ------------------------------------------------------------------------------ generator


def generator(
    ids: list[str], rate_hz: float, duration_s: float, port: int, trial_file: str
) -> None:
    """Publish fixes for these rovers at rate_hz each for duration_s (runs in a child)."""
    import numpy as np

    from navtest import keys, schema
    from navtest.trial import load_trial
    from navtest.zconf import ZenohOptions, open_session, publisher_fix

    trial = load_trial(trial_file)
    frame = trial.frame()
    s = open_session(
        ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), default_endpoint=False)
    )
    pubs = [publisher_fix(s, keys.rover_fix("lb", r)) for r in ids]
    # each rover drives its planned path at ~1.5 m/s: precompute a loop of positions
    tracks: list[tuple[list[float], list[float]]] = []
    for rid in ids:
        spec = trial.rover(rid)
        assert spec is not None and spec.path is not None
        p = spec.path
        k = np.arange(600)
        if p.kind == "circle":
            cx, cy = p.center_m  # type: ignore[union-attr]
            a = k * (1.5 / rate_hz) / 10.0
            e, n = cx + 10.0 * np.sin(a), cy - 10.0 * np.cos(a)
        else:
            (x0, y0), _ = p.from_m, p.to_m  # type: ignore[union-attr]
            e, n = x0 + k * (1.5 / rate_hz), np.full(600, y0)
        e = e + np.random.default_rng(len(tracks)).normal(0, 0.02, 600)
        lat, lon, _h = frame.to_geodetic(e, n, np.zeros(600))
        tracks.append((lat.tolist(), lon.tolist()))
    import msgpack

    packb = msgpack.Packer(use_bin_type=True).pack
    templates = [
        schema.Fix(rover=r, seq=0, t_gnss_ns=0, t_pub_ns=0, lat_deg=0.0, lon_deg=0.0, h_m=40.0,
                   quality=4, speed_mps=1.5).to_dict()
        for r in ids
    ]  # fmt: skip
    assert packb(templates[0]) == schema.decode(packb(templates[0]), schema.Fix).encode()
    time.sleep(1.5)  # let the new session's routes settle before the first fixes
    n_r = len(ids)
    period = 1.0 / rate_hz
    t_start = time.monotonic()
    tick = 0
    seq = 0
    while time.monotonic() - t_start < duration_s:
        t_tick = t_start + tick * period
        for i in range(n_r):
            # spread the rovers over the period (as independent receivers would be)
            due = t_tick + period * i / n_r
            d = due - time.monotonic()
            if d > 0.0005:
                time.sleep(d)
            now = time.time_ns()
            lat_l, lon_l = tracks[i]
            j = seq % 600
            # the schema's own map (as schema.Fix.encode writes it), refilled and packed: the
            # generators must cost less than the evaluator they load on this 2-core machine
            d = templates[i]
            d["seq"] = seq
            d["t_gnss_ns"] = d["t_pub_ns"] = now
            d["lat_deg"] = lat_l[j]
            d["lon_deg"] = lon_l[j]
            pubs[i].put(packb(d))
        seq += 1
        tick += 1
    time.sleep(0.5)
    s.close()


# ------------------------------------------------------------------------------ measuring


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class LiveWatch:
    """Subscribes to every LiveMetrics and EvaluatorStatus of the trial."""

    def __init__(self, port: int) -> None:
        import msgpack
        import zenoh

        from navtest.zconf import ZenohOptions, open_session

        self.msgpack = msgpack
        self.s = open_session(
            ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), default_endpoint=False)
        )
        self.sub = self.s.declare_subscriber(
            "navtest/lb/eval/*/live", zenoh.handlers.FifoChannel(1 << 18)
        )
        self.st = self.s.declare_subscriber(
            "navtest/lb/evaluator/*/status", zenoh.handlers.FifoChannel(1024)
        )
        self.lock = threading.Lock()
        self.window: list[tuple[float, str, float]] = []  # (recv wall, rover, latency ms)
        self.status: dict[str, dict[str, Any]] = {}
        self.stop = False
        self.th = threading.Thread(target=self._loop, daemon=True)
        self.th.start()

    def _loop(self) -> None:
        unp = self.msgpack.unpackb
        while not self.stop:
            n = 0
            while True:
                x = self.sub.try_recv()
                if x is None:
                    break
                now = time.time_ns()
                d = unp(x.payload.to_bytes())
                t_fix = d.get("last_fix_t_ns")
                if d.get("state") == "running" and t_fix:
                    with self.lock:
                        self.window.append((now / 1e9, d["rover"], (now - t_fix) / 1e6))
                n += 1
            while True:
                y = self.st.try_recv()
                if y is None:
                    break
                d = unp(y.payload.to_bytes())
                self.status[d["evaluator"]] = d
            if n == 0:
                time.sleep(0.002)

    def take(self) -> list[tuple[float, str, float]]:
        with self.lock:
            w, self.window = self.window, []
        return w

    def close(self) -> None:
        self.stop = True
        self.th.join(5)
        self.s.close()


def start_evaluator(
    trial_file: Path, port: int, eid: str, rovers: str, live_hz: float
) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [PY, "-m", "navtest_cli.main", "-q", "evaluator", "--trial", str(trial_file), "--id", eid,
         "--rovers", rovers, "--live-hz", str(live_hz), "--no-default-endpoint",
         "--listen", f"tcp/127.0.0.1:{port}", "--connect", f"tcp/127.0.0.1:{PORT}"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip


def start_gens(
    ids: list[str], n_gen: int, rate: float, dur: float, trial_file: Path
) -> list[subprocess.Popen[bytes]]:
    gens = []
    for g in range(n_gen):
        share = ids[g::n_gen]
        gens.append(subprocess.Popen(
            [PY, __file__, "--gen", json.dumps(share), "--gen-rate", str(rate),
             "--gen-duration", str(dur), "--trial-file", str(trial_file)],
            cwd=ROOT,
        ))  # fmt: skip
    return gens


def pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(q / 100.0 * len(s)))]


def measure(
    watch: LiveWatch,
    evals: list[subprocess.Popen[bytes]],
    ids: list[str],
    rate: float,
    n_gen: int,
    dur: float,
    trial_file: Path,
    warm_s: float = 4.0,
) -> dict[str, Any]:
    gens = start_gens(ids, n_gen, rate, dur + warm_s + 2.0, trial_file)
    try:
        time.sleep(warm_s + 2.0)  # generators start, runs open, queues settle
        watch.take()
        c0 = [cpu_s(p.pid) for p in evals]
        tot0 = {k: v["fixes_total"] for k, v in watch.status.items()}
        t0 = time.monotonic()
        time.sleep(dur)
        t1 = time.monotonic()
        c1 = [cpu_s(p.pid) for p in evals]
        tot1 = {k: v["fixes_total"] for k, v in watch.status.items()}
        w = watch.take()
    finally:
        for g in gens:
            g.wait(60)
    span = t1 - t0
    lat = [x[2] for x in w]
    per_rover: dict[str, int] = {}
    for _t, r, _l in w:
        per_rover[r] = per_rover.get(r, 0) + 1
    hz = [per_rover.get(r, 0) / span for r in ids]
    got = sum(tot1.get(k, 0) - tot0.get(k, 0) for k in tot1) / span
    return {
        "offered_fixes_per_s": len(ids) * rate,
        "evaluated_fixes_per_s": got,
        "cpu_cores": [(b - a) / span for a, b in zip(c0, c1, strict=True)],
        "live_hz_min": min(hz),
        "live_hz_median": statistics.median(hz),
        "rovers_at_2hz": sum(h >= 2.0 for h in hz) / len(hz),
        "latency_ms_p50": pct(lat, 50),
        "latency_ms_p99": pct(lat, 99),
        "live_msgs": len(w),
    }


def show(name: str, r: dict[str, Any]) -> None:
    cores = " + ".join(f"{c:.2f}" for c in r["cpu_cores"])
    print(f"{name}: offered {r['offered_fixes_per_s']:.0f} fixes/s, evaluated "
          f"{r['evaluated_fixes_per_s']:.0f}/s, CPU {cores} cores, live per rover min "
          f"{r['live_hz_min']:.2f} Hz / median {r['live_hz_median']:.2f} Hz "
          f"({100 * r['rovers_at_2hz']:.1f}% of rovers >= 2 Hz), latency p50 "
          f"{r['latency_ms_p50']:.1f} ms p99 {r['latency_ms_p99']:.1f} ms")  # fmt: skip
    sys.stdout.flush()


def inproc(n_rovers: int, secs: float, live_hz: float) -> float:
    """CPU cores one evaluator's own work needs at n_rovers x 10 Hz, without Zenoh: fix
    payloads are handed to its sample handler on a simulated clock and its publications go
    nowhere. Independent of the network path and of the load generators; returns cores."""
    import numpy as np

    from evaluator.live import EvaluatorConfig, LiveEvaluator
    from navtest import keys, schema
    from navtest.trial import load_trial

    tf = Path("/tmp/navtest-bench") / f"live-{n_rovers}.toml"
    tf.parent.mkdir(exist_ok=True)
    write_trial(tf, n_rovers)
    trial = load_trial(tf)
    ev = LiveEvaluator(EvaluatorConfig(trial=trial, live_hz=live_hz))

    class _Null:
        def put(self, _b: bytes) -> None:
            pass

    ev._pub = lambda key, reliable=False: _Null()  # type: ignore[method-assign]
    ids = rover_ids(n_rovers)
    lat0, lon0, _ = trial.frame().to_geodetic(np.array([5.0]), np.array([5.0]), np.array([0.0]))
    t0 = 1_780_272_000_000_000_000
    feed = []
    for k in range(int(secs * 10)):
        for i, r in enumerate(ids):
            t = t0 + k * 100_000_000 + i * (100_000_000 // n_rovers)
            f = schema.Fix(rover=r, seq=k, t_gnss_ns=t, t_pub_ns=t, lat_deg=float(lat0[0]) + k * 1e-6,
                           lon_deg=float(lon0[0]), h_m=40.0, quality=4, speed_mps=1.5)  # fmt: skip
            feed.append((keys.rover_fix("lb", r), f.encode(), (k * n_rovers + i) / (10 * n_rovers)))
    base = time.monotonic()
    c0 = time.process_time()
    j, vt = 0, 0.0
    while j < len(feed):
        vt += 0.01  # the main loop's 10 ms step
        while j < len(feed) and feed[j][2] <= vt:
            ev.on_fix_sample(feed[j][0], feed[j][1], base + vt)
            j += 1
        ev.step(base + vt)
    return (time.process_time() - c0) / secs


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rovers", type=int, default=1000)
    ap.add_argument("--rate", type=float, default=10.0, help="Hz per rover")
    ap.add_argument("--duration", type=float, default=10.0, help="measurement window (s)")
    ap.add_argument("--generators", type=int, default=2)
    ap.add_argument("--live-hz", type=float, default=2.5, help="as the evaluator default")
    ap.add_argument("--ceiling", default="15,20,25", help="further per-rover rates to try (Hz)")
    ap.add_argument("--no-scaleout", action="store_true")
    ap.add_argument("--quick", action="store_true", help="100 rovers, short windows")
    ap.add_argument("--inproc-only", action="store_true", help="only the in-process CPU figure")
    ap.add_argument("--gen", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--gen-rate", type=float, default=10.0, help=argparse.SUPPRESS)
    ap.add_argument("--gen-duration", type=float, default=10.0, help=argparse.SUPPRESS)
    ap.add_argument("--trial-file", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.gen is not None:
        generator(json.loads(a.gen), a.gen_rate, a.gen_duration, PORT, a.trial_file)
        return 0
    if a.quick:
        a.rovers, a.duration, a.ceiling = 100, 5.0, ""
    cores = inproc(a.rovers, 5.0, a.live_hz)
    print(f"== in-process (no network): {a.rovers} rovers x 10 Hz with live metrics at "
          f"{a.live_hz} Hz each: {cores:.2f} cores of CPU -> one core evaluates ~"
          f"{a.rovers * 10 / cores:.0f} fixes/s (load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores)")  # fmt: skip
    sys.stdout.flush()
    if a.inproc_only:
        return 0
    tmp = Path("/tmp/navtest-bench")
    tmp.mkdir(exist_ok=True)
    trial_file = tmp / f"live-{a.rovers}.toml"
    write_trial(trial_file, a.rovers)
    ids = rover_ids(a.rovers)
    # a hub session this process owns (the watcher): everyone connects to it
    import zenoh

    from navtest.zconf import ZenohOptions, open_session

    hub = open_session(
        ZenohOptions(mode="peer", listen=(f"tcp/127.0.0.1:{PORT}",), default_endpoint=False)
    )
    _ = zenoh
    watch = LiveWatch(PORT)
    ok = True
    procs: list[subprocess.Popen[bytes]] = []
    try:
        ev = start_evaluator(trial_file, PORT + 1, "one", "*", a.live_hz)
        procs.append(ev)
        time.sleep(4.0)
        print(f"== one evaluator, {a.rovers} rovers x {a.rate:g} Hz, live at {a.live_hz} Hz "
              f"(machine: 2 cores shared with other work)")  # fmt: skip
        r = measure(watch, [ev], ids, a.rate, a.generators, a.duration, trial_file)
        show("target", r)
        ok &= (r["rovers_at_2hz"] >= 0.99 and r["latency_ms_p99"] < 50.0
               and r["cpu_cores"][0] < 1.0
               and r["evaluated_fixes_per_s"] >= 0.97 * r["offered_fixes_per_s"])  # fmt: skip
        ceiling = r["evaluated_fixes_per_s"]
        for hz in [float(x) for x in a.ceiling.split(",") if x]:
            rc = measure(watch, [ev], ids, hz, a.generators, a.duration, trial_file)
            show(f"ceiling try {hz:g} Hz", rc)
            if rc["evaluated_fixes_per_s"] >= 0.97 * rc["offered_fixes_per_s"]:
                ceiling = max(ceiling, rc["evaluated_fixes_per_s"])
            else:
                ceiling = max(ceiling, rc["evaluated_fixes_per_s"])
                break
        print(f"ceiling of one evaluator process: ~{ceiling:.0f} fixes/s")
        ev.terminate()
        ev.wait(30)
        procs.remove(ev)
        if not a.no_scaleout:
            e1 = start_evaluator(trial_file, PORT + 2, "ea", "a$*", a.live_hz)
            e2 = start_evaluator(trial_file, PORT + 3, "eb", "b$*", a.live_hz)
            procs += [e1, e2]
            time.sleep(5.0)
            rate2 = max(a.rate, 2 * ceiling / a.rovers * 0.8) if a.ceiling else a.rate
            r2 = measure(watch, [e1, e2], ids, rate2, a.generators, a.duration, trial_file)
            show(f"two evaluators ('a$*' and 'b$*'), {rate2:g} Hz per rover", r2)
    finally:
        for p in procs:
            p.terminate()
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
        watch.close()
        hub.close()
    print(("PASS" if ok else "FAIL") + ": >= 2 Hz live for every rover, p99 < 50 ms, < 1 core at "
          f"{a.rovers * a.rate:.0f} fixes/s")  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
