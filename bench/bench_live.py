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
  time): how old the freshest fix in the live metrics is when a client gets them. The
  evaluator publishes a rover's live metrics right after reading the first fix of each of
  the rover's live periods (evaluator/schedule.py, `LiveSchedule.released`), so this is transport +
  queueing + reception + the publication;
- evaluator-side latency: the LiveMetrics' own t_pub_ns - the same fix's publication time:
  from the fix's publication to its effect on the live metrics the evaluator publishes
  (transport in, queueing, the step), without the delivery to this bench's subscriber;
- "every fix" latency: the same for the oldest fix a LiveMetrics shows for the first time
  (the one after the previous message's newest): every fix is in the live metrics within
  this, which is bounded by the live period (0.4 s at 2.5 Hz), not by the evaluator;
- CPU time and wall time of each evaluator process, and of its Python main thread (the
  rest are Zenoh's own threads), and the in-process figure (no network: the evaluator's own
  work only), each the median of `--repeat` windows.

With `--finals-per-s N` the runs of N rovers a second are ended (and restarted) by control
while the windows are measured, and the evaluator writes their report files (a child process
does: evaluator/report_writer.py): the live latency with finals being computed and written.

    .venv/bin/python bench/bench_live.py [--quick] [--pin 1] [--finals-per-s 10]
The machine is shared (2 cores, other work running): figures are medians of windows.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from pauses import PauseProbe, describe_slow, end_procs  # noqa: E402

if TYPE_CHECKING:
    from navtest.trial import Trial

PY = sys.executable
EVAL_CPUS: set[int] = set()  # --pin: the evaluators' CPUs (everything else: the others)
ALL_CPUS: set[int] = set(os.sched_getaffinity(0))  # probed, pinned or not
PROBE = True  # the machine-pause probe beside each window (--no-probe: off)
PORT = 17580  # bench ports 17580-17589 (live helper's range)
DUMP: Path | None = None  # --dump: each window's live messages and the probe's stalls go here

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


def rover_tracks(
    trial: Trial, ids: list[str], rate_hz: float
) -> list[tuple[list[float], list[float]]]:
    """(lat, lon) in degrees of a loop of 600 fixes per rover: each drives its planned path
    (`write_trial`'s lines and circles) at ~1.5 m/s, with 2 cm of noise."""
    import numpy as np

    frame = trial.frame()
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
    return tracks


def fix_templates(ids: list[str]) -> list[dict[str, Any]]:
    """One schema.Fix map per rover (quality 4, 1.5 m/s) whose seq, times and position the
    sender fills in before packing each fix with msgpack (as `Fix.encode` would pack it)."""
    import msgpack

    from navtest import schema

    out = [
        schema.Fix(rover=r, seq=0, t_gnss_ns=0, t_pub_ns=0, lat_deg=0.0, lon_deg=0.0, h_m=40.0,
                   quality=4, speed_mps=1.5).to_dict()
        for r in ids
    ]  # fmt: skip
    packed = msgpack.packb(out[0], use_bin_type=True)
    assert packed == schema.decode(packed, schema.Fix).encode()
    return out


def generator(
    ids: list[str], rate_hz: float, duration_s: float, port: int, trial_file: str
) -> None:
    """Publish fixes for these rovers at rate_hz each for duration_s (runs in a child)."""
    from navtest import keys
    from navtest.trial import load_trial
    from navtest.zconf import ZenohOptions, open_session, publisher_fix

    trial = load_trial(trial_file)
    s = open_session(
        ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), default_endpoint=False)
    )
    pubs = [publisher_fix(s, keys.rover_fix("lb", r)) for r in ids]
    tracks = rover_tracks(trial, ids, rate_hz)
    import msgpack

    packb = msgpack.Packer(use_bin_type=True).pack
    templates = fix_templates(ids)
    time.sleep(1.5)  # let the new session's routes settle before the first fixes
    print("publishing", flush=True)  # (the benchmark times its warm-up from this line)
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
            msg = templates[i]
            msg["seq"] = seq
            msg["t_gnss_ns"] = msg["t_pub_ns"] = now
            msg["lat_deg"] = lat_l[j]
            msg["lon_deg"] = lon_l[j]
            pubs[i].put(packb(msg))
        seq += 1
        tick += 1
    time.sleep(0.5)
    s.close()


# ------------------------------------------------------------------------------ measuring


def cpu_s(pid: int, tid: int | None = None) -> float:
    """CPU seconds (user + system) of a process, or of one of its threads."""
    path = f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat"
    with open(path) as f:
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
        # (recv wall, rover, latency ms of the newest fix, latency ms of the oldest new fix,
        # ms from the newest fix's publication to the evaluator publishing these metrics)
        self.window: list[tuple[float, str, float, float, float]] = []
        self.prev_fix: dict[str, int] = {}
        self.status: dict[str, dict[str, Any]] = {}
        #: every status in the window, as received (`take_statuses`)
        self.statuses: list[dict[str, Any]] = []
        self.fix_period_ns = 100_000_000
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
                    rv = d["rover"]
                    # the oldest fix first shown by this message came right after the newest
                    # of the previous one (the bench's rovers publish every 1/rate s): its age
                    # bounds the latency of every fix, not only of the newest
                    prev = self.prev_fix.get(rv, t_fix)
                    self.prev_fix[rv] = t_fix
                    oldest = min(t_fix, prev + self.fix_period_ns)
                    t_live = d.get("t_pub_ns") or now
                    with self.lock:
                        self.window.append(
                            (
                                now / 1e9,
                                rv,
                                (now - t_fix) / 1e6,
                                (now - oldest) / 1e6,
                                (t_live - t_fix) / 1e6,
                            )
                        )
                n += 1
            while True:
                y = self.st.try_recv()
                if y is None:
                    break
                d = unp(y.payload.to_bytes())
                self.status[d["evaluator"]] = d
                with self.lock:
                    self.statuses.append(d)
            if n == 0:
                time.sleep(0.002)

    def take(self) -> list[tuple[float, str, float, float, float]]:
        with self.lock:
            w, self.window = self.window, []
            self.statuses = []
        return w

    def take_statuses(self) -> list[dict[str, Any]]:
        with self.lock:
            st, self.statuses = self.statuses, []
        return st

    def close(self) -> None:
        self.stop = True
        self.th.join(5)
        self.s.close()


def start_evaluator(
    trial_file: Path, port: int, eid: str, rovers: str, live_hz: float, out: Path | None = None
) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [PY, "-m", "navtest_cli.main", "-q", "evaluator", "--trial", str(trial_file), "--id", eid,
         "--rovers", rovers, "--live-hz", str(live_hz), "--no-default-endpoint",
         "--listen", f"tcp/127.0.0.1:{port}", "--connect", f"tcp/127.0.0.1:{PORT}",
         *(["--out", str(out)] if out is not None else [])],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        preexec_fn=(lambda: os.sched_setaffinity(0, EVAL_CPUS)) if EVAL_CPUS else None,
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
            cwd=ROOT, stdout=subprocess.PIPE,
        ))  # fmt: skip
    return gens


def wait_publishing(gens: list[subprocess.Popen[bytes]], timeout_s: float = 30.0) -> float:
    """Wait until every generator has said it publishes; returns the monotonic time of the
    last one (a generator starting on a busy CPU takes a few seconds)."""
    import select

    deadline = time.monotonic() + timeout_s
    waiting = {g.stdout.fileno(): g for g in gens if g.stdout is not None}
    while waiting and time.monotonic() < deadline:
        ready, _, _ = select.select(list(waiting), [], [], max(0.0, deadline - time.monotonic()))
        for fd in ready:
            line = waiting[fd].stdout.readline()  # type: ignore[union-attr]
            if b"publishing" in line or not line:
                del waiting[fd]
    return time.monotonic()


class RunEnder:
    """Ends and restarts the runs of `per_s` rovers a second (a `stop` then a `start` control
    each, round-robin), so finals are computed and report files written while the windows
    are measured: the live latency of the other rovers must not suffer for it."""

    def __init__(self, session: Any, ids: list[str], per_s: float) -> None:
        from navtest import keys
        from navtest.zconf import publisher_fix

        self.per_s = per_s
        self.ids = ids
        self.pubs = {r: publisher_fix(session, keys.control("lb", r)) for r in ids}
        self.sent = 0
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._loop, daemon=True)
        self.th.start()

    def _loop(self) -> None:
        from navtest import schema

        i = 0
        t0 = time.monotonic()
        while not self.stop.wait(max(0.0, t0 + (self.sent + 1) / self.per_s - time.monotonic())):
            r = self.ids[i % len(self.ids)]
            i += 1
            for action in ("stop", "start"):
                c = schema.Control(rover=r, action=action, t_pub_ns=time.time_ns(), sender="bench")
                self.pubs[r].put(c.encode())
            self.sent += 1

    def close(self) -> None:
        self.stop.set()
        self.th.join(5)


def pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(q / 100.0 * len(s)))]


class Load:
    """The generators of one offered rate, kept running across every window measured at it,
    as a trial's rovers are: a new generator starts every rover's seq again, which the
    evaluator takes as a restart of each (`seq_restarts`), and a generator's start (an
    interpreter importing numpy, its session's routes) costs CPU that a window should not
    see. They are ended (by their pids) when the windows are done."""

    def __init__(
        self, ids: list[str], n_gen: int, rate: float, trial_file: Path, windows: int,
        dur: float, warm_s: float = 4.0,
    ) -> None:  # fmt: skip
        self.ids, self.rate, self.warm_s = ids, rate, warm_s
        # long enough for every window and the work between them (the model, the dumps)
        self.gens = start_gens(ids, n_gen, rate, warm_s + windows * (dur + 20.0), trial_file)
        self.t_publishing: float | None = None

    def __enter__(self) -> Load:
        return self

    def __exit__(self, *exc: object) -> None:
        end_procs(self.gens)

    def settle(self) -> None:
        """Before a window: the first waits for the generators' first fixes and the warm-up
        after them; later ones only let the probe's own start pass (1 s)."""
        if self.t_publishing is None:
            # the warm-up counts from the generators' first fixes, not from their start (a
            # generator starting on a busy CPU takes a few seconds)
            self.t_publishing = wait_publishing(self.gens)
            time.sleep(max(0.0, self.t_publishing + self.warm_s - time.monotonic()))
        else:
            time.sleep(1.0)
        dead = [g.pid for g in self.gens if g.poll() is not None]
        if dead:
            raise RuntimeError(f"generator(s) {dead} ended before the window")


def print_loop(statuses: list[dict[str, Any]]) -> None:
    """The evaluators' own view of the window, from their statuses (`loop`, once a second):
    their longest pass of work, and how old the newest fix read in a pass was at most. The
    seconds in which fixes came in 50 ms old or more are listed with their longest pass: a
    short one says the time was lost before the fixes reached the evaluator."""
    for eid in sorted({d["evaluator"] for d in statuses}):
        loops = [(d["t_pub_ns"], d.get("loop") or {}) for d in statuses if d["evaluator"] == eid]
        if not loops or not loops[0][1]:
            continue
        t0 = loops[0][0]
        lag = [lp.get("input_lag_max_ms", 0.0) for _t, lp in loops]
        pas = [lp.get("pass_max_ms", 0.0) for _t, lp in loops]
        npass = [lp.get("passes", 0) for _t, lp in loops]
        late = [f"{(t - t0) / 1e9:.0f} s: lag {lp['input_lag_max_ms']:.0f}, pass "
                f"{lp['pass_max_ms']:.0f}, due {lp.get('due_max', 0):.0f}"
                for t, lp in loops if lp.get("input_lag_max_ms", 0.0) >= 50.0]  # fmt: skip
        print(f"    evaluator {eid} loop, per second over {len(loops)} s: passes "
              f"{statistics.median(npass):.0f} (median), longest pass "
              f"{max(pas):.1f} ms (median {statistics.median(pas):.1f}), newest fix read "
              f"at most {max(lag):.1f} ms old (median {statistics.median(lag):.1f}); "
              f"seconds >= 50 ms: {'; '.join(late) or 'none'}")  # fmt: skip


def measure(watch: LiveWatch, evals: list[subprocess.Popen[bytes]], offered: Load, dur: float
            ) -> dict[str, Any]:  # fmt: skip
    ids, rate, gens = offered.ids, offered.rate, offered.gens
    watch.fix_period_ns = round(1e9 / rate)
    # the probe starts before the window (with the warm-up for the first), so that its own
    # start (two interpreters importing numpy, a few hundred ms of CPU on the generators'
    # CPU) is not in it
    with PauseProbe(enabled=PROBE, cpus=ALL_CPUS) as probe:
        offered.settle()
        watch.take()
        c0 = [cpu_s(p.pid) for p in evals]
        m0 = [cpu_s(p.pid, p.pid) for p in evals]  # the Python main thread
        g0 = sum(cpu_s(g.pid) for g in gens)
        h0 = cpu_s(os.getpid())  # this process: the hub session routing, and the watcher
        # (fixes counted, the status's own publish time): rates over the evaluators' own
        # status intervals, not over this window (statuses come once a second)
        tot0 = {k: (v["fixes_total"], v["t_pub_ns"]) for k, v in watch.status.items()}
        t0 = time.monotonic()
        w0_ns = time.time_ns()
        time.sleep(dur)
        t1 = time.monotonic()
        w1_ns = time.time_ns()
    c1 = [cpu_s(p.pid) for p in evals]
    m1 = [cpu_s(p.pid, p.pid) for p in evals]
    g1 = sum(cpu_s(g.pid) for g in gens)
    h1 = cpu_s(os.getpid())
    tot1 = {k: (v["fixes_total"], v["t_pub_ns"]) for k, v in watch.status.items()}
    statuses = watch.take_statuses()
    w = watch.take()
    for k, v in sorted(watch.status.items()):
        print(f"    evaluator {k}: rejects {v.get('rejects') or 'none'}, backfill "
              f"{ {x: y for x, y in (v.get('backfill') or {}).items() if y} or 'none'}")  # fmt: skip
    print_loop(statuses)
    span = t1 - t0
    lat = [x[2] for x in w]
    lat_all = [x[3] for x in w]
    lat_eval = [x[4] for x in w]
    # which live messages had the whole VM stand still between the fix's publication and
    # their receipt here (bench/pauses.py)
    # (pinned: or the evaluator's own CPU stood still, which stops it as surely)
    pinned = tuple(sorted(EVAL_CPUS))
    mach = probe.attribute(lat, [round(x[0] * 1e9) for x in w], w0_ns, w1_ns, 50.0, pinned)
    ev_cpu_ms = sum(mach["cpu_paused_ms"].get(str(c), 0.0) for c in pinned)
    ev_cpu_longest = max((mach["cpu_longest_ms"].get(str(c), 0.0) for c in pinned), default=0.0)
    # the queueing model (bench/pauses.py, `queued_floor_ms`): the stalls the evaluator sees
    # (pinned: its CPU's own as well) at no load, and at its measured load (pinned: every
    # thread of the evaluators shares their CPU; unpinned: the Python thread, the one server
    # every fix and every publication passes through)
    cores = [(b - a) / span for a, b in zip(c0, c1, strict=True)]
    py_cores = [(b - a) / span for a, b in zip(m0, m1, strict=True)]
    load = min(0.99, sum(cores) / max(1, len(pinned)) if pinned else max(py_cores))
    # (from an empty queue at the window's start: a floor); pinned, the fixes first pass the
    # generators and the hub on the other CPUs, whose stalls hold them back before they reach
    # the evaluator
    others = tuple(sorted(ALL_CPUS - EVAL_CPUS)) if pinned else ()
    q0, q_load = (
        (probe.queued_floor(w0_ns, w1_ns, x, pinned, upstream_cpus=others) for x in (0.0, load))
        if PROBE
        else (float("nan"), float("nan"))
    )
    # the busiest evaluator that could have met the target in this window (None: none could)
    fit = probe.max_load(w0_ns, w1_ns, 50.0, pinned, upstream_cpus=others) if PROBE else None
    if DUMP is not None:
        DUMP.mkdir(parents=True, exist_ok=True)
        out = DUMP / f"window-{time.strftime('%H%M%S')}-{rate:g}hz.json"
        out.write_text(json.dumps({
            "w0_ns": w0_ns, "w1_ns": w1_ns, "eval_cpus": list(pinned), "load": load,
            # (receipt time s, rover, newest-fix latency ms, every-fix latency ms, evaluator-side ms)
            "messages": w,
            "statuses": statuses,
            "per_cpu_gaps": {str(c["cpu"]): c["gaps"] for c in probe.per_cpu},
        }))  # fmt: skip
        print(f"    (messages and stalls written to {out})")
    per_rover: dict[str, int] = {}
    for x in w:
        per_rover[x[1]] = per_rover.get(x[1], 0) + 1
    hz = [per_rover.get(r, 0) / span for r in ids]
    got = sum(
        (tot1[k][0] - tot0[k][0]) / ((tot1[k][1] - tot0[k][1]) * 1e-9)
        for k in tot1
        if k in tot0 and tot1[k][1] > tot0[k][1]
    )
    return {
        "offered_fixes_per_s": len(ids) * rate,
        "evaluated_fixes_per_s": got,
        "wall_s": span,
        "cpu_s": [b - a for a, b in zip(c0, c1, strict=True)],
        "cpu_cores": cores,
        "python_thread_cores": py_cores,
        "generator_cores": (g1 - g0) / span,
        "hub_watch_cores": (h1 - h0) / span,
        "live_hz_min": min(hz),
        "live_hz_median": statistics.median(hz),
        "rovers_at_2hz": sum(h >= 2.0 for h in hz) / len(hz),
        "latency_ms_p50": pct(lat, 50),
        "latency_ms_p99": pct(lat, 99),
        "every_fix_latency_ms_p99": pct(lat_all, 99),
        "eval_latency_ms_p50": pct(lat_eval, 50),
        "eval_latency_ms_p99": pct(lat_eval, 99),
        "live_msgs": len(w),
        "load_avg": os.getloadavg()[0],
        "vm_paused_pct": mach["vm_paused_pct"],
        "vm_longest_ms": mach["vm_longest_ms"],
        "vm_pauses_over_50ms": mach["vm_pauses_over_50ms"],
        "eval_cpu_stalled_pct": 100.0 * ev_cpu_ms / (span * 1e3) if pinned else float("nan"),
        "eval_cpu_longest_ms": ev_cpu_longest if pinned else float("nan"),
        "cpu_slow": {str(c): probe.slow(c, w0_ns, w1_ns) for c in probe.cpus} if PROBE else {},
        "floor_p99_ms": mach["floor_p99_ms"],
        "floor_share_over_50ms_pct": mach["share_over_50ms_pct"],
        "late_msgs": mach["late_events"],
        "late_msgs_with_vm_pause": mach["late_events_with_vm_pause"],
        "latency_ms_p99_no_vm_pause": (
            float("nan") if mach["p99_no_vm_pause_ms"] is None else mach["p99_no_vm_pause_ms"]
        ),
        "queued_load": load,
        "queued_floor_zero_cost_p99_ms": q0,
        "queued_floor_p99_ms": q_load,
        "max_load_for_50ms": float("nan") if fit is None else fit,
        "settled_share": mach["settled_events"] / max(1, len(w)),
        "latency_ms_p99_settled": (
            float("nan") if mach["p99_settled_ms"] is None else mach["p99_settled_ms"]
        ),
    }


def show(name: str, r: dict[str, Any]) -> None:
    cores = " + ".join(f"{c:.2f}" for c in r["cpu_cores"])
    cpu = " + ".join(f"{c:.1f}" for c in r["cpu_s"])
    py = " + ".join(f"{c:.2f}" for c in r["python_thread_cores"])
    print(f"{name}: offered {r['offered_fixes_per_s']:.0f} fixes/s, evaluated "
          f"{r['evaluated_fixes_per_s']:.0f}/s, CPU {cpu} s in {r['wall_s']:.1f} s wall = {cores} "
          f"cores (Python thread {py}, the rest Zenoh's threads), live per rover min "
          f"{r['live_hz_min']:.2f} Hz / median {r['live_hz_median']:.2f} Hz "
          f"({100 * r['rovers_at_2hz']:.1f}% of rovers >= 2 Hz), latency of the newest fix p50 "
          f"{r['latency_ms_p50']:.1f} ms p99 {r['latency_ms_p99']:.1f} ms (of every fix p99 "
          f"{r['every_fix_latency_ms_p99']:.0f} ms: bounded by the live period); fix publication "
          f"-> the evaluator publishing live metrics that include it p50 "
          f"{r['eval_latency_ms_p50']:.1f} ms p99 {r['eval_latency_ms_p99']:.1f} ms; generators "
          f"{r['generator_cores']:.2f} cores, hub and watcher {r['hub_watch_cores']:.2f} cores, load average {r['load_avg']:.1f}")  # fmt: skip
    print(f"    machine: the whole VM stood still {r['vm_paused_pct']:.1f} % of the window "
          f"(longest {r['vm_longest_ms']:.0f} ms, {r['vm_pauses_over_50ms']:g} pauses over 50 ms): "
          f"a zero-cost evaluator's p99 here {r['floor_p99_ms']:.1f} ms, pauses alone hold "
          f"{r['floor_share_over_50ms_pct']:.2f} % of fixes past 50 ms; of {r['late_msgs']:g} "
          f"live messages >= 50 ms, {r['late_msgs_with_vm_pause']:g} had such a pause"
          f"{' (or one of the evaluator CPU alone)' if EVAL_CPUS else ''} on their path; p99 "
          f"of the rest {r['latency_ms_p99_no_vm_pause']:.1f} ms")  # fmt: skip
    print(f"    away from stalls (no pause of >= 10 ms on the path or ending in the 0.5 s "
          f"before the fix: {100 * r['settled_share']:.0f} % of live messages): p99 "
          f"{r['latency_ms_p99_settled']:.1f} ms")  # fmt: skip
    if PROBE:  # (with --no-probe there are no stalls to model: no line rather than a wrong one)
        seen = "the whole VM's"
        if EVAL_CPUS:
            seen += ", its own CPU's, and upstream those of the generators' and the hub's CPU"
        print(f"    queueing model (bench/pauses.py): over the stalls the evaluator sees ({seen}), "
              f"a zero-cost evaluator's "
              f"p99 {r['queued_floor_zero_cost_p99_ms']:.1f} ms; one serving fixes first come, first "
              f"served, busy {100 * r['queued_load']:.0f} % of the time (measured), p99 "
              f"{r['queued_floor_p99_ms']:.1f} ms; measured on the evaluator side p99 "
              f"{r['eval_latency_ms_p99']:.1f} ms")  # fmt: skip
        fit = r["max_load_for_50ms"]
        print(
            "    the busiest such evaluator that could have had p99 <= 50 ms in this window: "
            + ("none (not even a zero-cost one)" if fit != fit else f"busy {100 * fit:.0f} %")
        )
    if EVAL_CPUS:
        print(f"    the evaluator's CPU alone stood still {r['eval_cpu_stalled_pct']:.1f} % of "
              f"the window (longest {r['eval_cpu_longest_ms']:.0f} ms)")  # fmt: skip
    if r.get("cpu_slow"):
        print("    " + describe_slow(r["cpu_slow"], " of the window"))
    sys.stdout.flush()


def sustained(r: dict[str, Any]) -> bool:
    """A window kept up: it evaluated the fixes offered (97 %) with every rover's live
    metrics at >= 2 Hz (99 % of the rovers)."""
    return bool(
        r["rovers_at_2hz"] >= 0.99 and r["evaluated_fixes_per_s"] >= 0.97 * r["offered_fixes_per_s"]
    )


def median_of(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Figure by figure median of repeated windows (the machine is shared: one window can
    catch another process's burst)."""
    out: dict[str, Any] = {}
    for k, v in runs[0].items():
        if isinstance(v, list):
            out[k] = [statistics.median(r[k][i] for r in runs) for i in range(len(v))]
        elif isinstance(v, dict):  # per CPU: figure by figure
            out[k] = {c: {f: statistics.median(r[k][c][f] for r in runs) for f in x}
                      for c, x in v.items()}  # fmt: skip
        elif k == "max_load_for_50ms":
            # NaN ("no evaluator could") ranks below every load
            xs = sorted((r[k] for r in runs), key=lambda x: -1.0 if x != x else x)
            out[k] = xs[len(xs) // 2]
        else:
            out[k] = statistics.median(r[k] for r in runs)
    return out


def inproc(
    n_rovers: int, secs: float, live_hz: float, warmup_s: float = 0.0, windows: int = 1
) -> list[dict[str, float]]:
    """CPU one evaluator's own work needs at n_rovers x 10 Hz, without Zenoh: fix payloads
    are handed to its sample handler on a simulated clock (10 ms steps, as its main loop)
    and its publications are counted, not sent. Independent of the network path and of the
    load generators. The payloads are packed as the run goes (not timed): the CPU is the
    thread's own in the evaluator's calls. The rovers drive the generators' tracks.

    The first `warmup_s` simulated seconds are fed but not measured: while its per-rover
    state is still small the evaluator is cheaper than in a steady run, which a window must
    measure. Then `windows` windows of `secs` each. Returns, per window, cores (CPU s per s of fixes), CPU s, wall s and live Hz per
    rover (min, median); the first entry is the first `secs` of the warm-up when there is
    one (key "warmup": 1.0)."""
    import msgpack

    from evaluator.live import EvaluatorConfig, LiveEvaluator
    from navtest import keys
    from navtest.trial import load_trial

    tf = Path("/tmp/navtest-bench") / f"live-{n_rovers}.toml"
    tf.parent.mkdir(exist_ok=True)
    write_trial(tf, n_rovers)
    trial = load_trial(tf)
    ev = LiveEvaluator(EvaluatorConfig(trial=trial, live_hz=live_hz))

    sent: dict[str, int] = {}

    class _Count:
        def __init__(self, key: str) -> None:
            self.key = key

        def put(self, _b: bytes) -> None:
            sent[self.key] = sent.get(self.key, 0) + 1

    pubs: dict[str, _Count] = {}

    def _pub(key: str, reliable: bool = False) -> _Count:
        return pubs.setdefault(key, _Count(key))

    ev._pub = _pub  # type: ignore[method-assign]
    ids = rover_ids(n_rovers)
    tracks = rover_tracks(trial, ids, 10.0)
    t0 = 1_780_272_000_000_000_000
    pack = msgpack.Packer(use_bin_type=True).pack
    tmpl = fix_templates(ids)
    fkeys = [keys.rover_fix("lb", r) for r in ids]
    base = time.monotonic()
    per_pass = n_rovers // 10  # 10 Hz per rover in 10 ms passes
    spacing = 100_000_000 // n_rovers
    out: list[dict[str, float]] = []
    # (start, end) of each measured window in simulated seconds
    spans = [(warmup_s + secs * w, warmup_s + secs * (w + 1)) for w in range(windows)]
    if warmup_s >= secs:
        spans.insert(0, (0.0, secs))
    j, step, cpu, w0 = 0, 0, 0.0, 0.0
    sent_at: dict[str, int] = {}
    inside = False
    while spans:
        step += 1
        vt = step * 0.01  # the main loop's 10 ms step
        if not inside and vt > spans[0][0] + 1e-9:
            inside, cpu, w0 = True, 0.0, time.perf_counter()
            sent_at = dict(sent)
        pls = []
        for _ in range(per_pass):
            i, k = j % n_rovers, j // n_rovers
            m = tmpl[i]
            m["seq"] = k
            m["t_gnss_ns"] = m["t_pub_ns"] = t0 + k * 100_000_000 + i * spacing
            m["lat_deg"], m["lon_deg"] = tracks[i][0][k % 600], tracks[i][1][k % 600]
            pls.append((fkeys[i], pack(m)))
            j += 1
        now = base + vt
        c0 = time.thread_time()
        for key, payload in pls:
            ev.on_fix_sample(key, payload, now)
        ev.step(now)
        cpu += time.thread_time() - c0
        if inside and vt >= spans[0][1] - 1e-9:
            live = [
                (sent.get(k_, 0) - sent_at.get(k_, 0)) / secs
                for k_ in (keys.eval_live("lb", r) for r in ids)
            ]
            out.append({
                "cores": cpu / secs, "cpu_s": cpu, "wall_s": time.perf_counter() - w0,
                "fixes_s": secs, "live_hz_min": min(live),
                "live_hz_median": statistics.median(live),
                "warmup": 1.0 if spans[0][0] < warmup_s else 0.0, "t_sim_s": vt,
            })  # fmt: skip
            spans.pop(0)
            inside = False
    return out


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
    ap.add_argument("--scaleout-rate", type=float, default=0.0,
                    help="also run the two evaluators at this rate per rover (Hz)")  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="100 rovers, short windows")
    ap.add_argument("--repeat", type=int, default=3, help="windows at the target rate (median)")
    ap.add_argument("--warmup", type=float, default=60.0, metavar="S",
                    help="seconds the evaluator evaluates the offered rate before the first "
                    "window (and the in-process figure's simulated warm-up): in its first minute "
                    "it is 10-25 %% cheaper than later")  # fmt: skip
    ap.add_argument("--no-probe", action="store_true",
                    help="no machine-pause probe beside the windows (bench/pauses.py)")  # fmt: skip
    ap.add_argument("--pin", type=int, default=None, metavar="CPU",
                    help="run the evaluator(s) on this CPU only, and this benchmark's other "
                    "processes (generators, hub, watcher) on the other CPUs: the evaluator "
                    "then has one core of its own, as on a machine of its own")  # fmt: skip
    ap.add_argument("--inproc-only", action="store_true", help="only the in-process CPU figure")
    ap.add_argument("--finals-per-s", type=float, default=0.0, metavar="N",
                    help="while measuring, end (and restart) the runs of N rovers a second by "
                    "control, the evaluator writing their report files (in "
                    "/tmp/navtest-bench/reports)")  # fmt: skip
    ap.add_argument("--dump", default=None, metavar="DIR",
                    help="write each window's live messages and the probe's stalls to DIR "
                    "(JSON, for analysis)")  # fmt: skip
    ap.add_argument("--gen", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--gen-rate", type=float, default=10.0, help=argparse.SUPPRESS)
    ap.add_argument("--gen-duration", type=float, default=10.0, help=argparse.SUPPRESS)
    ap.add_argument("--trial-file", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.gen is not None:
        generator(json.loads(a.gen), a.gen_rate, a.gen_duration, PORT, a.trial_file)
        return 0
    global PROBE, DUMP
    PROBE = not a.no_probe
    DUMP = None if a.dump is None else Path(a.dump)
    if a.pin is not None:
        cpus = os.sched_getaffinity(0)
        if a.pin not in cpus or len(cpus) < 2:
            ap.error(f"--pin {a.pin}: needs one of at least two CPUs {sorted(cpus)}")
        EVAL_CPUS.add(a.pin)
        os.sched_setaffinity(0, cpus - {a.pin})  # inherited by the generators
    if a.quick:
        a.rovers, a.duration, a.ceiling, a.repeat, a.warmup = 100, 5.0, "", 1, 5.0
    got = inproc(a.rovers, 5.0, a.live_hz, warmup_s=a.warmup, windows=a.repeat)
    first = [r for r in got if r["warmup"]]
    runs = [r for r in got if not r["warmup"]]
    ip = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    cores = ip["cores"]
    each = ", ".join(f"{r['cores']:.2f}" for r in runs)
    print(f"== in-process (no network), median of {a.repeat} windows after {a.warmup:g} s: "
          f"{a.rovers} rovers x 10 Hz ({a.rovers * 10} fixes/s) with live metrics: "
          f"{ip['cpu_s']:.2f} s CPU for {ip['fixes_s']:.0f} s of fixes (ran in "
          f"{ip['wall_s']:.2f} s wall) = {cores:.2f} cores ({each}); live per rover min "
          f"{ip['live_hz_min']:.2f} Hz / median {ip['live_hz_median']:.2f} Hz -> one core "
          f"evaluates ~{a.rovers * 10 / cores:.0f} fixes/s (load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")  # fmt: skip
    if first:
        print(f"   its first 5 s: {first[0]['cores']:.2f} cores (every rover's state created "
              f"in them)")  # fmt: skip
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
    ok_100 = False
    procs: list[subprocess.Popen[bytes]] = []
    try:
        out = None
        if a.finals_per_s > 0:
            out = tmp / "reports"
            shutil.rmtree(out, ignore_errors=True)
        ev = start_evaluator(trial_file, PORT + 1, "one", "*", a.live_hz, out)
        procs.append(ev)
        time.sleep(4.0)
        ender = RunEnder(hub, ids, a.finals_per_s) if a.finals_per_s > 0 else None
        print(f"== one evaluator, {a.rovers} rovers x {a.rate:g} Hz, live at {a.live_hz} Hz "
              f"(machine: 2 cores shared with other work)")  # fmt: skip
        reps = []
        with Load(ids, a.generators, a.rate, trial_file, a.repeat, a.duration, a.warmup) as load:
            for i in range(a.repeat):
                reps.append(measure(watch, [ev], load, a.duration))
                show(f"target window {i + 1}/{a.repeat}", reps[-1])
        r = median_of(reps)
        show(f"target, median of {a.repeat} windows", r)
        if PROBE:
            # the windows in which the machine's stalls left the target within reach of an
            # evaluator as busy as this one was (the queueing model at its measured load)
            fair = [x for x in reps if x["queued_floor_p99_ms"] <= 50.0]
            met_ev = sum(x["eval_latency_ms_p99"] < 50.0 for x in fair)
            met_sub = sum(x["latency_ms_p99"] < 50.0 for x in fair)
            print(f"windows whose stalls allowed p99 <= 50 ms at the evaluator's measured load "
                  f"(the queueing model): {len(fair)} of {len(reps)}; p99 < 50 ms in "
                  f"{met_ev} of them on the evaluator side, {met_sub} at the subscriber")  # fmt: skip
        kept_up = sustained(r) and r["cpu_cores"][0] < 1.0
        ok &= kept_up and r["latency_ms_p99"] < 50.0
        # the terms of issue 22 (one way through): the p99 may rise to 100 ms
        ok_100 = kept_up and r["latency_ms_p99"] < 100.0
        # the ceiling: the most fixes/s evaluated with every rover's live metrics still at
        # >= 2 Hz (the target's own terms); a rate that keeps up with the fixes but not with
        # the live rate is reported beside it, not as the ceiling
        ceiling = r["evaluated_fixes_per_s"] if sustained(r) else 0.0
        beyond = ""
        for hz in [float(x) for x in a.ceiling.split(",") if x]:
            with Load(ids, a.generators, hz, trial_file, 1, a.duration) as load:
                rc = measure(watch, [ev], load, a.duration)
            show(f"ceiling try {hz:g} Hz", rc)
            if sustained(rc):
                ceiling = max(ceiling, rc["evaluated_fixes_per_s"])
            else:
                beyond = (f" (at {rc['offered_fixes_per_s']:.0f} offered: "
                          f"{rc['evaluated_fixes_per_s']:.0f} evaluated, slowest rover's live "
                          f"{rc['live_hz_min']:.1f} Hz)")  # fmt: skip
                break
        print(f"ceiling of one evaluator process (every rover's live metrics >= 2 Hz): "
              f"~{ceiling:.0f} fixes/s{beyond}")  # fmt: skip
        if ender is not None:
            ender.close()
            n_dirs = sum(1 for _ in out.glob("*-run*")) if out is not None else 0
            n_png = sum(1 for _ in out.glob("*-run*/*.png")) if out is not None else 0
            print(f"runs ended by control: {ender.sent} ({a.finals_per_s:g} a second); report "
                  f"directories written so far {n_dirs}, with a figure {n_png}")  # fmt: skip
        end_procs([ev])
        procs.remove(ev)
        if not a.no_scaleout:
            e1 = start_evaluator(trial_file, PORT + 2, "ea", "a$*", a.live_hz)
            e2 = start_evaluator(trial_file, PORT + 3, "eb", "b$*", a.live_hz)
            procs += [e1, e2]
            time.sleep(5.0)
            # at the target rate: each process takes half the rovers (half the CPU), so the
            # capacity of N processes is N x one's ceiling given N cores; on this shared
            # 2-core machine the load generators leave no room to show 2 x the ceiling
            rates = [a.rate] + ([a.scaleout_rate] if a.scaleout_rate else [])
            for k, rate2 in enumerate(rates):
                # fresh processes: the first rate warms them up as the target windows were
                warm = a.warmup if k == 0 else 4.0
                with Load(ids, a.generators, rate2, trial_file, 1, a.duration, warm) as load:
                    r2 = measure(watch, [e1, e2], load, a.duration)
                show(f"two evaluators ('a$*' and 'b$*'), {rate2:g} Hz per rover", r2)
    finally:
        end_procs(procs)
        watch.close()
        hub.close()
    print(("PASS" if ok else "FAIL") + ": >= 2 Hz live for every rover, p99 < 50 ms, < 1 core at "
          f"{a.rovers * a.rate:.0f} fixes/s")  # fmt: skip
    print(("PASS" if ok_100 else "FAIL") + ": the same with p99 < 100 ms (issue 22's terms)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
